/* The firmware core as one pure state machine: a frame (or a clock tick) in, frames out.
 *
 * Every port (Linux SocketCAN, QEMU, STM32 bxCAN) does only this:
 *
 *     fw_init(&fw, &OISMC_CONFIG);
 *     on each received frame:  fw_on_frame(&fw, &frame, &out); send out.frame[0..count-1] in order
 *     every control period Ts: fw_on_tick(&fw, &out);           send them likewise
 *     if a send fails:         fw_on_tx_failed(&fw, &out);      send them (best effort, once)
 *
 * Lockstep HIL (time belongs to the simulator, as in PX4 lockstep): after
 * fw_set_clock(&fw, FW_CLOCK_CAN) the port has no timer; each valid SimClock
 * frame runs, inside fw_on_frame, the (Tick - last Tick) periods it reports,
 * exactly as that many fw_on_tick calls would. If no valid SimClock arrives
 * in RUN for the port's own (wall-clock, generous) timeout, the port calls
 * fw_on_clock_lost(): the simulator or the bus died, FAULT CLOCK_LOST.
 *
 * Nothing here knows about time, sockets or interrupts; all state is in
 * fw_state (no heap, no globals), so the same core runs everywhere and the
 * C unit test drives it frame by frame.
 *
 * Outputs (docs/protocol.md, "Frames the firmware sends"):
 *   - a complete sensor set -> TorqueCommand (zero unless RUN), FwStatus,
 *     FwTelemetry, and FwRejects if a frame was rejected since the last one;
 *   - a mode change by command -> FwStatus (RUN -> IDLE: an unsolicited
 *     zero TorqueCommand first);
 *   - entering FAULT outside a step (watchdog, TX failure) -> unsolicited
 *     zero TorqueCommand and FwStatus;
 *   - every FW_HEARTBEAT_TICKS ticks -> FwStatus and FwRejects;
 *   - boot (fw_on_boot) and HostCommand IDENTIFY -> FwIdentity (protocol
 *     version, design hash), so a host refuses a board of another protocol or design.
 */
#ifndef TWMR_FW_H
#define TWMR_FW_H

#include <stdbool.h>
#include <stdint.h>

#include "bus_config.h" /* generated from the design's [bus]: BUS_PROFILE picks the profile at build time */
#include "mode.h"
#include "oismc.h"
#include "proto.h"

#if BUS_PROFILE == BUS_PROFILE_ODRIVE
#include "estimator.h"
#include "f32q.h"
#endif

/* The most frames one call can emit. twmr: torque, status, telemetry, rejects.
 * odrive: per axis Clear_Errors / Set_Controller_Mode / Set_Input_Torque / Set_Axis_State
 * (at most two of them in one call), plus status, telemetry, rejects and identity. */
#define FW_MAX_OUT_FRAMES_TWMR (4u)
#define FW_MAX_OUT_FRAMES_ODRIVE (10u)
#if BUS_PROFILE == BUS_PROFILE_ODRIVE
#define FW_MAX_OUT_FRAMES FW_MAX_OUT_FRAMES_ODRIVE
#else
#define FW_MAX_OUT_FRAMES FW_MAX_OUT_FRAMES_TWMR
#endif
/* ODrive profile, the freshness watchdog of each axis (in RUN, control periods):
 * no valid Get_Encoder_Estimates for this many periods, or no Heartbeat for
 * FW_ODRIVE_HEARTBEAT_STALE_TICKS (bus_config.h: three of ODrive's default
 * 100 ms periods at the design's Ts), latches FAULT NODE_STALE. 4 periods as
 * the sensor watchdog (MODE_WATCHDOG_PERIODS) with encoder estimates every Ts.
 * FW_HEARTBEAT_TICKS (bus_config.h): the 100 ms heartbeat at the design's Ts. */
#define FW_ODRIVE_ENC_STALE_TICKS (4u)
#if !defined(FW_HEARTBEAT_TICKS) || !defined(FW_ODRIVE_HEARTBEAT_STALE_TICKS)
#error "bus_config.h defines the tick counts of the fixed periods: regenerate it with twmr codegen"
#endif
/* TorqueCommand/FwTelemetry.SensorCounter of a frame that answers no sensor set. */
#define FW_UNSOLICITED (0x0Fu)
/* FwTelemetry.S1/S2 are 24-bit: saturate to +-(2^23 - 1). */
#define FW_S_MAX (8388607)
/* FwTelemetry.S1/S2 LSB: 2^-16 N*m*s, whatever the design's format. */
#define FW_S_WIRE_FRAC (16)

typedef struct {
    can_frame_t frame[FW_MAX_OUT_FRAMES];
    uint8_t count;
} fw_out_frames;

/* The firmware's transmit messages, each with its own alive counter. */
typedef enum {
    FW_TX_TORQUE = 0,
    FW_TX_STATUS = 1,
    FW_TX_TELEMETRY = 2,
    FW_TX_REJECTS = 3,
    FW_TX_IDENTITY = 4,
    FW_TX_MESSAGES = 5
} fw_tx_t;

/* Where the control periods come from. */
typedef enum {
    FW_CLOCK_PORT = 0, /* the port's timer calls fw_on_tick (default; a real robot) */
    FW_CLOCK_CAN = 1   /* SimClock frames (lockstep HIL): the port calls no fw_on_tick */
} fw_clock_t;

#if BUS_PROFILE == BUS_PROFILE_ODRIVE
#define FW_AXES (2u)
/* One ODrive axis as the firmware sees it (CANSimple, firmware/can/odrive.dbc). */
typedef struct {
    int32_t enc_raw;     /* last valid Pos_Estimate as wheel encoder counts (4096 per wheel turn) */
    int16_t speed_raw;   /* last valid Vel_Estimate as wheel speed, 2^-9 rad/s */
    uint32_t enc_age;    /* control periods since the last valid encoder estimates (saturates) */
    uint32_t hb_age;     /* control periods since the last Heartbeat (saturates) */
    uint32_t axis_error; /* Axis_Error of the last Heartbeat */
    uint8_t axis_state;  /* Axis_State of the last Heartbeat */
} fw_axis;
#endif

typedef struct {
    const oismc_config *cfg_p;
    proto_state proto;
    mode_state mode;
    oismc_state ctl;
    uint32_t steps_done;       /* complete sensor sets since boot (the wire carries mod 2^16) */
    uint32_t saturation_count; /* steps whose torque hit the limit (wire: mod 2^16) */
    uint8_t tx_counter[FW_TX_MESSAGES];
    uint32_t ticks_since_heartbeat;
    uint32_t rejects_reported; /* sum of proto.rejects when FwRejects was last sent */
    uint32_t controller_steps; /* calls of oismc_step (the unit test checks it) */
    fw_clock_t clock;          /* FW_CLOCK_PORT unless fw_set_clock said otherwise */
    uint32_t clock_frames;     /* valid SimClock frames taken (a port watches it for its timeout) */
#if BUS_PROFILE == BUS_PROFILE_ODRIVE
    est_state est;            /* the attitude estimator, fed by every valid IMU Sample */
    fw_axis axis[FW_AXES];    /* left, right */
    f32q_rejects f32_rejects; /* float32 values from the drives rejected, per class */
    uint8_t imu_counter;      /* alive counter of the last valid IMU Sample (FwTelemetry.SensorCounter) */
#endif
} fw_state;

void fw_init(fw_state *st_p, const oismc_config *cfg_p);
/* Choose the clock (call after fw_init, before the first frame). */
void fw_set_clock(fw_state *st_p, fw_clock_t clock);
/* Once, after fw_init/fw_set_clock, when the port can send: FwIdentity. */
void fw_on_boot(fw_state *st_p, fw_out_frames *out_p);
void fw_on_frame(fw_state *st_p, const can_frame_t *in_p, fw_out_frames *out_p);
void fw_on_tick(fw_state *st_p, fw_out_frames *out_p);
/* The port could not queue a frame: latch FAULT (TX_FAILED), emit the zero torque and status. */
void fw_on_tx_failed(fw_state *st_p, fw_out_frames *out_p);
/* FW_CLOCK_CAN: no valid SimClock for the port's timeout. In RUN: latch FAULT
 * (CLOCK_LOST), emit the zero torque and status; outside RUN: nothing. */
void fw_on_clock_lost(fw_state *st_p, fw_out_frames *out_p);

/* Read-only views of the core state: ports use these, never fw_state's members. */
fw_mode_t fw_mode(const fw_state *st_p);
fw_fault_t fw_fault(const fw_state *st_p);
uint32_t fw_steps_done(const fw_state *st_p);
uint32_t fw_clock_frames(const fw_state *st_p);
/* Frames rejected in class `why` since boot (wrapping uint32). */
uint32_t fw_rejects(const fw_state *st_p, proto_reject_t why);
/* Frames skipped inside the alive-counter window (OKSOMELOST) since boot (wrapping uint32). */
uint32_t fw_lost_frames(const fw_state *st_p);
#if BUS_PROFILE == BUS_PROFILE_ODRIVE
/* float32 values from the drives rejected since boot, per class (each also counted as OUT_OF_RANGE). */
const f32q_rejects *fw_f32_rejects(const fw_state *st_p);
#endif

#endif /* TWMR_FW_H */
