/* Frame checks and sensor-set assembly: the gate between the CAN bus and the controller.
 *
 * Every received frame goes through, in this order (docs/protocol.md):
 *   1. ID:    a standard data frame whose ID the firmware consumes
 *             (HostCommand, Imu, WheelLeft, WheelRight; SimClock only when
 *             proto_state.accept_clock is set: the lockstep simulator's clock);
 *   2. DLC:   exactly 8;
 *   3. E2E:   CRC-8H2F (profile 11 layout) under the message's data ID, counter != 15;
 *   4. alive counter: at most TWMR_E2E_MAX_DELTA_COUNTER ahead of the last accepted
 *             counter of the same message (a jump inside it is counted as lost frames;
 *             repeat: rejected; a larger jump: rejected and resynchronised);
 *   5. range: every signal inside its DBC range (the generated *_is_in_range).
 * A frame failing a check is counted in its class and goes no further: the
 * controller only ever sees the input of a complete, valid sensor set.
 *
 * No heap, no floating point; all state is in proto_state.
 */
#ifndef TWMR_PROTO_H
#define TWMR_PROTO_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "oismc.h"

#define CAN_FRAME_FLAG_EXT (0x01u) /* 29-bit identifier */
#define CAN_FRAME_FLAG_RTR (0x02u) /* remote transmission request */
#define CAN_FRAME_DATA_MAX (8u)

/* One classic CAN frame as every port hands it to the core. */
typedef struct {
    uint32_t id;   /* 11-bit identifier (29-bit with CAN_FRAME_FLAG_EXT), no flag bits */
    uint8_t flags; /* CAN_FRAME_FLAG_* */
    uint8_t dlc;   /* 0..8 */
    uint8_t data[CAN_FRAME_DATA_MAX];
} can_frame_t;

/* Rejection classes, fixed numbers (the FwRejects frame carries them in this order). */
typedef enum {
    PROTO_REJ_WRONG_ID = 0,
    PROTO_REJ_WRONG_DLC = 1,
    PROTO_REJ_BAD_CRC = 2,
    PROTO_REJ_REPEATED_COUNTER = 3,
    PROTO_REJ_SKIPPED_COUNTER = 4,
    PROTO_REJ_OUT_OF_RANGE = 5,
    PROTO_REJ_CLASSES = 6
} proto_reject_t;

/* The messages the firmware consumes (each has its own alive-counter sequence). */
typedef enum {
    PROTO_RX_COMMAND = 0,
    PROTO_RX_IMU = 1,
    PROTO_RX_WHEEL_LEFT = 2,
    PROTO_RX_WHEEL_RIGHT = 3,
    PROTO_RX_CLOCK = 4,
    PROTO_RX_MESSAGES = 5
} proto_rx_t;

/* The largest advance of SimClock.Tick one frame may carry: 1000 periods
 * (5 s at Ts = 5 ms). A frame whose tick does not advance by 1..this (time
 * going backwards, a replay of an old clock, a wild jump) is out of range. */
#define PROTO_CLOCK_MAX_ADVANCE (1000u)

typedef enum {
    PROTO_EV_REJECTED = 0, /* counted in .reject; nothing else happened */
    PROTO_EV_SENSOR = 1,   /* a valid sensor frame was stored; its set is not complete yet */
    PROTO_EV_STEP = 2,     /* a sensor set is complete: the oismc_input is filled in */
    PROTO_EV_COMMAND = 3,  /* a valid HostCommand: setpoints latched, .mode_request to act on */
    PROTO_EV_CLOCK = 4     /* a valid SimClock: .clock_ticks control periods elapsed (0 for the first) */
} proto_event_kind_t;

typedef struct {
    proto_event_kind_t kind;
    proto_reject_t reject; /* PROTO_EV_REJECTED */
    uint8_t mode_request;  /* PROTO_EV_COMMAND: 0 none, 1 enable, 2 disable, 3 clear fault */
    uint8_t set_counter;   /* PROTO_EV_STEP: the alive counter of the completed set */
    uint16_t clock_ticks;  /* PROTO_EV_CLOCK: periods since the last valid SimClock, 0..PROTO_CLOCK_MAX_ADVANCE */
} proto_event;

#define PROTO_SET_COMPLETE (0x07u) /* pending_mask with Imu, WheelLeft and WheelRight in */

/* Per-message freshness (docs/faults.md, "Per-message freshness"): when the set's closing frame
 * (WheelRight: the last of a set in ID order, so in the order the sender and CAN arbitration put it
 * on the wire) arrives and Imu or WheelLeft of that set is missing, the set completes with that
 * message's last valid value if it is at most this many periods old, by the sender's alive counter
 * (exactly that many sets earlier, at most) and by the firmware's own clock (proto_on_period calls
 * since it arrived). 0 is the strict rule (three frames of one counter). */
#define PROTO_SIGNAL_MAX_AGE (1u)

typedef struct {
    bool seen[PROTO_RX_MESSAGES];            /* a counter was accepted before */
    uint8_t last_counter[PROTO_RX_MESSAGES]; /* the reference of the counter check */
    uint32_t rejects[PROTO_REJ_CLASSES];     /* frames rejected per class (wrapping) */
    uint32_t incomplete_sets;                /* partial sets dropped because a newer one began */
    uint32_t lost_frames;                    /* frames skipped inside the counter window (OKSOMELOST) */
    uint8_t pending_mask;                    /* bit 0 Imu, 1 WheelLeft, 2 WheelRight */
    uint8_t pending_counter;                 /* alive counter of the set being assembled */
    oismc_input pending;                     /* sensor fields of that set */
    uint8_t fresh_mask;                      /* pending_mask bits whose message's last value may complete a set */
    uint8_t fresh_counter[3];                /* alive counter of that value: Imu, WheelLeft, WheelRight */
    uint8_t fresh_age[3];                    /* periods since it arrived (saturating) */
    uint32_t stale_sets;                     /* sets completed with an older value (PROTO_SIGNAL_MAX_AGE) */
    int32_t position_ref_raw;                /* latched from the last valid HostCommand */
    int16_t heading_ref_raw;
    bool accept_clock;   /* consume SimClock frames (else they are wrong ID) */
    bool clock_seen;     /* a SimClock tick was taken before */
    uint32_t clock_tick; /* the last valid SimClock.Tick */
} proto_state;

/* Everything cleared; accept_clock false (a port's own timer drives the ticks). */
void proto_init(proto_state *st_p);

/* Check one received frame; on PROTO_EV_STEP, *in_p is the complete input
 * (sensors of the set plus the latched setpoints). *in_p is untouched otherwise. */
proto_event proto_on_frame(proto_state *st_p, const can_frame_t *frame_p, oismc_input *in_p);

/* Steps 2-4 (DLC, E2E CRC and counter, alive-counter window) for a frame the caller classified as `rx`
 * under `data_id` (the ODrive profile's IMU Sample): false, counted in its class, if it fails. */
bool proto_accept_protected(proto_state *st_p, proto_rx_t rx, uint16_t data_id, const can_frame_t *frame_p);
/* Count one rejected frame in class `why` (a check made outside proto_on_frame). */
void proto_count_reject(proto_state *st_p, proto_reject_t why);

/* One control period of the firmware's clock elapsed: the stored sensor values age (freshness). */
void proto_on_period(proto_state *st_p);
/* CRC-8H2F (polynomial 0x2F, MSB first) register update, no init or final XOR. */
uint8_t proto_crc8_update(uint8_t reg, const uint8_t *data_p, size_t len);
/* The E2E CRC of an 8-byte frame: CRC-8H2F from 0x00 over data ID low, high, bytes 1..7. */
uint8_t proto_e2e_crc(uint16_t data_id, const uint8_t data[CAN_FRAME_DATA_MAX]);
/* Write counter (low nibble of byte 1, high nibble kept) and CRC (byte 0). */
void proto_e2e_protect(uint16_t data_id, uint8_t data[CAN_FRAME_DATA_MAX], uint8_t counter);
/* 0, 1, ..., 14, 0, ... */
uint8_t proto_next_counter(uint8_t counter);
/* How far received is ahead of last modulo 15: 1 the successor, 0 a repeat. */
uint8_t proto_counter_delta(uint8_t last, uint8_t received);

#endif /* TWMR_PROTO_H */
