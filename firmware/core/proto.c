/* Frame checks and sensor-set assembly (see proto.h for the order of the checks). */
#include "proto.h"

#include "bus_config.h"
#include "twmr.h"
#include "twmr_e2e.h"

#define PROTO_COUNTER_INVALID (0x0Fu)
#define PROTO_SET_POISONED (0x80u) /* pending_mask: a frame of the open set failed its range check */

/* 256-entry table of CRC-8H2F (generated from twmr.e2e): one lookup per byte
 * keeps the CRC of a frame at 9 lookups, cheap enough for an ISR on a Cortex-M. */
static const uint8_t proto_crc8_table[256] = TWMR_E2E_CRC8_TABLE_INIT;

uint8_t proto_crc8_update(uint8_t reg, const uint8_t *data_p, size_t len)
{
    size_t i;
    for (i = 0u; i < len; i++) {
        reg = proto_crc8_table[(uint8_t)(reg ^ data_p[i])];
    }
    return reg;
}

uint8_t proto_e2e_crc(uint16_t data_id, const uint8_t data[CAN_FRAME_DATA_MAX])
{
    uint8_t id_bytes[2];
    uint8_t reg;
    id_bytes[0] = (uint8_t)(data_id & 0xFFu);
    id_bytes[1] = (uint8_t)(data_id >> 8);
    reg = proto_crc8_update(0x00u, id_bytes, 2u);
    return proto_crc8_update(reg, &data[1], CAN_FRAME_DATA_MAX - 1u);
}

void proto_e2e_protect(uint16_t data_id, uint8_t data[CAN_FRAME_DATA_MAX], uint8_t counter)
{
    data[1] = (uint8_t)((data[1] & 0xF0u) | (counter & 0x0Fu));
    data[0] = proto_e2e_crc(data_id, data);
}

uint8_t proto_next_counter(uint8_t counter)
{
    return (uint8_t)((counter + 1u) % TWMR_E2E_COUNTER_MODULUS);
}

uint8_t proto_counter_delta(uint8_t last, uint8_t received)
{
    return (uint8_t)((received + TWMR_E2E_COUNTER_MODULUS - last) % TWMR_E2E_COUNTER_MODULUS);
}

void proto_init(proto_state *st_p)
{
    unsigned i;
    for (i = 0u; i < (unsigned)PROTO_RX_MESSAGES; i++) {
        st_p->seen[i] = false;
        st_p->last_counter[i] = 0u;
    }
    for (i = 0u; i < (unsigned)PROTO_REJ_CLASSES; i++) {
        st_p->rejects[i] = 0u;
    }
    st_p->incomplete_sets = 0u;
    st_p->lost_frames = 0u;
    st_p->pending_mask = 0u;
    st_p->pending_counter = 0u;
    st_p->fresh_mask = 0u;
    for (i = 0u; i < 3u; i++) {
        st_p->fresh_counter[i] = 0u;
        st_p->fresh_age[i] = 0u;
    }
    st_p->stale_sets = 0u;
    st_p->pending.pitch_raw = 0;
    st_p->pending.pitch_rate_raw = 0;
    st_p->pending.yaw_rate_raw = 0;
    st_p->pending.enc_left_raw = 0;
    st_p->pending.enc_right_raw = 0;
    st_p->pending.speed_left_raw = 0;
    st_p->pending.speed_right_raw = 0;
    st_p->pending.position_ref_raw = 0;
    st_p->pending.heading_ref_raw = 0;
    st_p->position_ref_raw = 0;
    st_p->heading_ref_raw = 0;
    st_p->accept_clock = false;
    st_p->clock_seen = false;
    st_p->clock_tick = 0u;
}

static proto_event proto_reject(proto_state *st_p, proto_reject_t why)
{
    proto_event ev;
    st_p->rejects[why]++; /* uint32: wraps after 4e9 rejections, well defined */
    ev.kind = PROTO_EV_REJECTED;
    ev.reject = why;
    ev.mode_request = 0u;
    ev.set_counter = 0u;
    ev.clock_ticks = 0u;
    return ev;
}

static proto_event proto_event_of(proto_event_kind_t kind)
{
    proto_event ev;
    ev.kind = kind;
    ev.reject = PROTO_REJ_WRONG_ID;
    ev.mode_request = 0u;
    ev.set_counter = 0u;
    ev.clock_ticks = 0u;
    return ev;
}

/* Steps 2-4 for a frame classified as `rx` (step 1): PROTO_REJ_CLASSES when it passes, else the class
 * to count. On a pass the counter is taken as the new reference. */
static proto_reject_t proto_gate(proto_state *st_p, proto_rx_t rx, uint16_t data_id, const can_frame_t *frame_p)
{
    uint8_t counter;
    /* 2. DLC */
    if (frame_p->dlc != CAN_FRAME_DATA_MAX) {
        return PROTO_REJ_WRONG_DLC;
    }
    /* 3. E2E: counter 15 is not a counter (profile 11), then the CRC */
    counter = (uint8_t)(frame_p->data[1] & 0x0Fu);
    if (counter == PROTO_COUNTER_INVALID || frame_p->data[0] != proto_e2e_crc(data_id, frame_p->data)) {
        return PROTO_REJ_BAD_CRC;
    }
    /* 4. alive counter, the receive window of E2E profiles 4-7 (twmr.e2e.check_counter):
     * delta 1 OK, 2..TWMR_E2E_MAX_DELTA_COUNTER OKSOMELOST (accepted, delta - 1
     * frames counted as lost), 0 REPEATED (rejected, the reference stays: the
     * replayed frame is old news), else WRONGSEQUENCE (rejected, the reference
     * moves, so the sequence resynchronises on the next frame). */
    if (st_p->seen[rx]) {
        uint8_t delta = proto_counter_delta(st_p->last_counter[rx], counter);
        if (delta == 0u) {
            return PROTO_REJ_REPEATED_COUNTER;
        }
        if (delta > TWMR_E2E_MAX_DELTA_COUNTER) {
            st_p->last_counter[rx] = counter;
            return PROTO_REJ_SKIPPED_COUNTER;
        }
        st_p->lost_frames += (uint32_t)(delta - 1u);
    }
    st_p->seen[rx] = true;
    st_p->last_counter[rx] = counter;
    return PROTO_REJ_CLASSES;
}

bool proto_accept_protected(proto_state *st_p, proto_rx_t rx, uint16_t data_id, const can_frame_t *frame_p)
{
    proto_reject_t why = proto_gate(st_p, rx, data_id, frame_p);
    if (why != PROTO_REJ_CLASSES) {
        (void)proto_reject(st_p, why);
        return false;
    }
    return true;
}

void proto_count_reject(proto_state *st_p, proto_reject_t why)
{
    (void)proto_reject(st_p, why);
}

/* Step 1: which consumed message is this, and its data ID; false if none. */
static bool proto_classify(const proto_state *st_p, const can_frame_t *frame_p, proto_rx_t *rx_p, uint16_t *data_id_p)
{
    if ((frame_p->flags & (CAN_FRAME_FLAG_EXT | CAN_FRAME_FLAG_RTR)) != 0u) {
        return false;
    }
    switch (frame_p->id) {
    case TWMR_HOST_COMMAND_FRAME_ID:
        *rx_p = PROTO_RX_COMMAND;
        *data_id_p = TWMR_HOST_COMMAND_E2E_DATA_ID;
        return true;
#if BUS_PROFILE != BUS_PROFILE_ODRIVE /* the ODrive profile's sensors are the IMU Sample and the drives (fw.c) */
    case TWMR_IMU_FRAME_ID:
        *rx_p = PROTO_RX_IMU;
        *data_id_p = TWMR_IMU_E2E_DATA_ID;
        return true;
    case TWMR_WHEEL_LEFT_FRAME_ID:
        *rx_p = PROTO_RX_WHEEL_LEFT;
        *data_id_p = TWMR_WHEEL_LEFT_E2E_DATA_ID;
        return true;
    case TWMR_WHEEL_RIGHT_FRAME_ID:
        *rx_p = PROTO_RX_WHEEL_RIGHT;
        *data_id_p = TWMR_WHEEL_RIGHT_E2E_DATA_ID;
        return true;
#endif
    case TWMR_SIM_CLOCK_FRAME_ID:
        *rx_p = PROTO_RX_CLOCK;
        *data_id_p = TWMR_SIM_CLOCK_E2E_DATA_ID;
        return st_p->accept_clock;
    default:
        return false;
    }
}

/* Steps 5 and the set assembly, per message. Returns false if a value is out of range. */
static bool proto_take_command(proto_state *st_p, const uint8_t *data_p, uint8_t *mode_request_p)
{
    struct twmr_host_command_t msg;
    (void)twmr_host_command_unpack(&msg, data_p, CAN_FRAME_DATA_MAX);
    if (!twmr_host_command_mode_request_is_in_range(msg.mode_request)
        || !twmr_host_command_position_ref_is_in_range(msg.position_ref)
        || !twmr_host_command_heading_ref_is_in_range(msg.heading_ref)) {
        return false;
    }
    st_p->position_ref_raw = msg.position_ref;
    st_p->heading_ref_raw = msg.heading_ref;
    *mode_request_p = msg.mode_request;
    return true;
}

/* SimClock: the tick must advance by 1..PROTO_CLOCK_MAX_ADVANCE (uint32,
 * wrapping); the first one after boot only sets the reference. */
static bool proto_take_clock(proto_state *st_p, const uint8_t *data_p, uint16_t *ticks_p)
{
    struct twmr_sim_clock_t msg;
    uint32_t advance;
    (void)twmr_sim_clock_unpack(&msg, data_p, CAN_FRAME_DATA_MAX);
    if (!twmr_sim_clock_tick_is_in_range(msg.tick)) {
        return false;
    }
    if (!st_p->clock_seen) {
        st_p->clock_seen = true;
        st_p->clock_tick = msg.tick;
        *ticks_p = 0u;
        return true;
    }
    advance = msg.tick - st_p->clock_tick; /* uint32: wraps, well defined */
    if (advance == 0u || advance > PROTO_CLOCK_MAX_ADVANCE) {
        return false;
    }
    st_p->clock_tick = msg.tick;
    *ticks_p = (uint16_t)advance;
    return true;
}

static bool proto_take_imu(proto_state *st_p, const uint8_t *data_p)
{
    struct twmr_imu_t msg;
    (void)twmr_imu_unpack(&msg, data_p, CAN_FRAME_DATA_MAX);
    if (!twmr_imu_pitch_is_in_range(msg.pitch) || !twmr_imu_pitch_rate_is_in_range(msg.pitch_rate)
        || !twmr_imu_yaw_rate_is_in_range(msg.yaw_rate)) {
        return false;
    }
    st_p->pending.pitch_raw = msg.pitch;
    st_p->pending.pitch_rate_raw = msg.pitch_rate;
    st_p->pending.yaw_rate_raw = msg.yaw_rate;
    return true;
}

static bool proto_take_wheel_left(proto_state *st_p, const uint8_t *data_p)
{
    struct twmr_wheel_left_t msg;
    (void)twmr_wheel_left_unpack(&msg, data_p, CAN_FRAME_DATA_MAX);
    if (!twmr_wheel_left_enc_angle_is_in_range(msg.enc_angle) || !twmr_wheel_left_speed_is_in_range(msg.speed)) {
        return false;
    }
    st_p->pending.enc_left_raw = msg.enc_angle;
    st_p->pending.speed_left_raw = msg.speed;
    return true;
}

static bool proto_take_wheel_right(proto_state *st_p, const uint8_t *data_p)
{
    struct twmr_wheel_right_t msg;
    (void)twmr_wheel_right_unpack(&msg, data_p, CAN_FRAME_DATA_MAX);
    if (!twmr_wheel_right_enc_angle_is_in_range(msg.enc_angle) || !twmr_wheel_right_speed_is_in_range(msg.speed)) {
        return false;
    }
    st_p->pending.enc_right_raw = msg.enc_angle;
    st_p->pending.speed_right_raw = msg.speed;
    return true;
}

/* Index 0..2 of a pending_mask bit (0x01, 0x02, 0x04). */
static unsigned proto_slot(uint8_t bit)
{
    return bit == 0x01u ? 0u : (bit == 0x02u ? 1u : 2u);
}

static void proto_store_fresh(proto_state *st_p, uint8_t bit, uint8_t counter)
{
    unsigned i = proto_slot(bit);
    st_p->fresh_mask = (uint8_t)(st_p->fresh_mask | bit);
    st_p->fresh_counter[i] = counter;
    st_p->fresh_age[i] = 0u;
}

void proto_on_period(proto_state *st_p)
{
    unsigned i;
    for (i = 0u; i < 3u; i++) {
        if (st_p->fresh_age[i] < UINT8_MAX) {
            st_p->fresh_age[i]++;
        }
    }
}

/* The closing frame of set `counter` arrived without every message of the set: the missing ones
 * may be filled with their last values (already in .pending) if each is fresh enough. Both ages
 * are needed: the counter alone wraps after 15 sets, the clock alone stands still while the
 * lockstep simulator's clock is lost. A set poisoned by an out-of-range frame never completes. */
static bool proto_complete_with_fresh(const proto_state *st_p, uint8_t counter)
{
    uint8_t bit;
    if ((st_p->pending_mask & PROTO_SET_POISONED) != 0u) {
        return false;
    }
    for (bit = 0x01u; bit < 0x08u; bit = (uint8_t)(bit << 1u)) {
        unsigned i = proto_slot(bit);
        uint8_t age;
        if ((st_p->pending_mask & bit) != 0u) {
            continue;
        }
        age = proto_counter_delta(st_p->fresh_counter[i], counter);
        if ((st_p->fresh_mask & bit) == 0u || age == 0u || age > PROTO_SIGNAL_MAX_AGE
            || st_p->fresh_age[i] > PROTO_SIGNAL_MAX_AGE) {
            return false;
        }
    }
    return true;
}

proto_event proto_on_frame(proto_state *st_p, const can_frame_t *frame_p, oismc_input *in_p)
{
    proto_rx_t rx;
    uint16_t data_id;
    uint8_t counter;
    uint8_t mode_request = 0u;
    uint8_t bit;
    bool in_range;
    proto_event ev;
    proto_reject_t why;

    /* 1. ID */
    if (!proto_classify(st_p, frame_p, &rx, &data_id)) {
        return proto_reject(st_p, PROTO_REJ_WRONG_ID);
    }
    /* 2.-4. DLC, E2E, alive counter */
    why = proto_gate(st_p, rx, data_id, frame_p);
    if (why != PROTO_REJ_CLASSES) {
        return proto_reject(st_p, why);
    }
    counter = (uint8_t)(frame_p->data[1] & 0x0Fu);

    /* 5. range, and the message's effect */
    if (rx == PROTO_RX_COMMAND) {
        if (!proto_take_command(st_p, frame_p->data, &mode_request)) {
            return proto_reject(st_p, PROTO_REJ_OUT_OF_RANGE);
        }
        ev = proto_event_of(PROTO_EV_COMMAND);
        ev.mode_request = mode_request;
        return ev;
    }
    if (rx == PROTO_RX_CLOCK) {
        uint16_t ticks = 0u;
        if (!proto_take_clock(st_p, frame_p->data, &ticks)) {
            return proto_reject(st_p, PROTO_REJ_OUT_OF_RANGE);
        }
        ev = proto_event_of(PROTO_EV_CLOCK);
        ev.clock_ticks = ticks;
        return ev;
    }

    /* A sensor frame of a newer set ends the set being assembled, complete or not. */
    if (st_p->pending_mask != 0u && counter != st_p->pending_counter) {
        st_p->incomplete_sets++;
        st_p->pending_mask = 0u;
    }
    if (rx == PROTO_RX_IMU) {
        in_range = proto_take_imu(st_p, frame_p->data);
        bit = 0x01u;
    } else if (rx == PROTO_RX_WHEEL_LEFT) {
        in_range = proto_take_wheel_left(st_p, frame_p->data);
        bit = 0x02u;
    } else {
        in_range = proto_take_wheel_right(st_p, frame_p->data);
        bit = 0x04u;
    }
    if (!in_range) {
        /* The set of this counter can no longer complete (0x87 != 0x07); the
         * next set's first frame counts it as incomplete. The message's older
         * value is not fresher than this bad one: it completes no set either. */
        st_p->fresh_mask = (uint8_t)(st_p->fresh_mask & ~bit);
        st_p->pending_counter = counter;
        st_p->pending_mask = (uint8_t)(st_p->pending_mask | PROTO_SET_POISONED);
        return proto_reject(st_p, PROTO_REJ_OUT_OF_RANGE);
    }
    st_p->pending_counter = counter;
    st_p->pending_mask = (uint8_t)(st_p->pending_mask | bit);
    proto_store_fresh(st_p, bit, counter);
    if (st_p->pending_mask != PROTO_SET_COMPLETE) {
        if (rx != PROTO_RX_WHEEL_RIGHT || !proto_complete_with_fresh(st_p, counter)) {
            return proto_event_of(PROTO_EV_SENSOR);
        }
        st_p->stale_sets++;
    }
    st_p->pending_mask = 0u;
    *in_p = st_p->pending;
    in_p->position_ref_raw = st_p->position_ref_raw;
    in_p->heading_ref_raw = st_p->heading_ref_raw;
    ev = proto_event_of(PROTO_EV_STEP);
    ev.set_counter = counter;
    return ev;
}
