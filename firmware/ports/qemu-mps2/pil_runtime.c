/* The shared runtime of the PIL images (pil_runtime.h). */
#include "pil_runtime.h"

#include <string.h>

#include "semihost.h"

extern uint32_t _estack;
extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss;
void pil_reset(void);
void pil_fault(void);

static uint32_t calibrate(uint32_t loops)
{
    /* 2 instructions per iteration (subs, bne): 2 * loops, plus the fixed
     * cost around it, which the caller cancels by differencing two lengths. */
    uint32_t k = loops;
    const uint32_t t0 = systick_now();
    __asm__ volatile("1: subs %0, %0, #1\n\tbne 1b" : "+l"(k) : : "cc");
    return systick_elapsed(t0, systick_now());
}

uint32_t pil_clock_start(void)
{
    SYST_RVR = SYST_MASK;
    SYST_CVR = 0u;
    SYST_CSR = 5u; /* enable, processor clock, no interrupt */
    return calibrate(PIL_CALIB_INSTR / 2u + 1u) - calibrate(1u);
}

size_t pil_args(char **words, size_t max_words)
{
    static char cmdline[1024];
    if (sh_get_cmdline(cmdline, sizeof cmdline - 1u) != 0) {
        pil_fail("SYS_GET_CMDLINE failed (start QEMU with -append \"ARGS\")");
    }
    /* Paths with spaces are not supported (the host side uses its own temp folder). */
    size_t n = 0;
    char *p = cmdline;
    for (;;) {
        while (*p == ' ' || *p == '\n') {
            *p++ = '\0';
        }
        if (*p == '\0') {
            return n;
        }
        if (n == max_words) {
            pil_fail("too many words on the command line");
        }
        words[n++] = p;
        while (*p != '\0' && *p != ' ' && *p != '\n') {
            ++p;
        }
    }
}

void pil_put_u64(const char *name, uint64_t v)
{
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

_Noreturn void pil_fail(const char *msg)
{
    sh_puts(pil_name);
    sh_puts(" error: ");
    sh_puts(msg);
    sh_puts("\n");
    sh_exit(2u);
}

void pil_fault(void)
{
    pil_fail("hard fault (bad pointer or unaligned access in the code under test?)");
}

typedef void (*vector_fn)(void);
/* Armv7-M vector table: initial SP, then exceptions 1-15 (reserved slots 0). */
__attribute__((section(".vectors"), used)) const struct {
    uint32_t *stack_top;
    vector_fn vectors[15];
} pil_vectors = {&_estack,
                 {pil_reset, pil_fault, pil_fault, pil_fault, pil_fault, pil_fault, 0, 0, 0, 0, pil_fault, pil_fault, 0,
                  pil_fault, pil_fault}};

void pil_reset(void)
{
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
