/* What every processor-in-the-loop image on QEMU mps2-an386 shares (pil_main.c, est_pil_main.c,
 * f32q_pil_main.c): the SysTick instruction clock, the semihosting command line, the key=value report,
 * the failure exit, and the vector table whose reset handler starts the image's main().
 *
 * Instruction count: QEMU's -icount shift=0 advances virtual time by 1 ns per instruction, and SysTick
 * counts the 25 MHz mps2 system clock in virtual time, so one tick is about 40 instructions; the
 * calibration loop of pil_clock_start measures it on every run rather than assuming it. */
#ifndef TWMR_PIL_RUNTIME_H
#define TWMR_PIL_RUNTIME_H

#include <stddef.h>
#include <stdint.h>

/* SysTick, Armv7-M Architecture Reference Manual §B3.3 (PM0214 §4.5 describes the same block on STM32). */
#define SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define SYST_CVR (*(volatile uint32_t *)0xE000E018u)
#define SYST_MASK 0x00FFFFFFu

/* Instructions of pil_clock_start's calibration: 2 per iteration (subs, bne), 100000 iterations. */
#define PIL_CALIB_INSTR 200000u

/* The image's report and error prefix, e.g. "TWMR-PIL" (each image defines it). */
extern const char pil_name[];

int main(void);

static inline uint32_t systick_now(void)
{
    return SYST_CVR;
}
/* Ticks from t0 to t1 of the 24-bit down counter (one wrap at most: batches stay under 0.67 s). */
static inline uint32_t systick_elapsed(uint32_t t0, uint32_t t1)
{
    return (t0 - t1) & SYST_MASK;
}

/* Start SysTick (free-running on the processor clock, no interrupt); the ticks of PIL_CALIB_INSTR. */
uint32_t pil_clock_start(void);
/* QEMU's SYS_GET_CMDLINE ("KERNEL_PATH " + the -append string) split in place into words; returns the
 * count (the kernel path may lead: take the arguments from the end). Fails past max_words. */
size_t pil_args(char **words, size_t max_words);
/* " name=value" on the console. */
void pil_put_u64(const char *name, uint64_t v);
/* "<pil_name> error: msg" and exit status 2. */
_Noreturn void pil_fail(const char *msg);

#endif
