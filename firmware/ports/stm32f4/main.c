/* STM32F405 port: bxCAN frames in, the portable firmware core (fw.h) in the
 * middle, bxCAN frames out. The control step runs when a sensor set is
 * complete (the core decides: data-ready, as on a robot whose IMU frame
 * closes the set); TIM2 supplies the control-period tick that drives the
 * core's sensor watchdog and heartbeat; the IWDG resets the MCU if this loop
 * stops.
 *
 * Context: everything of the core runs in this main loop (thread mode); the
 * interrupts only move frames between the bxCAN and the driver's rings and
 * count ticks, so the core never needs a lock.
 */
#include <stdbool.h>
#include <stdint.h>

#include "board.h"
#include "bus_config.h" /* the design's bus profile (generated) */
#include "build_id.h"
#include "bxcan.h"
#include "clock.h"
#include "fw.h"
#include "stm32f405_regs.h"
#include "timebase.h"
#include "twmr.h"
#include "twmr_e2e.h"

/* What the port knows that the core's frames do not carry (yet): readable
 * with a debugger (`mdw` on symbol stm32_port_status, see docs/stm32.md). */
typedef struct {
    uint32_t reset_cause;   /* RCC_CSR at boot: bit 29 IWDG, 26 pin, 27 power-on, 28 software */
    bool hse_ok;            /* crystal started; false: running on the 1 %-accurate HSI */
    uint8_t can_init;       /* bxcan_status of bxcan_init */
    uint32_t ticks;         /* control periods processed */
    uint32_t frames_in;
    uint32_t frames_out;
    uint32_t tx_refused;    /* sends the driver refused (each made the core latch TX_FAILED) */
    bxcan_stats can;        /* refreshed every tick: bus-off count, error counters, overruns */
} stm32_port_status_t;

stm32_port_status_t stm32_port_status;
static fw_state fw;

/* Accept the robot's whole 16-ID block (twmr_e2e.h): the core's ID check
 * then counts a stray frame in the block as WrongId, exactly as on the
 * Linux port; frames of other nodes on the bus never wake the CPU. One
 * 16-bit mask filter, one bank. */
#if BUS_PROFILE == BUS_PROFILE_ODRIVE
#include "odrive.h"
/* CANSimple frame ID = node_id << 5 | cmd_id (twmr.wire.odrive.CMD_ID_BITS; tests/test_stm32_build.py reads both) */
#define ODRIVE_CMD_ID_BITS 5u
#define ODRIVE_NODE_MASK (0x7FFu & ~((1u << ODRIVE_CMD_ID_BITS) - 1u))
#endif
static const bxcan_filter rx_filters[] = {
    {TWMR_ID_BLOCK_BASE, TWMR_ID_BLOCK_MASK},
#if BUS_PROFILE == BUS_PROFILE_ODRIVE
    /* CANSimple: each axis' 32-ID block node_id << 5 | cmd_id (Heartbeat, Get_Encoder_Estimates, ...) */
    {ODRIVE_LEFT_NODE_ID << ODRIVE_CMD_ID_BITS, ODRIVE_NODE_MASK},
    {ODRIVE_RIGHT_NODE_ID << ODRIVE_CMD_ID_BITS, ODRIVE_NODE_MASK},
#endif
};
#if BUS_PROFILE == BUS_PROFILE_ODRIVE
_Static_assert(ODRIVE_HEARTBEAT_FRAME_ID < (1u << ODRIVE_CMD_ID_BITS) &&
                   ODRIVE_GET_ENCODER_ESTIMATES_FRAME_ID < (1u << ODRIVE_CMD_ID_BITS),
               "the DBC's CANSimple command IDs are the low ODRIVE_CMD_ID_BITS of a frame ID");
_Static_assert(ODRIVE_LEFT_NODE_ID <= 0x3Fu && ODRIVE_RIGHT_NODE_ID <= 0x3Fu, "CANSimple node IDs are 6 bits");
_Static_assert(((ODRIVE_LEFT_NODE_ID << ODRIVE_CMD_ID_BITS) & TWMR_ID_BLOCK_MASK) != TWMR_ID_BLOCK_BASE &&
                   ((ODRIVE_RIGHT_NODE_ID << ODRIVE_CMD_ID_BITS) & TWMR_ID_BLOCK_MASK) != TWMR_ID_BLOCK_BASE,
               "an ODrive node's IDs must not fall into the robot's own ID block");
#endif
_Static_assert((TWMR_HOST_COMMAND_FRAME_ID & TWMR_ID_BLOCK_MASK) == TWMR_ID_BLOCK_BASE &&
                   (TWMR_IMU_FRAME_ID & TWMR_ID_BLOCK_MASK) == TWMR_ID_BLOCK_BASE &&
                   (TWMR_WHEEL_LEFT_FRAME_ID & TWMR_ID_BLOCK_MASK) == TWMR_ID_BLOCK_BASE &&
                   (TWMR_WHEEL_RIGHT_FRAME_ID & TWMR_ID_BLOCK_MASK) == TWMR_ID_BLOCK_BASE,
               "every frame the core consumes must pass the acceptance filter");

static void to_core(const bxcan_frame *hw_p, can_frame_t *core_p) {
    core_p->id = hw_p->id & ~BXCAN_ID_EXT;
    core_p->flags = (uint8_t)((hw_p->id & BXCAN_ID_EXT) != 0u ? CAN_FRAME_FLAG_EXT : 0u);
    core_p->dlc = hw_p->dlc;
    for (uint32_t k = 0; k < CAN_FRAME_DATA_MAX; ++k) {
        core_p->data[k] = hw_p->data[k];
    }
}

static bool send_one(const can_frame_t *core_p) {
    bxcan_frame hw;
    hw.id = core_p->id | ((core_p->flags & CAN_FRAME_FLAG_EXT) != 0u ? BXCAN_ID_EXT : 0u);
    hw.dlc = core_p->dlc;
    for (uint32_t k = 0; k < CAN_FRAME_DATA_MAX; ++k) {
        hw.data[k] = core_p->data[k];
    }
    if (bxcan_send(&hw)) {
        ++stm32_port_status.frames_out;
        return true;
    }
    ++stm32_port_status.tx_refused;
    return false;
}

/* Send what the core emitted, in order. If the driver refuses one, tell the
 * core (it latches FAULT TX_FAILED) and send its zero-torque answer once,
 * best effort, as fw.h prescribes. */
static void send_all(const fw_out_frames *out_p) {
    for (uint8_t i = 0; i < out_p->count; ++i) {
        if (!send_one(&out_p->frame[i])) {
            fw_out_frames fail;
            fw_on_tx_failed(&fw, &fail);
            for (uint8_t j = 0; j < fail.count; ++j) {
                (void)send_one(&fail.frame[j]);
            }
            return;
        }
    }
}

int main(void) {
    stm32_port_status.reset_cause = RCC_CSR;
    RCC_CSR |= RCC_CSR_RMVF; /* clear the flags so the next reset reports only itself */
    stm32_port_status.hse_ok = clock_init_168mhz();
    timebase_init();
    fw_init(&fw, &OISMC_CONFIG);
    stm32_port_status.can_init =
        (uint8_t)bxcan_init(rx_filters, sizeof rx_filters / sizeof rx_filters[0]);
    (void)twmr_build_id.magic[0]; /* keep the build ID referenced (it is also KEEP in the linker script) */
    iwdg_start();
    {
        fw_out_frames boot; /* FwIdentity: the host refuses another protocol version or design */
        fw_on_boot(&fw, &boot);
        send_all(&boot);
    }

    uint32_t ticks_done = timebase_ticks();
    for (;;) {
        bxcan_frame rx;
        while (bxcan_receive(&rx)) {
            can_frame_t in;
            fw_out_frames out;
            to_core(&rx, &in);
            ++stm32_port_status.frames_in;
            fw_on_frame(&fw, &in, &out);
            send_all(&out);
        }
        const uint32_t now = timebase_ticks();
        while (ticks_done != now) {
            fw_out_frames out;
            ++ticks_done;
            fw_on_tick(&fw, &out);
            send_all(&out);
            bxcan_poll();
            bxcan_get_stats(&stm32_port_status.can);
            ++stm32_port_status.ticks;
            /* Fed once per processed control tick: a stuck loop, a dead
             * timer or a flood that starves the ticks all end in a reset. */
            iwdg_refresh();
        }
        /* Sleep until the next interrupt. PRIMASK set around the check so an
         * interrupt between "nothing to do" and WFI still wakes the WFI. */
        __asm__ volatile("cpsid i" ::: "memory");
        if (!bxcan_rx_pending() && timebase_ticks() == ticks_done) {
            __asm__ volatile("wfi");
        }
        __asm__ volatile("cpsie i" ::: "memory");
    }
}
