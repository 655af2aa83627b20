/* Processor-in-the-loop runner for firmware/core/f32q.h on QEMU mps2-an386 (bench/bench_estimator_pil.py).
 *
 * Command line (QEMU -append): "IN OUT". IN: the host harness's records (firmware/harness/f32q_main.c:
 * 5 uint32 op, x, k_mul, k_shift, limit); OUT: its 2-word answers, then the 4 reject counts. Timed as
 * est_pil_main.c: every batch once through the conversions and once through the same loop with the
 * conversion replaced by a copy, so the difference is the conversions' cost. */
#include <stdint.h>
#include <string.h>

#include "f32q.h"
#include "pil_runtime.h"
#include "semihost.h"

#define BATCH 512u

static uint32_t in_buf[BATCH][5];
static uint32_t out_buf[BATCH][2];
static f32q_rejects rej;

const char pil_name[] = "TWMR-F32Q-PIL";


__attribute__((noinline)) static void convert(const uint32_t *r, uint32_t *a) {
    f32q_scale sc;
    int32_t v = 0;
    sc.k_mul = r[2];
    sc.k_shift = (int32_t)r[3];
    a[0] = 0u;
    a[1] = 0u;
    if (r[0] == 0u) {
        f32q_status s = f32q_decode(r[1], sc, r[4], &v);
        f32q_count(&rej, s);
        a[0] = (uint32_t)s;
        a[1] = (uint32_t)v;
    } else if (r[0] == 1u) {
        int32_t x;
        memcpy(&x, &r[1], sizeof x);
        a[0] = f32q_encode(x, sc);
    } else {
        a[0] = f32q_negate(r[1]);
    }
}

__attribute__((noinline)) static void copy(const uint32_t *r, uint32_t *a) {
    a[0] = r[1];
    a[1] = r[2];
    __asm__ volatile("" ::: "memory");
}

__attribute__((noinline)) static uint32_t time_batch(void (*fn)(const uint32_t *, uint32_t *), uint32_t n) {
    const uint32_t t0 = systick_now();
    for (uint32_t i = 0; i < n; ++i) {
        fn(in_buf[i], out_buf[i]);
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
    if (len < 0 || (uint32_t)len % 20u != 0u) {
        pil_fail("input: not a whole number of 5-word records");
    }
    const uint32_t count = (uint32_t)len / 20u;
    uint64_t ticks = 0u, base = 0u;
    uint32_t done = 0u;
    while (done < count) {
        const uint32_t want = count - done < BATCH ? count - done : BATCH;
        if (sh_read(fin, in_buf, want * 20u) != (int32_t)(want * 20u)) {
            pil_fail("input: short read");
        }
        base += time_batch(copy, want);
        ticks += time_batch(convert, want);
        if (sh_write(fout, out_buf, want * 8u) != 0) {
            pil_fail("output: write failed");
        }
        done += want;
    }
    {
        const uint32_t counts[4] = {rej.nan, rej.inf, rej.denormal, rej.range};
        if (sh_write(fout, counts, sizeof counts) != 0) {
            pil_fail("output: write failed");
        }
    }
    (void)sh_close(fin);
    (void)sh_close(fout);
    sh_puts("TWMR-F32Q-PIL ");
    pil_put_u64("records", done);
    pil_put_u64("ticks_step", ticks);
    pil_put_u64("ticks_base", base);
    pil_put_u64("calib_instr", PIL_CALIB_INSTR);
    pil_put_u64("calib_ticks", calib_ticks);
    sh_puts("\n");
    sh_exit(0u);
}
