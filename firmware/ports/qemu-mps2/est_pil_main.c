/* Processor-in-the-loop runner for the attitude estimator (firmware/core/estimator.c) on QEMU mps2-an386,
 * built with the STM32 image's compiler and flags (bench/estimator_pil.py builds and runs it).
 *
 * Command line (QEMU -append): "IN OUT". IN: records of 8 int32 (gyro x/y/z, acc x/y/z, speed_left,
 * speed_right), stepped in order from est_init with the generated EST_CONFIG; OUT: 12 int32 per record
 * as firmware/harness/estimator_main.c writes them. Instruction count as in pil_main.c: QEMU's
 * -icount shift=0 runs 1 instruction per ns, SysTick counts the 25 MHz clock (about 40 instructions a
 * tick, calibrated); each batch runs once through est_step and once through an empty function of the
 * same signature, and the difference over all records is the mean cost of one est_step. */
#include <stdint.h>
#include <string.h>

#include "estimator.h"
#include "pil_runtime.h"
#include "semihost.h"


#define IN_WORDS 8u
#define OUT_WORDS 12u
#define BATCH 256u

static int32_t in_buf[BATCH][IN_WORDS];
static int32_t out_buf[BATCH][OUT_WORDS];
static est_state state;
static est_state null_state;

const char pil_name[] = "TWMR-EST-PIL";

typedef void (*step_fn)(const est_config *, est_state *, const est_imu *, int16_t, int16_t, est_output *);

__attribute__((noinline)) static void null_step(const est_config *cfg_p, est_state *st_p, const est_imu *imu_p,
                                                int16_t l, int16_t r, est_output *out_p) {
    (void)cfg_p; (void)st_p; (void)imu_p; (void)l; (void)r; (void)out_p;
    __asm__ volatile("" ::: "memory");
}

static int16_t i16(int32_t v) { return (int16_t)v; }


__attribute__((noinline)) static uint32_t time_batch(step_fn step, est_state *st_p, uint32_t n, int keep) {
    const uint32_t t0 = systick_now();
    for (uint32_t i = 0; i < n; ++i) {
        const int32_t *w = in_buf[i];
        est_imu imu;
        est_output o;
        imu.gyro_x = i16(w[0]); imu.gyro_y = i16(w[1]); imu.gyro_z = i16(w[2]);
        imu.acc_x = i16(w[3]); imu.acc_y = i16(w[4]); imu.acc_z = i16(w[5]);
        step(&EST_CONFIG, st_p, &imu, i16(w[6]), i16(w[7]), &o);
        if (keep) {
            int32_t *d = out_buf[i];
            uint64_t rp = (uint64_t)st_p->rate_prev;
            d[0] = o.pitch_raw; d[1] = o.pitch_rate_raw; d[2] = o.yaw_rate_raw;
            d[3] = st_p->theta; d[4] = st_p->bias; d[5] = st_p->bias_z; d[6] = st_p->sum_prev;
            d[7] = (int32_t)(uint32_t)(rp & 0xFFFFFFFFu); d[8] = (int32_t)(uint32_t)(rp >> 32);
            d[9] = st_p->primed;
            memcpy(&d[10], &st_p->saturation_count, 4u);
            memcpy(&d[11], &st_p->saturation_flags, 4u);
        }
    }
    return systick_elapsed(t0, systick_now());
}

int main(void) {
    char *words[8];
    const size_t nw = pil_args(words, 8u);
    if (nw < 2u) {
        pil_fail("usage: -append \"IN OUT\"");
    }
    const uint32_t calib_ticks = pil_clock_start();
    const int32_t fin = sh_open(words[nw - 2u], SH_OPEN_RB);
    const int32_t fout = sh_open(words[nw - 1u], SH_OPEN_WB);
    if (fin < 0 || fout < 0) {
        pil_fail("cannot open the files");
    }
    const int32_t len = sh_flen(fin);
    if (len < 0 || (uint32_t)len % (IN_WORDS * 4u) != 0u) {
        pil_fail("input: not a whole number of 8-word records");
    }
    const uint32_t count = (uint32_t)len / (IN_WORDS * 4u);
    uint64_t ticks_step = 0u, ticks_base = 0u;
    uint32_t done = 0u;
    est_init(&state);
    est_init(&null_state);
    while (done < count) {
        const uint32_t want = count - done < BATCH ? count - done : BATCH;
        if (sh_read(fin, in_buf, want * IN_WORDS * 4u) != (int32_t)(want * IN_WORDS * 4u)) {
            pil_fail("input: short read");
        }
        ticks_step += time_batch(est_step, &state, want, 1);
        ticks_base += time_batch(null_step, &null_state, want, 0);
        if (sh_write(fout, out_buf, want * OUT_WORDS * 4u) != 0) {
            pil_fail("output: write failed");
        }
        done += want;
    }
    (void)sh_close(fin);
    (void)sh_close(fout);
    sh_puts("TWMR-EST-PIL ");
    pil_put_u64("records", done);
    pil_put_u64("ticks_step", ticks_step);
    pil_put_u64("ticks_base", ticks_base);
    pil_put_u64("calib_instr", PIL_CALIB_INSTR);
    pil_put_u64("calib_ticks", calib_ticks);
    sh_puts("\n");
    sh_exit(0u);
}
