/* Processor-in-the-loop runner for firmware/core/f32q.h on QEMU mps2-an386 (bench/bench_estimator_pil.py).
 *
 * Command line (QEMU -append): "IN OUT". IN: the host harness's records (firmware/harness/f32q_main.c:
 * 5 uint32 op, x, k_mul, k_shift, limit); OUT: its 2-word answers, then the 4 reject counts. Timed as
 * est_pil_main.c: every batch once through the conversions and once through the same loop with the
 * conversion replaced by a copy, so the difference is the conversions' cost. */
#include <stdint.h>
#include <string.h>

#include "f32q.h"
#include "semihost.h"

#define SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define SYST_CVR (*(volatile uint32_t *)0xE000E018u)
#define SYST_MASK 0x00FFFFFFu
#define BATCH 512u

static uint32_t in_buf[BATCH][5];
static uint32_t out_buf[BATCH][2];
static f32q_rejects rej;

extern uint32_t _estack;
extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss;
void pil_reset(void);
void pil_fault(void);
int main(void);

static inline uint32_t systick_now(void) { return SYST_CVR; }
static inline uint32_t systick_elapsed(uint32_t t0, uint32_t t1) { return (t0 - t1) & SYST_MASK; }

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

static void put_u64(const char *name, uint64_t v) {
    char buf[48];
    char digits[21];
    size_t n = strlen(name);
    size_t d = 0;
    memcpy(buf, name, n);
    buf[n++] = '=';
    do {
        digits[d++] = (char)('0' + (char)(v % 10u));
        v /= 10u;
    } while (v != 0u);
    while (d != 0u) {
        buf[n++] = digits[--d];
    }
    buf[n++] = ' ';
    buf[n] = '\0';
    sh_puts(buf);
}

static _Noreturn void fail(const char *msg) {
    sh_puts("TWMR-F32Q-PIL error: ");
    sh_puts(msg);
    sh_puts("\n");
    sh_exit(2u);
}

int main(void) {
    static char cmdline[1024];
    char *words[8];
    size_t nw = 0;
    char *p = cmdline;
    if (sh_get_cmdline(cmdline, sizeof cmdline - 1u) != 0) {
        fail("SYS_GET_CMDLINE failed");
    }
    while (*p != '\0' && nw < 8u) {
        while (*p == ' ') {
            *p++ = '\0';
        }
        if (*p == '\0') {
            break;
        }
        words[nw++] = p;
        while (*p != '\0' && *p != ' ' && *p != '\n') {
            ++p;
        }
        if (*p == '\n') {
            *p++ = '\0';
        }
    }
    if (nw < 2u) {
        fail("usage: -append \"IN OUT\"");
    }
    SYST_RVR = SYST_MASK;
    SYST_CVR = 0u;
    SYST_CSR = 5u;
    const int32_t fin = sh_open(words[nw - 2u], SH_OPEN_RB);
    const int32_t fout = sh_open(words[nw - 1u], SH_OPEN_WB);
    if (fin < 0 || fout < 0) {
        fail("cannot open the files");
    }
    const int32_t len = sh_flen(fin);
    if (len < 0 || (uint32_t)len % 20u != 0u) {
        fail("input: not a whole number of 5-word records");
    }
    const uint32_t count = (uint32_t)len / 20u;
    uint64_t ticks = 0u, base = 0u;
    uint32_t done = 0u;
    while (done < count) {
        const uint32_t want = count - done < BATCH ? count - done : BATCH;
        if (sh_read(fin, in_buf, want * 20u) != (int32_t)(want * 20u)) {
            fail("input: short read");
        }
        base += time_batch(copy, want);
        ticks += time_batch(convert, want);
        if (sh_write(fout, out_buf, want * 8u) != 0) {
            fail("output: write failed");
        }
        done += want;
    }
    {
        const uint32_t counts[4] = {rej.nan, rej.inf, rej.denormal, rej.range};
        if (sh_write(fout, counts, sizeof counts) != 0) {
            fail("output: write failed");
        }
    }
    (void)sh_close(fin);
    (void)sh_close(fout);
    sh_puts("TWMR-F32Q-PIL ");
    put_u64("records", done);
    put_u64("ticks_step", ticks);
    put_u64("ticks_base", base);
    sh_puts("\n");
    sh_exit(0u);
}

void pil_fault(void) { fail("hard fault"); }

typedef void (*vector_fn)(void);
__attribute__((section(".vectors"), used)) const struct {
    uint32_t *stack_top;
    vector_fn vectors[15];
} f32q_pil_vectors = {&_estack, {pil_reset, pil_fault, pil_fault, pil_fault, pil_fault, pil_fault, 0, 0, 0, 0,
                                 pil_fault, pil_fault, 0, pil_fault, pil_fault}};

void pil_reset(void) {
    volatile uint32_t *src = &_sidata;
    volatile uint32_t *dst = &_sdata;
    while (dst < &_edata) {
        *dst++ = *src++;
    }
    for (dst = &_sbss; dst < &_ebss;) {
        *dst++ = 0u;
    }
    (void)main();
    sh_exit(3u);
}
