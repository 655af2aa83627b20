/* The firmware's mode state machine (IDLE / RUN / FAULT), its one fault enum and the sensor watchdog.
 *
 *            ENABLE                       fault (any mode)
 *   IDLE ------------> RUN     IDLE/RUN -----------------> FAULT (latched, zero torque)
 *   IDLE <------------ RUN     IDLE     <----------------- FAULT
 *            DISABLE                       CLEAR_FAULT (the only way out)
 *
 * Requests that do not apply in the current mode (ENABLE in RUN or FAULT,
 * DISABLE outside RUN, CLEAR_FAULT outside FAULT) change nothing. The first
 * fault latches: a later one does not overwrite the code of the root cause.
 */
#ifndef TWMR_MODE_H
#define TWMR_MODE_H

#include <stdbool.h>
#include <stdint.h>

/* Control periods in RUN without a complete valid sensor set before FAULT
 * (WATCHDOG): 4 x Ts = 20 ms at Ts = 5 ms. docs/protocol.md ("Watchdog")
 * says why 4. */
#define MODE_WATCHDOG_PERIODS (4u)

/* |pitch| above this latches FAULT (TILT_LIMIT) in RUN: pi/2 rad in the
 * 2^-13 rad LSB of Imu.Pitch, round(pi/2 * 8192) = 12868. Beyond it the
 * chassis lies on the ground: the simulator calls that "fallen" too. */
#define MODE_TILT_LIMIT_RAW (12868)

typedef enum {
    FW_MODE_IDLE = 0,
    FW_MODE_RUN = 1,
    FW_MODE_FAULT = 2
} fw_mode_t;

/* ONE fault enum, fixed numbers: they travel in FwStatus.FaultCode and the
 * DBC's value table names them. Append only; never renumber. */
typedef enum {
    FW_FAULT_NONE = 0,       /* no fault (IDLE or RUN) */
    FW_FAULT_WATCHDOG = 1,   /* MODE_WATCHDOG_PERIODS periods in RUN without a valid sensor set */
    FW_FAULT_TILT_LIMIT = 2, /* |pitch| > MODE_TILT_LIMIT_RAW in RUN: the robot fell over */
    FW_FAULT_TX_FAILED = 3,  /* the port could not queue a frame (bus-off, no buffer) */
    FW_FAULT_CLOCK_LOST = 4, /* clock from CAN (lockstep HIL): no valid SimClock in RUN for the port's timeout */
    FW_FAULT_AXIS_ERROR = 5, /* ODrive profile: a Heartbeat in RUN reports a nonzero Axis_Error */
    FW_FAULT_NODE_STALE = 6  /* ODrive profile: an axis' encoder estimates or heartbeat stopped in RUN (fw.h) */
} fw_fault_t;

/* HostCommand.ModeRequest values (DBC value table). */
typedef enum {
    MODE_REQ_NONE = 0,
    MODE_REQ_ENABLE = 1,
    MODE_REQ_DISABLE = 2,
    MODE_REQ_CLEAR_FAULT = 3,
    MODE_REQ_IDENTIFY = 4 /* answered with FwIdentity by fw.c; no mode change */
} mode_request_t;

typedef enum {
    MODE_TR_NONE = 0,     /* nothing changed */
    MODE_TR_ENABLED = 1,  /* IDLE -> RUN: reset the controller */
    MODE_TR_DISABLED = 2, /* RUN -> IDLE */
    MODE_TR_FAULTED = 3,  /* IDLE/RUN -> FAULT */
    MODE_TR_CLEARED = 4   /* FAULT -> IDLE */
} mode_transition_t;

typedef struct {
    fw_mode_t mode;
    fw_fault_t fault;       /* FW_FAULT_NONE unless mode is FAULT */
    uint8_t missed_periods; /* consecutive ticks in RUN without a control step */
    uint8_t steps_pending;  /* control steps since the last clock event (saturating): each credits one period */
} mode_state;

void mode_init(mode_state *st_p);
/* A valid HostCommand's request (values outside mode_request_t never get here). */
mode_transition_t mode_on_request(mode_state *st_p, uint8_t request);
/* A complete valid sensor set arrived: feeds the watchdog, checks the tilt limit in RUN. */
mode_transition_t mode_on_step(mode_state *st_p, int16_t pitch_raw);
/* One control period of the clock elapsed: the watchdog. A period is missed unless a control step
 * since the last clock event is left to credit it; one clock event (the port's timer: one period; a
 * SimClock frame: every period it reports) credits each step to at most one period, earliest first. */
mode_transition_t mode_on_tick(mode_state *st_p);
/* The clock event's periods are all told: steps beyond them credit nothing (two sets in one period
 * of the port's timer still count as one, so the watchdog never banks a period). */
void mode_on_clock_done(mode_state *st_p);
/* Latch a fault (from any mode; in FAULT the first code stays). */
mode_transition_t mode_fault(mode_state *st_p, fw_fault_t fault);

#endif /* TWMR_MODE_H */
