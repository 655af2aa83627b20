/* Processor-in-the-loop: the controller core (firmware/core/oismc.c and the
 * generated constants), cross-compiled for Cortex-M4 with the STM32 image's
 * compiler and flags, stepped over vector files read from the host through
 * semihosting.
 *
 * Records are those of the host verify harness (firmware/harness/
 * verify_main.c, host side twmr.verify), native little-endian int32:
 *   in : 15 words -- the 9 oismc_input fields, then the state before the
 *        step: primed, s[0], s[1], p[0], p[1], saturation_count;
 *   out: 29 words -- torque_raw[2], s_raw[2], saturation_count,
 *        saturation_flags, the 22 state words in twmr.twin STATE_WORDS
 *        order, and OISMC_WORD_BITS.
 * load_record / store_result below mirror that harness's run_one, so one
 * twin answer serves both the host C and this target.
 *
 * Command line (QEMU -append): "IN OUT [COUNTS REPEAT]".
 *
 * Instruction count: QEMU's -icount shift=0 advances virtual time by 1 ns per
 * instruction, and SysTick counts the 25 MHz mps2 system clock in virtual
 * time, so one tick is 40 instructions. Every batch of records runs twice,
 * timed: once with oismc_step (the measured pass, whose results are kept),
 * once with an empty function of the same signature (the baseline: the same
 * loads, stores, loop and call). (ticks_step - ticks_base) * instructions per
 * tick / records is the mean cost of one oismc_step. A calibration loop of
 * known length measures instructions per tick on every run rather than
 * assuming 40. With COUNTS and REPEAT, each record is also timed alone,
 * REPEAT times in a row each way, and its tick difference is written to
 * COUNTS (uint32 per record): the per-step count to within 40 / REPEAT
 * instructions, for the maximum. */
#include <stdint.h>
#include <string.h>

#include "oismc.h"
#include "pil_runtime.h"
#include "semihost.h"


#define IN_WORDS 15u
#define OUT_WORDS 29u
#define BATCH 256u
#define GARBAGE 7 /* as the host harness: intermediates start non-zero so a missed store shows */

static int32_t in_buf[BATCH][IN_WORDS];
static int32_t out_buf[BATCH][OUT_WORDS];
static int32_t scratch[OUT_WORDS];
static uint32_t count_buf[BATCH];

const char pil_name[] = "TWMR-PIL";

typedef void (*step_fn)(const oismc_config *, oismc_state *, const oismc_input *, oismc_output *);

/* The baseline's stand-in for oismc_step: same signature, same call. */
__attribute__((noinline)) static void pil_null_step(const oismc_config *cfg_p, oismc_state *st_p,
                                                    const oismc_input *in_p, oismc_output *out_p) {
    __asm__ volatile("" : : "r"(cfg_p), "r"(st_p), "r"(in_p), "r"(out_p) : "memory");
}

static int32_t u32_bits(uint32_t v) {
    int32_t r;
    memcpy(&r, &v, sizeof r);
    return r;
}

static uint32_t bits_u32(int32_t v) {
    uint32_t r;
    memcpy(&r, &v, sizeof r);
    return r;
}

static void load_record(const int32_t *w, oismc_input *in, oismc_state *st) {
    in->pitch_raw = (int16_t)w[0];
    in->pitch_rate_raw = (int16_t)w[1];
    in->yaw_rate_raw = (int16_t)w[2];
    in->enc_left_raw = w[3];
    in->enc_right_raw = w[4];
    in->speed_left_raw = (int16_t)w[5];
    in->speed_right_raw = (int16_t)w[6];
    in->position_ref_raw = w[7];
    in->heading_ref_raw = (int16_t)w[8];
    st->primed = (uint8_t)(w[9] != 0);
    st->s[0] = (oismc_word)w[10];
    st->s[1] = (oismc_word)w[11];
    st->p[0] = (oismc_word)w[12];
    st->p[1] = (oismc_word)w[13];
    st->saturation_count = bits_u32(w[14]);
    for (unsigned j = 0u; j < 6u; j++) {
        st->e[j] = GARBAGE;
    }
    for (unsigned j = 0u; j < 2u; j++) {
        st->u_e[j] = GARBAGE;
        st->u_s[j] = GARBAGE;
        st->phi[j] = GARBAGE;
    }
    st->norm_shift = GARBAGE;
    st->root = GARBAGE;
    st->den = GARBAGE;
    st->saturation_flags = GARBAGE;
}

static void store_result(const oismc_state *st, const oismc_output *out, int32_t *o) {
    o[0] = out->torque_raw[0];
    o[1] = out->torque_raw[1];
    o[2] = out->s_raw[0];
    o[3] = out->s_raw[1];
    o[4] = u32_bits(out->saturation_count);
    o[5] = out->saturation_flags;
    o[6] = st->s[0];
    o[7] = st->s[1];
    o[8] = st->p[0];
    o[9] = st->p[1];
    for (unsigned j = 0u; j < 6u; j++) {
        o[10u + j] = st->e[j];
    }
    o[16] = st->u_e[0];
    o[17] = st->u_e[1];
    o[18] = st->u_s[0];
    o[19] = st->u_s[1];
    o[20] = st->phi[0];
    o[21] = st->phi[1];
    o[22] = u32_bits(st->norm_shift);
    o[23] = u32_bits(st->root);
    o[24] = u32_bits(st->den);
    o[25] = u32_bits(st->saturation_count);
    o[26] = u32_bits(st->saturation_flags);
    o[27] = st->primed;
    o[28] = OISMC_WORD_BITS;
}


/* One record through `step`; the result goes to `o`. */
static inline void run_record(step_fn step, const int32_t *w, int32_t *o) {
    oismc_input in;
    oismc_state st;
    oismc_output out;
    load_record(w, &in, &st);
    step(&OISMC_CONFIG, &st, &in, &out);
    store_result(&st, &out, o);
}

/* Ticks of `n` records through `step` (noinline: both passes get the same code around the loop). */
__attribute__((noinline)) static uint32_t time_batch(step_fn step, uint32_t n, int32_t (*dst)[OUT_WORDS],
                                                     uint32_t dst_stride) {
    const uint32_t t0 = systick_now();
    for (uint32_t i = 0; i < n; ++i) {
        run_record(step, in_buf[i], dst[i * dst_stride]);
    }
    return systick_elapsed(t0, systick_now());
}

/* Ticks of one record stepped `repeat` times. */
__attribute__((noinline)) static uint32_t time_repeat(step_fn step, const int32_t *w, uint32_t repeat) {
    const uint32_t t0 = systick_now();
    for (uint32_t r = 0; r < repeat; ++r) {
        run_record(step, w, scratch);
    }
    return systick_elapsed(t0, systick_now());
}

static uint32_t parse_u32(const char *s) {
    uint32_t v = 0u;
    if (*s == '\0') {
        pil_fail("REPEAT must be a number");
    }
    for (; *s != '\0'; ++s) {
        if (*s < '0' || *s > '9' || v > 100000u) {
            pil_fail("REPEAT must be a number up to 1000000");
        }
        v = v * 10u + (uint32_t)(*s - '0');
    }
    return v;
}

int main(void) {
    char *words[8];
    const size_t nw = pil_args(words, 8u);
    /* words[0] is the kernel path when QEMU prepends it; take the arguments from the end. */
    size_t first;
    if (nw >= 5u) {
        first = nw - 4u;
    } else if (nw >= 2u) {
        first = nw - 2u;
    } else {
        pil_fail("usage: -append \"IN OUT [COUNTS REPEAT]\"");
    }
    const char *in_path = words[first];
    const char *out_path = words[first + 1u];
    const char *counts_path = nw >= 5u ? words[first + 2u] : 0;
    const uint32_t repeat = nw >= 5u ? parse_u32(words[first + 3u]) : 0u;
    if (counts_path != 0 && repeat == 0u) {
        pil_fail("REPEAT must be at least 1");
    }

    const uint32_t calib_ticks = pil_clock_start();

    const int32_t fin = sh_open(in_path, SH_OPEN_RB);
    if (fin < 0) {
        pil_fail("cannot open the input file");
    }
    const int32_t len = sh_flen(fin);
    if (len < 0 || (uint32_t)len % (IN_WORDS * 4u) != 0u) {
        pil_fail("input file: length is not a whole number of 15-word records");
    }
    const uint32_t count = (uint32_t)len / (IN_WORDS * 4u);
    const int32_t fout = sh_open(out_path, SH_OPEN_WB);
    if (fout < 0) {
        pil_fail("cannot open the output file");
    }
    int32_t fcnt = -1;
    if (counts_path != 0) {
        fcnt = sh_open(counts_path, SH_OPEN_WB);
        if (fcnt < 0) {
            pil_fail("cannot open the counts file");
        }
    }

    uint64_t ticks_step = 0u;
    uint64_t ticks_base = 0u;
    uint32_t done = 0u;
    while (done < count) {
        const uint32_t want = count - done < BATCH ? count - done : BATCH;
        if (sh_read(fin, in_buf, want * IN_WORDS * 4u) != (int32_t)(want * IN_WORDS * 4u)) {
            pil_fail("input file: short read");
        }
        ticks_step += time_batch(oismc_step, want, out_buf, 1u);
        ticks_base += time_batch(pil_null_step, want, (int32_t(*)[OUT_WORDS])scratch, 0u);
        if (sh_write(fout, out_buf, want * OUT_WORDS * 4u) != 0) {
            pil_fail("output file: write failed");
        }
        if (fcnt >= 0) {
            for (uint32_t i = 0; i < want; ++i) {
                const uint32_t a = time_repeat(oismc_step, in_buf[i], repeat);
                const uint32_t b = time_repeat(pil_null_step, in_buf[i], repeat);
                count_buf[i] = a - b;
            }
            if (sh_write(fcnt, count_buf, want * 4u) != 0) {
                pil_fail("counts file: write failed");
            }
        }
        done += want;
    }
    (void)sh_close(fin);
    (void)sh_close(fout);
    if (fcnt >= 0) {
        (void)sh_close(fcnt);
    }

    sh_puts("TWMR-PIL ");
    pil_put_u64("records", done);
    pil_put_u64("ticks_step", ticks_step);
    pil_put_u64("ticks_base", ticks_base);
    pil_put_u64("calib_instr", PIL_CALIB_INSTR);
    pil_put_u64("calib_ticks", calib_ticks);
    pil_put_u64("repeat", repeat);
    pil_put_u64("word_bits", OISMC_WORD_BITS);
    sh_puts("\n");
    sh_exit(0u);
}
