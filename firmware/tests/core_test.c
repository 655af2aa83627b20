/* Unit tests of the firmware core (proto + mode + fw) driven frame by frame through fw_on_frame / fw_on_tick.
 *
 * The controller is replaced by a spy (oismc_reset / oismc_step defined
 * here), so every test can assert what the controller saw, and that it saw
 * nothing of a rejected frame. Built and run by tests/test_firmware_core.py
 * under UBSan + ASan:
 *
 *   core_test --list     names of the tests
 *   core_test NAME...    run those ("all" = every test); prints "ok NAME" or
 *                        "FAIL NAME: file:line: what", exit status 1 on any failure
 *   core_test --dump     hex of every frame a scripted run emits, one per line
 *                        "ID DATA" (the Python side checks them against the DBC
 *                        and the autosar-e2e oracle)
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fw.h"
#include "twmr.h"
#include "twmr_e2e.h"

/* ------------------------------------------------------------ spy controller */
static unsigned spy_steps;
static unsigned spy_resets;
static oismc_input spy_last;
static const oismc_config spy_cfg; /* zero: the spy ignores it */

void oismc_reset(oismc_state *st_p)
{
    (void)st_p;
    spy_resets++;
}

/* Torque = a fingerprint of the input, so a test can tell which input produced it. */
void oismc_step(const oismc_config *cfg_p, oismc_state *st_p, const oismc_input *in_p, oismc_output *out_p)
{
    (void)cfg_p;
    (void)st_p;
    spy_steps++;
    spy_last = *in_p;
    memset(out_p, 0, sizeof(*out_p));
    out_p->torque_raw[0] = (int16_t)(in_p->pitch_raw / 2);
    out_p->torque_raw[1] = (int16_t)(in_p->yaw_rate_raw / 2);
    out_p->s_raw[0] = (int32_t)in_p->pitch_rate_raw * 1000;
    out_p->s_raw[1] = -(int32_t)in_p->speed_left_raw;
    out_p->saturation_count = spy_steps;
}

/* ------------------------------------------------------------------ helpers */
static int failures;
static const char *current;

#define CHECK(cond)                                                                  \
    do {                                                                             \
        if (!(cond)) {                                                               \
            printf("FAIL %s: %s:%d: %s\n", current, __FILE__, __LINE__, #cond);      \
            failures++;                                                              \
            return;                                                                  \
        }                                                                            \
    } while (0)

static fw_state fw;
static fw_out_frames out;

static void reset_all(void)
{
    spy_steps = 0u;
    spy_resets = 0u;
    memset(&spy_last, 0, sizeof(spy_last));
    fw_init(&fw, &spy_cfg);
    out.count = 0u;
}

static can_frame_t frame_of(uint32_t id, const uint8_t *data_p, uint16_t data_id, uint8_t counter)
{
    can_frame_t f;
    f.id = id;
    f.flags = 0u;
    f.dlc = 8u;
    memcpy(f.data, data_p, 8u);
    proto_e2e_protect(data_id, f.data, counter);
    return f;
}

static can_frame_t imu(uint8_t counter, int16_t pitch, int16_t rate, int16_t yaw)
{
    struct twmr_imu_t m;
    uint8_t b[8];
    twmr_imu_init(&m);
    m.pitch = pitch;
    m.pitch_rate = rate;
    m.yaw_rate = yaw;
    twmr_imu_pack(b, &m, sizeof(b));
    return frame_of(TWMR_IMU_FRAME_ID, b, TWMR_IMU_E2E_DATA_ID, counter);
}

static can_frame_t wheel(int right, uint8_t counter, int32_t enc, int16_t speed)
{
    uint8_t b[8];
    if (right) {
        struct twmr_wheel_right_t m;
        twmr_wheel_right_init(&m);
        m.enc_angle = enc;
        m.speed = speed;
        twmr_wheel_right_pack(b, &m, sizeof(b));
        return frame_of(TWMR_WHEEL_RIGHT_FRAME_ID, b, TWMR_WHEEL_RIGHT_E2E_DATA_ID, counter);
    } else {
        struct twmr_wheel_left_t m;
        twmr_wheel_left_init(&m);
        m.enc_angle = enc;
        m.speed = speed;
        twmr_wheel_left_pack(b, &m, sizeof(b));
        return frame_of(TWMR_WHEEL_LEFT_FRAME_ID, b, TWMR_WHEEL_LEFT_E2E_DATA_ID, counter);
    }
}

static can_frame_t command(uint8_t counter, uint8_t request, int32_t pos, int16_t heading)
{
    struct twmr_host_command_t m;
    uint8_t b[8];
    twmr_host_command_init(&m);
    m.mode_request = request;
    m.position_ref = pos;
    m.heading_ref = heading;
    twmr_host_command_pack(b, &m, sizeof(b));
    return frame_of(TWMR_HOST_COMMAND_FRAME_ID, b, TWMR_HOST_COMMAND_E2E_DATA_ID, counter);
}

static void feed(const can_frame_t *f_p)
{
    fw_on_frame(&fw, f_p, &out);
}

static void tick(void)
{
    fw_on_tick(&fw, &out);
}

/* The sensor set of one step; pitch etc. derived from c so sets differ. */
static void send_set(uint8_t c)
{
    can_frame_t f;
    f = imu(c, (int16_t)(100 + c), (int16_t)(-20 - c), (int16_t)(30 + c));
    feed(&f);
    f = wheel(0, c, 1000 + c, (int16_t)(5 + c));
    feed(&f);
    f = wheel(1, c, -2000 - c, (int16_t)(-6 - c));
    feed(&f);
}

static uint8_t cmd_counter;
static void send_command(uint8_t request)
{
    can_frame_t f = command(cmd_counter, request, 0, 0);
    cmd_counter = proto_next_counter(cmd_counter);
    feed(&f);
}

static const can_frame_t *find_out(uint32_t id)
{
    unsigned i;
    for (i = 0u; i < out.count; i++) {
        if (out.frame[i].id == id) {
            return &out.frame[i];
        }
    }
    return NULL;
}

static int e2e_ok(const can_frame_t *f_p, uint16_t data_id)
{
    return f_p->dlc == 8u && (f_p->data[1] & 0x0Fu) != 0x0Fu && f_p->data[0] == proto_e2e_crc(data_id, f_p->data);
}

static struct twmr_torque_command_t torque_of(const can_frame_t *f_p)
{
    struct twmr_torque_command_t m;
    twmr_torque_command_unpack(&m, f_p->data, 8u);
    return m;
}

static struct twmr_fw_status_t status_of(const can_frame_t *f_p)
{
    struct twmr_fw_status_t m;
    twmr_fw_status_unpack(&m, f_p->data, 8u);
    return m;
}

static uint32_t rejects_sum(void)
{
    uint32_t s = 0u;
    unsigned i;
    for (i = 0u; i < (unsigned)PROTO_REJ_CLASSES; i++) {
        s += fw.proto.rejects[i];
    }
    return s;
}

/* A running firmware that has answered one set (counter 0) in RUN. */
static void start_running(void)
{
    reset_all();
    cmd_counter = 0u;
    send_command(MODE_REQ_ENABLE);
    send_set(0u);
}

/* Feed a bad frame to a running firmware and check it was counted in class
 * `why` (and nothing else), produced no output and reached no controller;
 * then the next good set still runs and reports the counter in FwRejects. */
static void expect_rejected(const can_frame_t *bad_p, proto_reject_t why, int *ok_p)
{
    uint32_t before[PROTO_REJ_CLASSES];
    unsigned steps = spy_steps;
    unsigned i;
    *ok_p = 0;
    memcpy(before, fw.proto.rejects, sizeof(before));
    feed(bad_p);
    CHECK(out.count == 0u);
    CHECK(spy_steps == steps);
    for (i = 0u; i < (unsigned)PROTO_REJ_CLASSES; i++) {
        CHECK(fw.proto.rejects[i] == before[i] + (i == (unsigned)why ? 1u : 0u));
    }
    *ok_p = 1;
}

static void expect_reported(proto_reject_t why, uint8_t count)
{
    const can_frame_t *r = find_out(TWMR_FW_REJECTS_FRAME_ID);
    struct twmr_fw_rejects_t m;
    uint8_t got[PROTO_REJ_CLASSES];
    CHECK(r != NULL);
    CHECK(e2e_ok(r, TWMR_FW_REJECTS_E2E_DATA_ID));
    twmr_fw_rejects_unpack(&m, r->data, 8u);
    got[PROTO_REJ_WRONG_ID] = m.wrong_id;
    got[PROTO_REJ_WRONG_DLC] = m.wrong_dlc;
    got[PROTO_REJ_BAD_CRC] = m.bad_crc;
    got[PROTO_REJ_REPEATED_COUNTER] = m.repeated_counter;
    got[PROTO_REJ_SKIPPED_COUNTER] = m.skipped_counter;
    got[PROTO_REJ_OUT_OF_RANGE] = m.out_of_range;
    CHECK(got[why] == count);
}

/* -------------------------------------------------------------------- tests */
static void test_valid_set_runs_one_control_step(void)
{
    const can_frame_t *t;
    struct twmr_torque_command_t m;
    can_frame_t f;
    reset_all();
    f = command(0u, MODE_REQ_ENABLE, 12345, -678);
    feed(&f);
    CHECK(fw.mode.mode == FW_MODE_RUN);
    CHECK(spy_resets == 2u); /* fw_init, then the enable */
    send_set(3u);
    CHECK(spy_steps == 1u);
    CHECK(spy_last.pitch_raw == 103 && spy_last.pitch_rate_raw == -23 && spy_last.yaw_rate_raw == 33);
    CHECK(spy_last.enc_left_raw == 1003 && spy_last.speed_left_raw == 8);
    CHECK(spy_last.enc_right_raw == -2003 && spy_last.speed_right_raw == -9);
    CHECK(spy_last.position_ref_raw == 12345 && spy_last.heading_ref_raw == -678);
    CHECK(out.count == 3u); /* torque, status, telemetry: no rejects to report */
    CHECK(out.frame[0].id == TWMR_TORQUE_COMMAND_FRAME_ID);
    CHECK(out.frame[1].id == TWMR_FW_STATUS_FRAME_ID);
    CHECK(out.frame[2].id == TWMR_FW_TELEMETRY_FRAME_ID);
    t = &out.frame[0];
    CHECK(e2e_ok(t, TWMR_TORQUE_COMMAND_E2E_DATA_ID));
    m = torque_of(t);
    CHECK(m.torque_left == 51 && m.torque_right == 16);
    CHECK(m.sensor_counter == 3u && m.step == 0u);
    CHECK(status_of(&out.frame[1]).mode == FW_MODE_RUN);
    CHECK(status_of(&out.frame[1]).step_count == 1u);
}

static void test_sets_answer_with_consecutive_steps(void)
{
    uint8_t c;
    unsigned k;
    reset_all();
    cmd_counter = 0u;
    send_command(MODE_REQ_ENABLE);
    c = 7u;
    for (k = 0u; k < 40u; k++) {
        const can_frame_t *t;
        send_set(c);
        t = find_out(TWMR_TORQUE_COMMAND_FRAME_ID);
        CHECK(t != NULL);
        CHECK(torque_of(t).step == (uint16_t)k);
        CHECK(torque_of(t).sensor_counter == c);
        CHECK(torque_of(t).counter == (uint8_t)(k % 15u)); /* the firmware's own alive counter */
        c = proto_next_counter(c);
    }
    CHECK(spy_steps == 40u);
    CHECK(rejects_sum() == 0u);
}

static void test_idle_set_replies_zero_torque_without_controller(void)
{
    const can_frame_t *t;
    reset_all();
    send_set(0u);
    CHECK(spy_steps == 0u);
    t = find_out(TWMR_TORQUE_COMMAND_FRAME_ID);
    CHECK(t != NULL);
    CHECK(torque_of(t).torque_left == 0 && torque_of(t).torque_right == 0);
    CHECK(torque_of(t).sensor_counter == 0u);
    CHECK(status_of(find_out(TWMR_FW_STATUS_FRAME_ID)).mode == FW_MODE_IDLE);
}

static void test_wrong_id_is_rejected(void)
{
    can_frame_t f;
    int ok;
    start_running();
    f = imu(1u, 1, 2, 3);
    f.id = 0x108u; /* in the robot's block, consumed by nobody */
    expect_rejected(&f, PROTO_REJ_WRONG_ID, &ok);
    CHECK(ok);
    f.id = TWMR_TORQUE_COMMAND_FRAME_ID; /* the firmware's own transmit ID */
    expect_rejected(&f, PROTO_REJ_WRONG_ID, &ok);
    CHECK(ok);
    f.id = TWMR_IMU_FRAME_ID;
    f.flags = CAN_FRAME_FLAG_EXT; /* 29-bit 0x102 is not the 11-bit 0x102 */
    expect_rejected(&f, PROTO_REJ_WRONG_ID, &ok);
    CHECK(ok);
    f.flags = CAN_FRAME_FLAG_RTR;
    expect_rejected(&f, PROTO_REJ_WRONG_ID, &ok);
    CHECK(ok);
    send_set(1u); /* counters of the real messages are untouched: the set runs */
    CHECK(spy_steps == 2u);
    expect_reported(PROTO_REJ_WRONG_ID, 4u);
}

static void test_wrong_dlc_is_rejected(void)
{
    can_frame_t f;
    int ok;
    start_running();
    f = imu(1u, 1, 2, 3);
    f.dlc = 7u;
    expect_rejected(&f, PROTO_REJ_WRONG_DLC, &ok);
    CHECK(ok);
    f.dlc = 0u;
    expect_rejected(&f, PROTO_REJ_WRONG_DLC, &ok);
    CHECK(ok);
    f.dlc = 15u; /* a raw DLC code above 8 */
    expect_rejected(&f, PROTO_REJ_WRONG_DLC, &ok);
    CHECK(ok);
    send_set(1u);
    CHECK(spy_steps == 2u);
    expect_reported(PROTO_REJ_WRONG_DLC, 3u);
}

static void test_bad_crc_is_rejected(void)
{
    can_frame_t f, good;
    unsigned byte, bit;
    int ok;
    start_running();
    good = imu(1u, 1, 2, 3);
    /* Every single-bit flip of the frame, CRC byte included. */
    for (byte = 0u; byte < 8u; byte++) {
        for (bit = 0u; bit < 8u; bit++) {
            f = good;
            f.data[byte] = (uint8_t)(f.data[byte] ^ (1u << bit));
            if (byte == 1u && bit < 4u && (f.data[1] & 0x0Fu) == 0x0Fu) {
                continue; /* became counter 15: covered by its own test */
            }
            expect_rejected(&f, PROTO_REJ_BAD_CRC, &ok);
            CHECK(ok);
        }
    }
    /* Masquerade: a valid WheelLeft payload sent under the WheelRight ID. */
    f = wheel(0, 1u, 10, 20);
    f.id = TWMR_WHEEL_RIGHT_FRAME_ID;
    expect_rejected(&f, PROTO_REJ_BAD_CRC, &ok);
    CHECK(ok);
    CHECK(spy_steps == 1u);
    send_set(1u);
    CHECK(spy_steps == 2u);
    expect_reported(PROTO_REJ_BAD_CRC, (uint8_t)(fw.proto.rejects[PROTO_REJ_BAD_CRC] & 0xFFu));
}

static void test_counter_15_is_rejected_as_bad_e2e(void)
{
    can_frame_t f;
    int ok;
    start_running();
    f = imu(1u, 1, 2, 3);
    f.data[1] = (uint8_t)(f.data[1] | 0x0Fu);
    f.data[0] = proto_e2e_crc(TWMR_IMU_E2E_DATA_ID, f.data); /* a correct CRC does not make 15 valid */
    expect_rejected(&f, PROTO_REJ_BAD_CRC, &ok);
    CHECK(ok);
}

static void test_repeated_counter_is_rejected(void)
{
    can_frame_t f;
    int ok;
    start_running();
    f = imu(0u, 1, 2, 3); /* set 0 was just accepted: a replay of its counter */
    expect_rejected(&f, PROTO_REJ_REPEATED_COUNTER, &ok);
    CHECK(ok);
    f = command(0u, MODE_REQ_DISABLE, 0, 0); /* the enable's counter again: must not disable */
    expect_rejected(&f, PROTO_REJ_REPEATED_COUNTER, &ok);
    CHECK(ok);
    CHECK(fw.mode.mode == FW_MODE_RUN);
    send_set(1u); /* the reference did not move: counter 1 follows 0 */
    CHECK(spy_steps == 2u);
    expect_reported(PROTO_REJ_REPEATED_COUNTER, 2u);
}

static void test_skipped_counter_is_rejected_and_resynchronises(void)
{
    can_frame_t f;
    int ok;
    start_running();
    f = imu(TWMR_E2E_MAX_DELTA_COUNTER + 1u, 1, 2, 3); /* 0 + 1 expected, one beyond the window */
    expect_rejected(&f, PROTO_REJ_SKIPPED_COUNTER, &ok);
    CHECK(ok);
    f = wheel(0, 8u, 1, 2);
    expect_rejected(&f, PROTO_REJ_SKIPPED_COUNTER, &ok);
    CHECK(ok);
    f = wheel(1, 14u, 1, 2); /* one behind: a jump of 14, not a repeat */
    expect_rejected(&f, PROTO_REJ_SKIPPED_COUNTER, &ok);
    CHECK(ok);
    CHECK(spy_steps == 1u);
    CHECK(fw.proto.lost_frames == 0u);
    /* Each message resynchronised on the skipped counter: their successors pass. */
    f = imu(TWMR_E2E_MAX_DELTA_COUNTER + 2u, 1, 2, 3); /* 6 */
    feed(&f);
    f = wheel(0, 9u, 1, 2);
    feed(&f);
    f = wheel(1, 0u, 1, 2);
    feed(&f);
    CHECK(rejects_sum() == 3u);
    CHECK(spy_steps == 1u); /* but the three counters differ: no set */
    send_set(11u);          /* Imu 6 -> 11 and WheelRight 0 -> 11 jump beyond the window again ... */
    CHECK(spy_steps == 1u);
    CHECK(fw.proto.rejects[PROTO_REJ_SKIPPED_COUNTER] == 5u);
    send_set(12u); /* ... and now all three are in step */
    CHECK(spy_steps == 2u);
}

static void test_counter_window_accepts_a_jump_up_to_max_delta_as_loss(void)
{
    start_running(); /* set 0 */
    send_set(TWMR_E2E_MAX_DELTA_COUNTER); /* sets 1 .. MAX-1 lost on every message */
    CHECK(spy_steps == 2u);
    CHECK(rejects_sum() == 0u);
    CHECK(fw.proto.lost_frames == 3u * (TWMR_E2E_MAX_DELTA_COUNTER - 1u));
    send_set((uint8_t)(2u * TWMR_E2E_MAX_DELTA_COUNTER + 1u)); /* a jump of MAX + 1 (8 < 15): WRONGSEQUENCE */
    CHECK(spy_steps == 2u);
    CHECK(fw.proto.rejects[PROTO_REJ_SKIPPED_COUNTER] == 3u);
    send_set((uint8_t)(2u * TWMR_E2E_MAX_DELTA_COUNTER + 2u)); /* resynchronised */
    CHECK(spy_steps == 3u);
}

static void test_one_lost_frame_costs_one_set(void)
{
    can_frame_t f;
    start_running();
    f = imu(1u, 1, 1, 1);
    feed(&f);
    f = wheel(0, 1u, 1, 1);
    feed(&f); /* WheelRight of set 1 lost */
    send_set(2u); /* WheelRight 0 -> 2: inside the window, the set completes */
    CHECK(spy_steps == 2u);
    CHECK(rejects_sum() == 0u);
    CHECK(fw.proto.lost_frames == 1u);
    CHECK(fw.proto.incomplete_sets == 1u);
}

/* Freshness (PROTO_SIGNAL_MAX_AGE): WheelRight closes a set that lacks Imu or WheelLeft with their
 * last values if those are at most that many periods old, by counter and by the firmware's clock. */
static void test_wheel_right_closes_a_set_with_the_previous_imu(void)
{
    can_frame_t f;
    start_running(); /* set 0: pitch 100 */
    f = wheel(0, 1u, 1, 1);
    feed(&f); /* the Imu of set 1 lost */
    CHECK(spy_steps == 1u);
    f = wheel(1, 1u, 7, 8);
    feed(&f);
    CHECK(spy_steps == 2u && fw.proto.stale_sets == 1u);
    CHECK(spy_last.pitch_raw == 100 && spy_last.enc_right_raw == 7); /* Imu of set 0, wheels of set 1 */
    CHECK(find_out(TWMR_TORQUE_COMMAND_FRAME_ID) != NULL && torque_of(find_out(TWMR_TORQUE_COMMAND_FRAME_ID)).sensor_counter == 1u);
    send_set(2u);
    CHECK(spy_steps == 3u && fw.proto.incomplete_sets == 0u && rejects_sum() == 0u);
}

static void test_a_value_older_than_the_max_age_completes_no_set(void)
{
    can_frame_t f;
    start_running();
    f = wheel(0, 1u, 1, 1);
    feed(&f);
    f = wheel(1, 1u, 1, 1);
    feed(&f); /* set 1 with the Imu of set 0 */
    f = wheel(0, 2u, 1, 1);
    feed(&f);
    f = wheel(1, 2u, 1, 1);
    feed(&f); /* the Imu of set 0 is two sets old now */
    CHECK(spy_steps == 2u && fw.proto.stale_sets == 1u);
    f = imu(3u, 1, 1, 1);
    feed(&f);
    f = wheel(1, 3u, 1, 1);
    feed(&f); /* WheelLeft of set 3 lost: its value is of set 2, one set old */
    CHECK(spy_steps == 3u && fw.proto.stale_sets == 2u);
}

static void test_the_firmware_clock_ages_a_value_too(void)
{
    can_frame_t f;
    start_running();
    tick();
    tick(); /* two periods: the set-0 values are two periods old whatever their counter says */
    f = wheel(0, 1u, 1, 1);
    feed(&f);
    f = wheel(1, 1u, 1, 1);
    feed(&f);
    CHECK(spy_steps == 1u && fw.proto.stale_sets == 0u);
}

/* An out-of-range Imu of a newer set (reordered ahead of the wheels of the set before): the older Imu
 * value, one set old by its counter and not aged by the clock, is no fresher than the bad one. */
static void test_a_bad_value_of_a_newer_set_stops_the_older_one_filling_in(void)
{
    can_frame_t f;
    start_running();
    send_set(1u);
    CHECK(spy_steps == 2u);
    f = imu(3u, -32768, 0, 0); /* out of range; counter 1 -> 3 is inside the window */
    feed(&f);
    CHECK(fw.proto.rejects[PROTO_REJ_OUT_OF_RANGE] == 1u);
    f = wheel(0, 2u, 1, 1);
    feed(&f);
    f = wheel(1, 2u, 1, 1); /* set 2 without an Imu: the one of set 1 would be one set old */
    feed(&f);
    CHECK(spy_steps == 2u && fw.proto.stale_sets == 0u);
    send_set(4u); /* a whole set runs again */
    CHECK(spy_steps == 3u);
}

/* The alive counter wraps after 15 sets: an Imu value of set 0 is not the value of set 15 (counter 0
 * again), even while the firmware's clock stands still (no period passed to age it). */
static void test_a_value_fifteen_sets_old_is_not_taken_for_this_sets_value(void)
{
    can_frame_t f;
    unsigned k;
    start_running(); /* set 0 with its Imu; then only wheels, and no tick */
    for (k = 1u; k <= 15u; k++) {
        f = wheel(0, (uint8_t)(k % 15u), 1, 1);
        feed(&f);
        f = wheel(1, (uint8_t)(k % 15u), 1, 1);
        feed(&f);
    }
    CHECK(rejects_sum() == 0u);
    CHECK(spy_steps == 2u && fw.proto.stale_sets == 1u); /* set 1 took the Imu of set 0; no later one */
}

/* proto_e2e_protect writes the counter's low nibble and keeps the signal bits of byte 1's high nibble
 * (proto.h), whatever the counter argument holds above bit 3. */
static void test_e2e_protect_keeps_the_high_nibble_of_byte_1(void)
{
    unsigned c;
    for (c = 0u; c < 256u; c++) {
        uint8_t d[8] = {0u, 0xA5u, 1u, 2u, 3u, 4u, 5u, 6u};
        proto_e2e_protect(TWMR_IMU_E2E_DATA_ID, d, (uint8_t)c);
        CHECK(d[1] == (uint8_t)(0xA0u | (c & 0x0Fu)));
        CHECK(d[0] == proto_e2e_crc(TWMR_IMU_E2E_DATA_ID, d));
        CHECK(d[2] == 1u && d[7] == 6u);
    }
}

static void test_a_lost_wheel_right_or_a_bad_value_still_costs_the_set(void)
{
    can_frame_t f;
    int ok;
    start_running();
    f = imu(1u, 1, 1, 1);
    feed(&f);
    f = wheel(0, 1u, 1, 1);
    feed(&f); /* WheelRight of set 1 lost: nothing closes it */
    CHECK(spy_steps == 1u);
    f = imu(2u, -32768, 0, 0); /* out of range: set 2 poisoned */
    expect_rejected(&f, PROTO_REJ_OUT_OF_RANGE, &ok);
    CHECK(ok);
    f = wheel(0, 2u, 1, 1);
    feed(&f);
    f = wheel(1, 2u, 1, 1);
    feed(&f);
    CHECK(spy_steps == 1u && fw.proto.stale_sets == 0u);
    send_set(3u);
    CHECK(spy_steps == 2u);
    f = imu(4u, -32768, 0, 0); /* a bad Imu: the older one (set 3) is no fresher than it */
    feed(&f);
    f = wheel(0, 5u, 1, 1);
    feed(&f);
    f = wheel(1, 5u, 1, 1); /* set 5 without Imu, whose last value was out of range */
    feed(&f);
    CHECK(spy_steps == 2u && fw.proto.stale_sets == 0u);
}

static void test_counter_wraps_from_14_to_0(void)
{
    uint8_t c;
    unsigned k;
    start_running();
    c = 1u;
    for (k = 0u; k < 31u; k++) {
        send_set(c);
        c = proto_next_counter(c);
    }
    CHECK(spy_steps == 32u);
    CHECK(rejects_sum() == 0u);
    CHECK(proto_next_counter(14u) == 0u);
}

static void test_out_of_range_is_rejected(void)
{
    can_frame_t f;
    int ok;
    uint8_t req;
    start_running();
    f = imu(1u, -32768, 0, 0);
    expect_rejected(&f, PROTO_REJ_OUT_OF_RANGE, &ok);
    CHECK(ok);
    f = wheel(0, 1u, (int32_t)(-2147483647 - 1), 0);
    expect_rejected(&f, PROTO_REJ_OUT_OF_RANGE, &ok);
    CHECK(ok);
    f = wheel(1, 1u, 0, -32768);
    expect_rejected(&f, PROTO_REJ_OUT_OF_RANGE, &ok);
    CHECK(ok);
    CHECK(spy_steps == 1u); /* the set of counter 1 never completes */
    for (req = 5u; req < 16u; req++) { /* 4 is IDENTIFY */
        f = command(cmd_counter, 0u, 0, 0);
        f.data[1] = (uint8_t)((f.data[1] & 0x0Fu) | (uint8_t)(req << 4));
        f.data[0] = proto_e2e_crc(TWMR_HOST_COMMAND_E2E_DATA_ID, f.data);
        cmd_counter = proto_next_counter(cmd_counter);
        expect_rejected(&f, PROTO_REJ_OUT_OF_RANGE, &ok);
        CHECK(ok);
    }
    f = command(cmd_counter, MODE_REQ_DISABLE, 0, -32768);
    cmd_counter = proto_next_counter(cmd_counter);
    expect_rejected(&f, PROTO_REJ_OUT_OF_RANGE, &ok);
    CHECK(ok);
    CHECK(fw.mode.mode == FW_MODE_RUN);
    CHECK(fw.proto.heading_ref_raw == 0); /* no setpoint of a rejected command is latched */
    /* In-range extremes pass. */
    f = imu(2u, -MODE_TILT_LIMIT_RAW, 32767, -32767); /* pitch at the tilt limit: still RUN */
    feed(&f);
    f = wheel(0, 2u, -2147483647, 32767);
    feed(&f);
    f = wheel(1, 2u, 2147483647, -32767);
    feed(&f);
    CHECK(spy_steps == 2u);
    CHECK(spy_last.pitch_rate_raw == 32767 && spy_last.yaw_rate_raw == -32767);
    CHECK(spy_last.pitch_raw == -MODE_TILT_LIMIT_RAW && spy_last.enc_left_raw == -2147483647);
    CHECK(fw.proto.incomplete_sets == 1u); /* set 1 was dropped when set 2 began */
    expect_reported(PROTO_REJ_OUT_OF_RANGE, 15u);
}

static void test_mismatched_counters_never_step(void)
{
    can_frame_t f;
    reset_all();
    cmd_counter = 0u;
    send_command(MODE_REQ_ENABLE);
    f = imu(4u, 1, 1, 1);
    feed(&f);
    f = wheel(0, 4u, 1, 1);
    feed(&f);
    f = wheel(1, 9u, 1, 1); /* first WheelRight: any counter starts its sequence, but not this set */
    feed(&f);
    CHECK(spy_steps == 0u);
    CHECK(fw.proto.incomplete_sets == 1u);
    CHECK(rejects_sum() == 0u);
}

static void test_incomplete_set_is_dropped_and_counted(void)
{
    can_frame_t f;
    start_running();
    f = imu(1u, 1, 1, 1);
    feed(&f);
    f = wheel(0, 1u, 1, 1);
    feed(&f); /* WheelRight of set 1 lost */
    CHECK(fw.proto.incomplete_sets == 0u);
    f = imu(2u, 1, 1, 1);
    feed(&f);
    CHECK(fw.proto.incomplete_sets == 1u);
    CHECK(spy_steps == 1u);
    f = wheel(0, 2u, 1, 1);
    feed(&f);
    f = wheel(1, 2u, 1, 1); /* 0 -> 2: inside the counter window, accepted */
    feed(&f);
    CHECK(spy_steps == 2u);
    CHECK(fw.proto.rejects[PROTO_REJ_SKIPPED_COUNTER] == 0u);
    f = imu(3u, 1, 1, 1);
    feed(&f); /* the wheels of set 3 lost */
    send_set(4u);
    CHECK(spy_steps == 3u);
    CHECK(status_of(find_out(TWMR_FW_STATUS_FRAME_ID)).incomplete_sets == 2u);
}

static void test_watchdog_latches_fault_with_zero_torque(void)
{
    unsigned k;
    const can_frame_t *t;
    start_running();
    tick(); /* this period had a step */
    CHECK(fw.mode.mode == FW_MODE_RUN);
    for (k = 1u; k < MODE_WATCHDOG_PERIODS; k++) {
        tick();
        CHECK(fw.mode.mode == FW_MODE_RUN);
        CHECK(find_out(TWMR_TORQUE_COMMAND_FRAME_ID) == NULL);
    }
    tick(); /* the Nth period without a set */
    CHECK(fw.mode.mode == FW_MODE_FAULT);
    CHECK(fw.mode.fault == FW_FAULT_WATCHDOG);
    t = find_out(TWMR_TORQUE_COMMAND_FRAME_ID);
    CHECK(t != NULL);
    CHECK(out.frame[0].id == TWMR_TORQUE_COMMAND_FRAME_ID); /* zero torque first */
    CHECK(torque_of(t).torque_left == 0 && torque_of(t).torque_right == 0);
    CHECK(torque_of(t).sensor_counter == FW_UNSOLICITED);
    CHECK(status_of(find_out(TWMR_FW_STATUS_FRAME_ID)).mode == FW_MODE_FAULT);
    CHECK(status_of(find_out(TWMR_FW_STATUS_FRAME_ID)).fault_code == FW_FAULT_WATCHDOG);
    /* Data returns: still FAULT, zero torque, controller untouched. */
    send_set(1u);
    CHECK(spy_steps == 1u);
    t = find_out(TWMR_TORQUE_COMMAND_FRAME_ID);
    CHECK(t != NULL && torque_of(t).torque_left == 0 && torque_of(t).torque_right == 0);
    CHECK(torque_of(t).sensor_counter == 1u);
}

static void test_watchdog_counts_consecutive_periods_only(void)
{
    unsigned k;
    uint8_t c = 1u;
    start_running();
    for (k = 0u; k < 200u; k++) {
        tick();
        tick();
        tick(); /* N - 1 empty periods, then data again */
        send_set(c);
        c = proto_next_counter(c);
        tick();
    }
    CHECK(fw.mode.mode == FW_MODE_RUN);
    CHECK(spy_steps == 201u);
}

static void test_watchdog_is_not_armed_outside_run(void)
{
    unsigned k;
    reset_all();
    for (k = 0u; k < 100u; k++) {
        tick();
    }
    CHECK(fw.mode.mode == FW_MODE_IDLE);
}

static void test_only_clear_leaves_fault(void)
{
    unsigned k;
    start_running();
    for (k = 0u; k < MODE_WATCHDOG_PERIODS + 1u; k++) {
        tick();
    }
    CHECK(fw.mode.mode == FW_MODE_FAULT);
    send_command(MODE_REQ_ENABLE);
    CHECK(fw.mode.mode == FW_MODE_FAULT);
    send_command(MODE_REQ_DISABLE);
    CHECK(fw.mode.mode == FW_MODE_FAULT);
    send_command(MODE_REQ_NONE);
    CHECK(fw.mode.mode == FW_MODE_FAULT);
    for (k = 0u; k < 50u; k++) {
        send_set((uint8_t)((k + 1u) % 15u));
        tick();
    }
    CHECK(fw.mode.mode == FW_MODE_FAULT && fw.mode.fault == FW_FAULT_WATCHDOG);
    CHECK(spy_steps == 1u);
    send_command(MODE_REQ_CLEAR_FAULT);
    CHECK(fw.mode.mode == FW_MODE_IDLE && fw.mode.fault == FW_FAULT_NONE);
    CHECK(find_out(TWMR_FW_STATUS_FRAME_ID) != NULL);
    send_command(MODE_REQ_ENABLE);
    CHECK(fw.mode.mode == FW_MODE_RUN);
    CHECK(spy_resets == 3u); /* init, first enable, this enable: s(0) = 0 again */
    send_set(6u);
    CHECK(spy_steps == 2u);
}

static void test_disable_sends_zero_torque_and_stops_the_controller(void)
{
    const can_frame_t *t;
    start_running();
    send_command(MODE_REQ_DISABLE);
    CHECK(fw.mode.mode == FW_MODE_IDLE);
    t = find_out(TWMR_TORQUE_COMMAND_FRAME_ID);
    CHECK(t != NULL && torque_of(t).torque_left == 0 && torque_of(t).sensor_counter == FW_UNSOLICITED);
    CHECK(torque_of(t).step == 1u); /* the number the next set will get */
    send_set(1u);
    CHECK(spy_steps == 1u);
}

static void test_tilt_limit_latches_fault(void)
{
    can_frame_t f;
    const can_frame_t *t;
    start_running();
    f = imu(1u, (int16_t)(-MODE_TILT_LIMIT_RAW - 1), 0, 0);
    feed(&f);
    f = wheel(0, 1u, 0, 0);
    feed(&f);
    f = wheel(1, 1u, 0, 0);
    feed(&f);
    CHECK(fw.mode.mode == FW_MODE_FAULT && fw.mode.fault == FW_FAULT_TILT_LIMIT);
    CHECK(spy_steps == 1u);
    t = find_out(TWMR_TORQUE_COMMAND_FRAME_ID);
    CHECK(t != NULL && torque_of(t).torque_left == 0 && torque_of(t).torque_right == 0);
    CHECK(torque_of(t).sensor_counter == 1u);
}

static void test_tilt_limit_latches_fault_on_either_side(void)
{
    can_frame_t f;
    const int16_t pitches[] = {(int16_t)MODE_TILT_LIMIT_RAW, (int16_t)(-MODE_TILT_LIMIT_RAW),
                               (int16_t)(MODE_TILT_LIMIT_RAW + 1), INT16_MAX};
    unsigned k;
    for (k = 0u; k < 4u; k++) {
        start_running();
        f = imu(1u, pitches[k], 0, 0);
        feed(&f);
        f = wheel(0, 1u, 0, 0);
        feed(&f);
        f = wheel(1, 1u, 0, 0);
        feed(&f);
        /* |pitch| at the limit runs on; past it, leaning forward or back, the robot has fallen. */
        if (k < 2u) {
            CHECK(fw.mode.mode == FW_MODE_RUN);
        } else {
            CHECK(fw.mode.mode == FW_MODE_FAULT && fw.mode.fault == FW_FAULT_TILT_LIMIT);
        }
    }
}

static void test_clear_request_outside_fault_changes_nothing(void)
{
    start_running();
    send_command(MODE_REQ_CLEAR_FAULT);
    CHECK(fw.mode.mode == FW_MODE_RUN);
    send_command(MODE_REQ_DISABLE);
    send_command(MODE_REQ_CLEAR_FAULT);
    CHECK(fw.mode.mode == FW_MODE_IDLE);
}

static void test_watchdog_counts_from_the_enable_after_a_disable(void)
{
    unsigned k;
    start_running();
    tick(); /* this period had a step */
    for (k = 1u; k < MODE_WATCHDOG_PERIODS; k++) {
        tick(); /* N - 1 empty periods: one short of the fault */
    }
    send_command(MODE_REQ_DISABLE);
    send_command(MODE_REQ_ENABLE); /* no tick in between */
    CHECK(fw.mode.mode == FW_MODE_RUN);
    for (k = 1u; k < MODE_WATCHDOG_PERIODS; k++) {
        tick();
        CHECK(fw.mode.mode == FW_MODE_RUN);
    }
    tick();
    CHECK(fw.mode.mode == FW_MODE_FAULT && fw.mode.fault == FW_FAULT_WATCHDOG);
}

static void test_first_fault_keeps_its_code(void)
{
    fw_out_frames o;
    unsigned k;
    start_running();
    for (k = 0u; k < MODE_WATCHDOG_PERIODS + 1u; k++) {
        tick();
    }
    fw_on_tx_failed(&fw, &o);
    CHECK(o.count == 0u);
    CHECK(fw.mode.fault == FW_FAULT_WATCHDOG);
    reset_all();
    fw_on_tx_failed(&fw, &o); /* from IDLE */
    CHECK(fw.mode.mode == FW_MODE_FAULT && fw.mode.fault == FW_FAULT_TX_FAILED);
    CHECK(o.count == 2u && o.frame[0].id == TWMR_TORQUE_COMMAND_FRAME_ID);
}

static void test_heartbeat_every_20_ticks(void)
{
    unsigned k, status_frames = 0u, reject_frames = 0u;
    reset_all();
    for (k = 0u; k < 10u * FW_HEARTBEAT_TICKS; k++) {
        tick();
        if (find_out(TWMR_FW_STATUS_FRAME_ID) != NULL) {
            status_frames++;
        }
        if (find_out(TWMR_FW_REJECTS_FRAME_ID) != NULL) {
            reject_frames++;
        }
    }
    CHECK(status_frames == 10u && reject_frames == 10u);
}

static void test_rejections_are_reported_once_per_tick(void)
{
    can_frame_t f;
    unsigned k;
    reset_all();
    f = imu(1u, 1, 2, 3);
    f.dlc = 3u;
    for (k = 0u; k < 300u; k++) {
        feed(&f);
        CHECK(out.count == 0u);
    }
    tick();
    CHECK(out.count == 1u);
    expect_reported(PROTO_REJ_WRONG_DLC, (uint8_t)(300u & 0xFFu)); /* mod 256 on the wire */
    tick();
    CHECK(out.count == 0u); /* nothing new */
}

static void test_every_emitted_frame_passes_its_e2e_check(void)
{
    unsigned k, i;
    uint8_t c = 0u;
    reset_all();
    cmd_counter = 0u;
    send_command(MODE_REQ_ENABLE);
    for (k = 0u; k < 100u; k++) {
        send_set(c);
        c = proto_next_counter(c);
        for (i = 0u; i < out.count; i++) {
            const can_frame_t *o = &out.frame[i];
            uint16_t id = o->id == TWMR_TORQUE_COMMAND_FRAME_ID ? TWMR_TORQUE_COMMAND_E2E_DATA_ID
                          : o->id == TWMR_FW_STATUS_FRAME_ID    ? TWMR_FW_STATUS_E2E_DATA_ID
                          : o->id == TWMR_FW_TELEMETRY_FRAME_ID ? TWMR_FW_TELEMETRY_E2E_DATA_ID
                                                                : TWMR_FW_REJECTS_E2E_DATA_ID;
            CHECK(e2e_ok(o, id));
            CHECK(o->flags == 0u);
        }
        tick();
    }
}

/* round half up of v * 2^-n, by floor division (not by the shift fw.c uses) */
static int64_t expected_wire_s(int64_t v, int n)
{
    int64_t q, d;
    if (n <= 0) {
        q = v * ((int64_t)1 << -n);
    } else {
        d = (int64_t)1 << n;
        q = (v + d / 2) / d;
        if ((v + d / 2) % d != 0 && (v + d / 2) < 0) {
            q -= 1; /* C division truncates toward zero; we want floor */
        }
    }
    if (q > 8388607) {
        q = 8388607;
    }
    if (q < -8388607) {
        q = -8388607;
    }
    return q;
}

static void test_telemetry_carries_s_in_2e_minus_16_nms(void)
{
    const can_frame_t *t;
    struct twmr_fw_telemetry_t m;
    int n = OISMC_S_FRAC_BITS - 16;
    start_running(); /* set 0: pitch rate -20, speed_left 5 */
    t = find_out(TWMR_FW_TELEMETRY_FRAME_ID);
    CHECK(t != NULL && e2e_ok(t, TWMR_FW_TELEMETRY_E2E_DATA_ID));
    twmr_fw_telemetry_unpack(&m, t->data, 8u);
    CHECK(m.sensor_counter == 0u);
    CHECK(m.s1 == expected_wire_s(-20 * 1000, n));
    CHECK(m.s2 == expected_wire_s(-5, n));
    send_set(1u); /* pitch rate -21 */
    twmr_fw_telemetry_unpack(&m, find_out(TWMR_FW_TELEMETRY_FRAME_ID)->data, 8u);
    CHECK(m.s1 == expected_wire_s(-21 * 1000, n));
    send_command(MODE_REQ_DISABLE);
    send_set(2u);
    twmr_fw_telemetry_unpack(&m, find_out(TWMR_FW_TELEMETRY_FRAME_ID)->data, 8u);
    CHECK(m.s1 == 0 && m.s2 == 0); /* not running: no sliding variable */
}

static void test_crc8_check_values(void)
{
    static const uint8_t digits[9] = {'1', '2', '3', '4', '5', '6', '7', '8', '9'};
    /* AUTOSAR Crc_CalculateCRC8H2F (init 0xFF, final XOR 0xFF) check value 0xDF;
     * the bare register (init 0x00, no XOR) gives 0x3E. */
    uint8_t autosar = (uint8_t)(proto_crc8_update(0xFFu, digits, 9u) ^ 0xFFu);
    CHECK(autosar == 0xDFu);
    CHECK(proto_crc8_update(0x00u, digits, 9u) == 0x3Eu);
}

static void test_identity_at_boot_and_on_request(void)
{
    const can_frame_t *f_p;
    struct twmr_fw_identity_t m;
    reset_all();
    cmd_counter = 0u;
    fw_on_boot(&fw, &out);
    CHECK(out.count == 1u);
    f_p = find_out(TWMR_FW_IDENTITY_FRAME_ID);
    CHECK(f_p != NULL && e2e_ok(f_p, TWMR_FW_IDENTITY_E2E_DATA_ID));
    twmr_fw_identity_unpack(&m, f_p->data, 8u);
    CHECK(m.protocol_version == TWMR_PROTOCOL_VERSION && m.design_hash == spy_cfg.design_tag);
    send_command(MODE_REQ_IDENTIFY);
    CHECK(out.count == 1u && find_out(TWMR_FW_IDENTITY_FRAME_ID) != NULL);
    CHECK((find_out(TWMR_FW_IDENTITY_FRAME_ID)->data[1] & 0x0Fu) == 1u); /* its own alive counter */
    CHECK(fw.mode.mode == FW_MODE_IDLE);                                  /* no mode change */
    start_running();
    send_command(MODE_REQ_IDENTIFY);
    CHECK(out.count == 1u && fw.mode.mode == FW_MODE_RUN);
}

/* ------------------------------------------------------------ SimClock (lockstep HIL) */
static uint8_t clock_counter;
static can_frame_t sim_clock(uint8_t counter, uint32_t tick)
{
    struct twmr_sim_clock_t m;
    uint8_t b[8];
    twmr_sim_clock_init(&m);
    m.tick = tick;
    twmr_sim_clock_pack(b, &m, sizeof(b));
    return frame_of(TWMR_SIM_CLOCK_FRAME_ID, b, TWMR_SIM_CLOCK_E2E_DATA_ID, counter);
}

static void clock_at(uint32_t tick)
{
    can_frame_t f = sim_clock(clock_counter, tick);
    clock_counter = proto_next_counter(clock_counter);
    feed(&f);
}

/* Running on the CAN clock, tick 0 taken as the reference, set 0 answered. */
static void start_running_on_can_clock(void)
{
    reset_all();
    fw_set_clock(&fw, FW_CLOCK_CAN);
    cmd_counter = 0u;
    clock_counter = 0u;
    send_command(MODE_REQ_ENABLE);
    clock_at(0u);
    send_set(0u);
}

static void test_sim_clock_is_wrong_id_unless_the_clock_is_can(void)
{
    can_frame_t f = sim_clock(0u, 7u);
    int ok;
    start_running();
    expect_rejected(&f, PROTO_REJ_WRONG_ID, &ok);
    CHECK(ok);
    CHECK(fw.clock_frames == 0u);
}

static void test_sim_clock_drives_the_watchdog(void)
{
    uint32_t k;
    const can_frame_t *t;
    start_running_on_can_clock();
    CHECK(out.count == 3u); /* the answer to set 0; the reference clock emitted nothing */
    CHECK(fw.clock_frames == 1u);
    for (k = 1u; k <= 100u; k++) { /* one set per period: never a fault */
        clock_at(k);
        send_set((uint8_t)(k % 15u));
    }
    CHECK(fw.mode.mode == FW_MODE_RUN && spy_steps == 101u);
    for (k = 101u; k < 101u + MODE_WATCHDOG_PERIODS; k++) { /* the sets stop, the clock goes on */
        clock_at(k);
        CHECK(fw.mode.mode == FW_MODE_RUN);
        CHECK(find_out(TWMR_TORQUE_COMMAND_FRAME_ID) == NULL); /* missed periods: the actuator holds */
    }
    clock_at(101u + MODE_WATCHDOG_PERIODS);
    CHECK(fw.mode.mode == FW_MODE_FAULT && fw.mode.fault == FW_FAULT_WATCHDOG);
    t = find_out(TWMR_TORQUE_COMMAND_FRAME_ID);
    CHECK(t != NULL && torque_of(t).torque_left == 0 && torque_of(t).sensor_counter == FW_UNSOLICITED);
}

static void test_sim_clock_runs_every_period_it_reports(void)
{
    start_running_on_can_clock();
    clock_at(1u); /* the period of set 0 */
    CHECK(fw.mode.mode == FW_MODE_RUN);
    clock_at(1u + MODE_WATCHDOG_PERIODS); /* clock frames lost: the time is not */
    CHECK(fw.mode.mode == FW_MODE_FAULT && fw.mode.fault == FW_FAULT_WATCHDOG);
    CHECK(out.count == 2u && out.frame[0].id == TWMR_TORQUE_COMMAND_FRAME_ID);
    CHECK(out.frame[1].id == TWMR_FW_STATUS_FRAME_ID);
}

/* One SimClock frame may report several periods: the one control step before it credits the first
 * of them only, so a frame that jumps 1 + MODE_WATCHDOG_PERIODS periods after one set misses
 * MODE_WATCHDOG_PERIODS of them and latches the watchdog. */
static void test_one_step_credits_one_period_of_a_multi_period_sim_clock(void)
{
    start_running_on_can_clock(); /* set 0 after the reference tick 0 */
    clock_at(MODE_WATCHDOG_PERIODS); /* periods 1..N: the first credited by set 0, N - 1 missed */
    CHECK(fw.mode.mode == FW_MODE_RUN && fw.mode.missed_periods == MODE_WATCHDOG_PERIODS - 1u);
    send_set(1u);
    clock_at(2u * MODE_WATCHDOG_PERIODS + 1u); /* N + 1 periods, one credited: N missed */
    CHECK(fw.mode.mode == FW_MODE_FAULT && fw.mode.fault == FW_FAULT_WATCHDOG);
}

static void test_a_lost_sim_clock_frame_costs_no_period(void)
{
    start_running_on_can_clock(); /* set 0 */
    clock_at(1u);
    send_set(1u);
    clock_counter = proto_next_counter(clock_counter); /* SimClock(2) lost */
    send_set(2u);
    clock_at(3u); /* periods 1 and 2, each with its set: both credited */
    CHECK(fw.mode.mode == FW_MODE_RUN && fw.mode.missed_periods == 0u);
    send_set(3u);
    send_set(4u); /* two sets in one period ... */
    clock_at(4u);
    clock_at(5u); /* ... credit only the one period of their clock event: period 4 is missed */
    CHECK(fw.mode.missed_periods == 1u);
}

static void test_sim_clock_heartbeat_once_per_frame(void)
{
    unsigned i, status = 0u;
    reset_all();
    fw_set_clock(&fw, FW_CLOCK_CAN);
    clock_counter = 0u;
    clock_at(0u);
    clock_at(3u * FW_HEARTBEAT_TICKS); /* 60 periods in one frame: each message at most once */
    for (i = 0u; i < out.count; i++) {
        status += out.frame[i].id == TWMR_FW_STATUS_FRAME_ID ? 1u : 0u;
    }
    CHECK(status == 1u && out.count == 2u);
    CHECK(fw.mode.mode == FW_MODE_IDLE);
}

static void test_sim_clock_must_advance(void)
{
    can_frame_t f;
    int ok;
    start_running_on_can_clock();
    clock_at(1u);
    f = sim_clock(clock_counter, 1u); /* same time, next counter: out of range */
    clock_counter = proto_next_counter(clock_counter);
    expect_rejected(&f, PROTO_REJ_OUT_OF_RANGE, &ok);
    CHECK(ok);
    f = sim_clock(clock_counter, 0u); /* backwards */
    clock_counter = proto_next_counter(clock_counter);
    expect_rejected(&f, PROTO_REJ_OUT_OF_RANGE, &ok);
    CHECK(ok);
    f = sim_clock(clock_counter, 2u + PROTO_CLOCK_MAX_ADVANCE); /* a wild jump */
    clock_counter = proto_next_counter(clock_counter);
    expect_rejected(&f, PROTO_REJ_OUT_OF_RANGE, &ok);
    CHECK(ok);
    /* a counter one beyond the window (clock_counter is the expected one) */
    f = sim_clock((uint8_t)((clock_counter + TWMR_E2E_MAX_DELTA_COUNTER) % TWMR_E2E_COUNTER_MODULUS), 2u);
    expect_rejected(&f, PROTO_REJ_SKIPPED_COUNTER, &ok);
    CHECK(ok);
    expect_rejected(&f, PROTO_REJ_REPEATED_COUNTER, &ok); /* and its replay */
    CHECK(ok);
    CHECK(fw.mode.mode == FW_MODE_RUN && fw.proto.clock_tick == 1u);
    clock_counter = (uint8_t)((clock_counter + TWMR_E2E_MAX_DELTA_COUNTER + 1u) % TWMR_E2E_COUNTER_MODULUS);
    send_set(1u);
    clock_at(2u); /* in sequence again: one period, which had a set */
    CHECK(fw.mode.mode == FW_MODE_RUN && fw.proto.clock_tick == 2u && fw.mode.missed_periods == 0u);
}

static void test_sim_clock_tick_wraps(void)
{
    reset_all();
    fw_set_clock(&fw, FW_CLOCK_CAN);
    clock_counter = 0u;
    cmd_counter = 0u;
    clock_at(0xFFFFFFFEu);
    send_command(MODE_REQ_ENABLE);
    send_set(0u);
    clock_at(0xFFFFFFFFu);
    send_set(1u);
    clock_at(0u); /* uint32 wrap: one period */
    CHECK(fw.mode.mode == FW_MODE_RUN && fw.mode.missed_periods == 0u && fw.proto.clock_tick == 0u);
    CHECK(rejects_sum() == 0u);
}

static void test_clock_lost_latches_fault_only_in_run(void)
{
    fw_out_frames o;
    reset_all();
    fw_set_clock(&fw, FW_CLOCK_CAN);
    fw_on_clock_lost(&fw, &o);
    CHECK(o.count == 0u && fw.mode.mode == FW_MODE_IDLE);
    start_running_on_can_clock();
    fw_on_clock_lost(&fw, &o);
    CHECK(fw.mode.mode == FW_MODE_FAULT && fw.mode.fault == FW_FAULT_CLOCK_LOST);
    CHECK(o.count == 2u && o.frame[0].id == TWMR_TORQUE_COMMAND_FRAME_ID);
    CHECK(torque_of(&o.frame[0]).torque_left == 0 && torque_of(&o.frame[0]).torque_right == 0);
    send_command(MODE_REQ_CLEAR_FAULT);
    CHECK(fw.mode.mode == FW_MODE_IDLE);
}

/* What a scripted run on a fw_init'ed state leaves: every emitted frame and the counters the
 * accessors report. Used to compare a boot on zeroed memory with a boot on garbage. */
#define TRACE_CAP 8192u
typedef struct {
    uint8_t bytes[TRACE_CAP];
    size_t len;
} trace_t;

static void trace_put(trace_t *t_p, const void *p, size_t n)
{
    if (t_p->len + n <= TRACE_CAP) {
        memcpy(&t_p->bytes[t_p->len], p, n);
    }
    t_p->len += n; /* past the cap: the length still differs if a run emits more */
}

static void trace_out(trace_t *t_p)
{
    unsigned i;
    trace_put(t_p, &out.count, sizeof(out.count));
    for (i = 0u; i < out.count; i++) {
        trace_put(t_p, &out.frame[i].id, sizeof(out.frame[i].id));
        trace_put(t_p, &out.frame[i].dlc, sizeof(out.frame[i].dlc));
        trace_put(t_p, out.frame[i].data, 8u);
    }
}

static void trace_counters(trace_t *t_p)
{
    uint32_t v[PROTO_REJ_CLASSES + 5u];
    unsigned i;
    for (i = 0u; i < (unsigned)PROTO_REJ_CLASSES; i++) {
        v[i] = fw_rejects(&fw, (proto_reject_t)i);
    }
    v[PROTO_REJ_CLASSES] = fw_lost_frames(&fw);
    v[PROTO_REJ_CLASSES + 1u] = fw_steps_done(&fw);
    v[PROTO_REJ_CLASSES + 2u] = (uint32_t)fw_mode(&fw);
    v[PROTO_REJ_CLASSES + 3u] = (uint32_t)fw_fault(&fw);
    v[PROTO_REJ_CLASSES + 4u] = fw_clock_frames(&fw);
    trace_put(t_p, v, sizeof(v));
    trace_put(t_p, &spy_steps, sizeof(spy_steps));
}

/* fw_init on memory filled with `fill`, then traffic touching every counter and state: boot, a
 * set in IDLE, enable, sets, each reject class, a lost frame, an incomplete set, a set closed with
 * a fresh value, heartbeat ticks, identify, the SimClock, the watchdog, clear. */
static void boot_and_run(uint8_t fill, trace_t *t_p)
{
    can_frame_t f;
    unsigned k;
    uint8_t c;
    memset(&fw, fill, sizeof(fw));
    spy_steps = 0u;
    spy_resets = 0u;
    fw_init(&fw, &spy_cfg);
    t_p->len = 0u;
    cmd_counter = 0u;
    fw_on_boot(&fw, &out);
    trace_out(t_p);
    trace_counters(t_p); /* before any frame: every counter as booted */
    f = imu(0u, 40, 41, 42); /* IMU alone, then a set closed with it (fresh) */
    feed(&f);
    trace_out(t_p);
    f = wheel(0, 0u, 7, 8);
    feed(&f);
    f = wheel(1, 0u, 9, 10);
    feed(&f);
    trace_out(t_p);
    send_command(MODE_REQ_ENABLE);
    trace_out(t_p);
    f = wheel(0, 1u, 11, 12);
    feed(&f);
    f = wheel(1, 1u, 13, 14); /* no IMU of set 1: completed with set 0's, if it is fresh */
    feed(&f);
    trace_out(t_p);
    trace_counters(t_p);
    for (c = 2u; c < 6u; c++) {
        send_set(c);
        trace_out(t_p);
        tick();
        trace_out(t_p);
    }
    f = imu(6u, 1, 2, 3);
    f.dlc = 7u;
    feed(&f); /* WRONG_DLC */
    f = imu(6u, 1, 2, 3);
    f.data[3] ^= 0x10u;
    feed(&f); /* BAD_CRC */
    f = imu(5u, 1, 2, 3);
    feed(&f); /* REPEATED */
    f = imu(6u, 1, 2, 3);
    f.id = 0x108u;
    feed(&f); /* WRONG_ID */
    f = imu(6u, -32768, 2, 3);
    feed(&f); /* OUT_OF_RANGE: set 6 poisoned */
    f = wheel(0, 6u, 1, 1);
    feed(&f);
    trace_out(t_p);
    trace_counters(t_p);
    send_set(8u); /* counter 7 lost */
    trace_out(t_p);
    f = imu(9u, 5, 5, 5);
    feed(&f);
    f = imu(13u, 5, 5, 5); /* SKIPPED */
    feed(&f);
    send_set(14u);
    trace_out(t_p);
    trace_counters(t_p);
    send_command(MODE_REQ_IDENTIFY);
    trace_out(t_p);
    for (k = 0u; k < 25u; k++) { /* the heartbeat, then the watchdog's FAULT */
        tick();
        trace_out(t_p);
    }
    trace_counters(t_p);
    send_command(MODE_REQ_CLEAR_FAULT);
    trace_out(t_p);
    fw_set_clock(&fw, FW_CLOCK_CAN);
    clock_counter = 0u;
    clock_at(100u);
    trace_out(t_p);
    send_command(MODE_REQ_ENABLE);
    for (k = 1u; k <= 3u; k++) {
        clock_at(100u + k);
        trace_out(t_p);
        send_set((uint8_t)k);
        trace_out(t_p);
    }
    trace_counters(t_p);
}

static trace_t trace_clean;
static trace_t trace_dirty;

static void test_init_on_garbage_memory_behaves_as_a_fresh_boot(void)
{
    static const uint8_t fills[] = {0xA5u, 0xFFu, 0x5Au, 0x01u};
    unsigned i;
    boot_and_run(0x00u, &trace_clean);
    CHECK(trace_clean.len <= TRACE_CAP);
    CHECK(fw_steps_done(&fw) > 0u && fw_lost_frames(&fw) > 0u); /* the script exercised what it says */
    for (i = 0u; i < (unsigned)PROTO_REJ_CLASSES; i++) {
        CHECK(fw_rejects(&fw, (proto_reject_t)i) > 0u);
    }
    for (i = 0u; i < sizeof(fills); i++) {
        boot_and_run(fills[i], &trace_dirty);
        CHECK(trace_dirty.len == trace_clean.len);
        CHECK(memcmp(trace_dirty.bytes, trace_clean.bytes, trace_clean.len) == 0);
    }
}

typedef struct {
    const char *name;
    void (*fn)(void);
} test_case;

static const test_case TESTS[] = {
    {"valid_set_runs_one_control_step", test_valid_set_runs_one_control_step},
    {"sets_answer_with_consecutive_steps", test_sets_answer_with_consecutive_steps},
    {"idle_set_replies_zero_torque_without_controller", test_idle_set_replies_zero_torque_without_controller},
    {"wrong_id_is_rejected", test_wrong_id_is_rejected},
    {"wrong_dlc_is_rejected", test_wrong_dlc_is_rejected},
    {"bad_crc_is_rejected", test_bad_crc_is_rejected},
    {"counter_15_is_rejected_as_bad_e2e", test_counter_15_is_rejected_as_bad_e2e},
    {"repeated_counter_is_rejected", test_repeated_counter_is_rejected},
    {"skipped_counter_is_rejected_and_resynchronises", test_skipped_counter_is_rejected_and_resynchronises},
    {"counter_window_accepts_a_jump_up_to_max_delta_as_loss", test_counter_window_accepts_a_jump_up_to_max_delta_as_loss},
    {"one_lost_frame_costs_one_set", test_one_lost_frame_costs_one_set},
    {"a_lost_sim_clock_frame_costs_no_period", test_a_lost_sim_clock_frame_costs_no_period},
    {"wheel_right_closes_a_set_with_the_previous_imu", test_wheel_right_closes_a_set_with_the_previous_imu},
    {"a_value_older_than_the_max_age_completes_no_set", test_a_value_older_than_the_max_age_completes_no_set},
    {"the_firmware_clock_ages_a_value_too", test_the_firmware_clock_ages_a_value_too},
    {"a_lost_wheel_right_or_a_bad_value_still_costs_the_set", test_a_lost_wheel_right_or_a_bad_value_still_costs_the_set},
    {"counter_wraps_from_14_to_0", test_counter_wraps_from_14_to_0},
    {"out_of_range_is_rejected", test_out_of_range_is_rejected},
    {"mismatched_counters_never_step", test_mismatched_counters_never_step},
    {"incomplete_set_is_dropped_and_counted", test_incomplete_set_is_dropped_and_counted},
    {"watchdog_latches_fault_with_zero_torque", test_watchdog_latches_fault_with_zero_torque},
    {"watchdog_counts_consecutive_periods_only", test_watchdog_counts_consecutive_periods_only},
    {"watchdog_is_not_armed_outside_run", test_watchdog_is_not_armed_outside_run},
    {"only_clear_leaves_fault", test_only_clear_leaves_fault},
    {"disable_sends_zero_torque_and_stops_the_controller", test_disable_sends_zero_torque_and_stops_the_controller},
    {"tilt_limit_latches_fault", test_tilt_limit_latches_fault},
    {"first_fault_keeps_its_code", test_first_fault_keeps_its_code},
    {"heartbeat_every_20_ticks", test_heartbeat_every_20_ticks},
    {"rejections_are_reported_once_per_tick", test_rejections_are_reported_once_per_tick},
    {"every_emitted_frame_passes_its_e2e_check", test_every_emitted_frame_passes_its_e2e_check},
    {"telemetry_carries_s_in_2e_minus_16_nms", test_telemetry_carries_s_in_2e_minus_16_nms},
    {"crc8_check_values", test_crc8_check_values},
    {"identity_at_boot_and_on_request", test_identity_at_boot_and_on_request},
    {"sim_clock_is_wrong_id_unless_the_clock_is_can", test_sim_clock_is_wrong_id_unless_the_clock_is_can},
    {"sim_clock_drives_the_watchdog", test_sim_clock_drives_the_watchdog},
    {"sim_clock_runs_every_period_it_reports", test_sim_clock_runs_every_period_it_reports},
    {"tilt_limit_latches_fault_on_either_side", test_tilt_limit_latches_fault_on_either_side},
    {"clear_request_outside_fault_changes_nothing", test_clear_request_outside_fault_changes_nothing},
    {"watchdog_counts_from_the_enable_after_a_disable", test_watchdog_counts_from_the_enable_after_a_disable},
    {"sim_clock_heartbeat_once_per_frame", test_sim_clock_heartbeat_once_per_frame},
    {"sim_clock_must_advance", test_sim_clock_must_advance},
    {"sim_clock_tick_wraps", test_sim_clock_tick_wraps},
    {"clock_lost_latches_fault_only_in_run", test_clock_lost_latches_fault_only_in_run},
    {"init_on_garbage_memory_behaves_as_a_fresh_boot", test_init_on_garbage_memory_behaves_as_a_fresh_boot},
    {"a_bad_value_of_a_newer_set_stops_the_older_one_filling_in", test_a_bad_value_of_a_newer_set_stops_the_older_one_filling_in},
    {"a_value_fifteen_sets_old_is_not_taken_for_this_sets_value", test_a_value_fifteen_sets_old_is_not_taken_for_this_sets_value},
    {"e2e_protect_keeps_the_high_nibble_of_byte_1", test_e2e_protect_keeps_the_high_nibble_of_byte_1},
    {"one_step_credits_one_period_of_a_multi_period_sim_clock", test_one_step_credits_one_period_of_a_multi_period_sim_clock},
};
#define N_TESTS (sizeof(TESTS) / sizeof(TESTS[0]))

static void dump_out(void)
{
    unsigned i, j;
    for (i = 0u; i < out.count; i++) {
        printf("%03X ", (unsigned)out.frame[i].id);
        for (j = 0u; j < 8u; j++) {
            printf("%02X", out.frame[i].data[j]);
        }
        printf("\n");
    }
}

/* A scripted run touching every transmit message (and counter wrap). */
static void dump(void)
{
    unsigned k;
    uint8_t c = 0u;
    can_frame_t bad;
    reset_all();
    cmd_counter = 0u;
    send_command(MODE_REQ_ENABLE);
    dump_out();
    for (k = 0u; k < 40u; k++) {
        send_set(c);
        dump_out();
        c = proto_next_counter(c);
        tick();
        dump_out();
    }
    bad = imu(c, 0, 0, 0);
    bad.dlc = 4u;
    feed(&bad);
    tick();
    dump_out();
    for (k = 0u; k < MODE_WATCHDOG_PERIODS; k++) {
        tick();
        dump_out();
    }
}

int main(int argc, char **argv)
{
    int i;
    size_t t;
    if (argc < 2) {
        fprintf(stderr, "usage: core_test --list | --dump | all | NAME...\n");
        return 2;
    }
    if (strcmp(argv[1], "--list") == 0) {
        for (t = 0u; t < N_TESTS; t++) {
            printf("%s\n", TESTS[t].name);
        }
        return 0;
    }
    if (strcmp(argv[1], "--dump") == 0) {
        dump();
        return 0;
    }
    for (i = 1; i < argc; i++) {
        int found = 0;
        for (t = 0u; t < N_TESTS; t++) {
            if (strcmp(argv[i], "all") == 0 || strcmp(argv[i], TESTS[t].name) == 0) {
                int before = failures;
                current = TESTS[t].name;
                TESTS[t].fn();
                if (failures == before) {
                    printf("ok %s\n", current);
                }
                found = 1;
            }
        }
        if (!found) {
            printf("FAIL %s: no such test\n", argv[i]);
            failures++;
        }
    }
    return failures == 0 ? 0 : 1;
}
