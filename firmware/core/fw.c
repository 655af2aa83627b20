/* Glue of the core: frames in -> checks -> mode machine -> maybe a control step -> frames out (see fw.h). */
#include "fw.h"

#include "twmr.h"
#include "twmr_e2e.h"

/* The rounding shift below relies on >> of a negative int64_t being
 * arithmetic, as oismc.c does (implementation-defined in C11, GCC defines it). */
_Static_assert(((int64_t)-3 >> 1) == -2, "arithmetic right shift of negative int64_t required");

/* What one call will send; each at most once, emitted in ID (priority) order. */
typedef struct {
    bool torque;
    uint8_t torque_sensor_counter;
    int16_t torque_raw[2];
    uint16_t torque_step;
    bool status;
    bool telemetry;
    uint8_t telemetry_sensor_counter;
    int32_t s_raw[2];
    bool rejects;
    bool identity;
} fw_pending_tx;

static void fw_pending_clear(fw_pending_tx *tx_p)
{
    tx_p->torque = false;
    tx_p->torque_sensor_counter = FW_UNSOLICITED;
    tx_p->torque_raw[0] = 0;
    tx_p->torque_raw[1] = 0;
    tx_p->torque_step = 0u;
    tx_p->status = false;
    tx_p->telemetry = false;
    tx_p->telemetry_sensor_counter = FW_UNSOLICITED;
    tx_p->s_raw[0] = 0;
    tx_p->s_raw[1] = 0;
    tx_p->rejects = false;
    tx_p->identity = false;
}

void fw_init(fw_state *st_p, const oismc_config *cfg_p)
{
    unsigned i;
    st_p->cfg_p = cfg_p;
    proto_init(&st_p->proto);
    mode_init(&st_p->mode);
    oismc_reset(&st_p->ctl);
    st_p->steps_done = 0u;
    st_p->saturation_count = 0u;
    for (i = 0u; i < (unsigned)FW_TX_MESSAGES; i++) {
        st_p->tx_counter[i] = 0u;
    }
    st_p->ticks_since_heartbeat = 0u;
    st_p->rejects_reported = 0u;
    st_p->controller_steps = 0u;
    st_p->clock = FW_CLOCK_PORT;
    st_p->clock_frames = 0u;
}

void fw_set_clock(fw_state *st_p, fw_clock_t clock)
{
    st_p->clock = clock;
    st_p->proto.accept_clock = (clock == FW_CLOCK_CAN);
}

static uint32_t fw_rejects_total(const fw_state *st_p)
{
    uint32_t sum = 0u;
    unsigned i;
    for (i = 0u; i < (unsigned)PROTO_REJ_CLASSES; i++) {
        sum += st_p->proto.rejects[i]; /* unsigned: wraps, only compared for change */
    }
    return sum;
}

/* s from the controller's format (2^-OISMC_S_FRAC_BITS) to the wire's
 * (2^-16 N*m*s): round half up, then saturate to 24 bits. */
static int32_t fw_s_to_wire(int32_t s_raw)
{
    int64_t v = (int64_t)s_raw;
#if OISMC_S_FRAC_BITS > FW_S_WIRE_FRAC
    v = (v + ((int64_t)1 << (OISMC_S_FRAC_BITS - FW_S_WIRE_FRAC - 1))) >> (OISMC_S_FRAC_BITS - FW_S_WIRE_FRAC);
#elif OISMC_S_FRAC_BITS < FW_S_WIRE_FRAC
    v = v * ((int64_t)1 << (FW_S_WIRE_FRAC - OISMC_S_FRAC_BITS)); /* |s_raw| < 2^31: no overflow */
#endif
    if (v > FW_S_MAX) {
        return FW_S_MAX;
    }
    if (v < -FW_S_MAX) {
        return -FW_S_MAX;
    }
    return (int32_t)v;
}

/* Append one frame: id, 8 packed bytes, then the E2E counter and CRC. */
static void fw_emit(fw_state *st_p, fw_out_frames *out_p, fw_tx_t tx, uint32_t id, uint16_t data_id,
                    const uint8_t *packed_p)
{
    can_frame_t *f_p;
    unsigned i;
    if (out_p->count >= FW_MAX_OUT_FRAMES) {
        return; /* cannot happen: one call emits each message at most once */
    }
    f_p = &out_p->frame[out_p->count];
    f_p->id = id;
    f_p->flags = 0u;
    f_p->dlc = CAN_FRAME_DATA_MAX;
    for (i = 0u; i < CAN_FRAME_DATA_MAX; i++) {
        f_p->data[i] = packed_p[i];
    }
    proto_e2e_protect(data_id, f_p->data, st_p->tx_counter[tx]);
    st_p->tx_counter[tx] = proto_next_counter(st_p->tx_counter[tx]);
    out_p->count++;
}

static void fw_flush(fw_state *st_p, const fw_pending_tx *tx_p, fw_out_frames *out_p)
{
    uint8_t buf[CAN_FRAME_DATA_MAX];
    if (tx_p->torque) {
        struct twmr_torque_command_t m;
        (void)twmr_torque_command_init(&m);
        m.sensor_counter = tx_p->torque_sensor_counter;
        m.torque_left = tx_p->torque_raw[0];
        m.torque_right = tx_p->torque_raw[1];
        m.step = tx_p->torque_step;
        (void)twmr_torque_command_pack(buf, &m, sizeof(buf));
        fw_emit(st_p, out_p, FW_TX_TORQUE, TWMR_TORQUE_COMMAND_FRAME_ID, TWMR_TORQUE_COMMAND_E2E_DATA_ID, buf);
    }
    if (tx_p->status) {
        struct twmr_fw_status_t m;
        (void)twmr_fw_status_init(&m);
        m.mode = (uint8_t)st_p->mode.mode;
        m.fault_code = (uint8_t)st_p->mode.fault;
        m.step_count = (uint16_t)(st_p->steps_done & 0xFFFFu);
        m.saturation_count = (uint16_t)(st_p->saturation_count & 0xFFFFu);
        m.incomplete_sets = (uint8_t)(st_p->proto.incomplete_sets & 0xFFu);
        (void)twmr_fw_status_pack(buf, &m, sizeof(buf));
        fw_emit(st_p, out_p, FW_TX_STATUS, TWMR_FW_STATUS_FRAME_ID, TWMR_FW_STATUS_E2E_DATA_ID, buf);
    }
    if (tx_p->telemetry) {
        struct twmr_fw_telemetry_t m;
        (void)twmr_fw_telemetry_init(&m);
        m.sensor_counter = tx_p->telemetry_sensor_counter;
        m.s1 = fw_s_to_wire(tx_p->s_raw[0]);
        m.s2 = fw_s_to_wire(tx_p->s_raw[1]);
        (void)twmr_fw_telemetry_pack(buf, &m, sizeof(buf));
        fw_emit(st_p, out_p, FW_TX_TELEMETRY, TWMR_FW_TELEMETRY_FRAME_ID, TWMR_FW_TELEMETRY_E2E_DATA_ID, buf);
    }
    if (tx_p->rejects) {
        struct twmr_fw_rejects_t m;
        const uint32_t *r = st_p->proto.rejects;
        (void)twmr_fw_rejects_init(&m);
        m.wrong_id = (uint8_t)(r[PROTO_REJ_WRONG_ID] & 0xFFu);
        m.wrong_dlc = (uint8_t)(r[PROTO_REJ_WRONG_DLC] & 0xFFu);
        m.bad_crc = (uint8_t)(r[PROTO_REJ_BAD_CRC] & 0xFFu);
        m.repeated_counter = (uint8_t)(r[PROTO_REJ_REPEATED_COUNTER] & 0xFFu);
        m.skipped_counter = (uint8_t)(r[PROTO_REJ_SKIPPED_COUNTER] & 0xFFu);
        m.out_of_range = (uint8_t)(r[PROTO_REJ_OUT_OF_RANGE] & 0xFFu);
        (void)twmr_fw_rejects_pack(buf, &m, sizeof(buf));
        fw_emit(st_p, out_p, FW_TX_REJECTS, TWMR_FW_REJECTS_FRAME_ID, TWMR_FW_REJECTS_E2E_DATA_ID, buf);
        st_p->rejects_reported = fw_rejects_total(st_p);
    }
    if (tx_p->identity) {
        struct twmr_fw_identity_t m;
        (void)twmr_fw_identity_init(&m);
        m.protocol_version = (uint8_t)TWMR_PROTOCOL_VERSION;
        m.design_hash = st_p->cfg_p->design_tag; /* the first 32 bits of OISMC_DESIGN_SHA256 */
        (void)twmr_fw_identity_pack(buf, &m, sizeof(buf));
        fw_emit(st_p, out_p, FW_TX_IDENTITY, TWMR_FW_IDENTITY_FRAME_ID, TWMR_FW_IDENTITY_E2E_DATA_ID, buf);
    }
}

/* An unsolicited zero torque: on entering FAULT or leaving RUN, the wheels
 * must not keep the last command until the next sensor set. */
static void fw_zero_torque(const fw_state *st_p, fw_pending_tx *tx_p)
{
    tx_p->torque = true;
    tx_p->torque_sensor_counter = FW_UNSOLICITED;
    tx_p->torque_raw[0] = 0;
    tx_p->torque_raw[1] = 0;
    tx_p->torque_step = (uint16_t)(st_p->steps_done & 0xFFFFu);
}

/* The controller's outputs this core uses. The only place that knows the
 * field names of oismc_output. */
static void fw_take_output(fw_state *st_p, const oismc_output *o_p, fw_pending_tx *tx_p)
{
    tx_p->torque_raw[0] = o_p->torque_raw[0];
    tx_p->torque_raw[1] = o_p->torque_raw[1];
    tx_p->s_raw[0] = o_p->s_raw[0];
    tx_p->s_raw[1] = o_p->s_raw[1];
    st_p->saturation_count = (uint32_t)o_p->saturation_count;
}

static void fw_control_step(fw_state *st_p, const oismc_input *in_p, uint8_t set_counter, fw_pending_tx *tx_p)
{
    uint16_t step = (uint16_t)(st_p->steps_done & 0xFFFFu);
    st_p->steps_done++;
    (void)mode_on_step(&st_p->mode, in_p->pitch_raw);
    tx_p->torque = true;
    tx_p->torque_sensor_counter = set_counter;
    tx_p->torque_step = step;
    tx_p->telemetry = true;
    tx_p->telemetry_sensor_counter = set_counter;
    tx_p->status = true;
    if (st_p->mode.mode == FW_MODE_RUN) {
        oismc_output out;
        oismc_step(st_p->cfg_p, &st_p->ctl, in_p, &out);
        st_p->controller_steps++;
        fw_take_output(st_p, &out, tx_p);
    }
    /* IDLE and FAULT (including a TILT_LIMIT fault of this very step): the
     * pending torque and s stay zero. */
}

/* One control period of the clock, merged into *tx_p: the watchdog (zero
 * torque and status on its fault), the heartbeat, and the rejects report.
 * Merging makes the n periods of one SimClock frame emit each message at
 * most once, like a single fw_on_tick. */
static void fw_tick_into(fw_state *st_p, fw_pending_tx *tx_p)
{
    proto_on_period(&st_p->proto); /* the sensor values' age (freshness) by the firmware's own clock */
    if (mode_on_tick(&st_p->mode) == MODE_TR_FAULTED) {
        fw_zero_torque(st_p, tx_p);
        tx_p->status = true;
    }
    st_p->ticks_since_heartbeat++;
    if (st_p->ticks_since_heartbeat >= FW_HEARTBEAT_TICKS) {
        st_p->ticks_since_heartbeat = 0u;
        tx_p->status = true;
        tx_p->rejects = true;
    } else if (fw_rejects_total(st_p) != st_p->rejects_reported) {
        tx_p->rejects = true;
    }
}

void fw_on_frame(fw_state *st_p, const can_frame_t *in_p, fw_out_frames *out_p)
{
    fw_pending_tx tx;
    oismc_input input;
    proto_event ev;

    out_p->count = 0u;
    fw_pending_clear(&tx);
    ev = proto_on_frame(&st_p->proto, in_p, &input);
    switch (ev.kind) {
    case PROTO_EV_STEP:
        fw_control_step(st_p, &input, ev.set_counter, &tx);
        tx.rejects = fw_rejects_total(st_p) != st_p->rejects_reported;
        break;
    case PROTO_EV_COMMAND:
        tx.identity = ev.mode_request == (uint8_t)MODE_REQ_IDENTIFY;
        switch (mode_on_request(&st_p->mode, ev.mode_request)) {
        case MODE_TR_ENABLED:
            /* s(0) = 0 at the first step of the run: the controller captures x(0) again. */
            oismc_reset(&st_p->ctl);
            tx.status = true;
            break;
        case MODE_TR_DISABLED:
            fw_zero_torque(st_p, &tx);
            tx.status = true;
            break;
        case MODE_TR_CLEARED:
            tx.status = true;
            break;
        case MODE_TR_FAULTED:
        case MODE_TR_NONE:
        default:
            break;
        }
        break;
    case PROTO_EV_CLOCK: {
        /* Only reachable with FW_CLOCK_CAN (proto rejects SimClock otherwise). */
        uint16_t i;
        st_p->clock_frames++;
        for (i = 0u; i < ev.clock_ticks; i++) {
            fw_tick_into(st_p, &tx);
        }
        if (ev.clock_ticks > 0u) {
            mode_on_clock_done(&st_p->mode);
        }
        break;
    }
    case PROTO_EV_REJECTED:
        /* Counted; reported with the next step or tick (a flood of bad
         * frames must not turn into a flood of reports). */
    case PROTO_EV_SENSOR:
    default:
        break;
    }
    fw_flush(st_p, &tx, out_p);
}

void fw_on_boot(fw_state *st_p, fw_out_frames *out_p)
{
    fw_pending_tx tx;
    out_p->count = 0u;
    fw_pending_clear(&tx);
    tx.identity = true;
    fw_flush(st_p, &tx, out_p);
}

void fw_on_tick(fw_state *st_p, fw_out_frames *out_p)
{
    fw_pending_tx tx;
    out_p->count = 0u;
    fw_pending_clear(&tx);
    fw_tick_into(st_p, &tx);
    mode_on_clock_done(&st_p->mode);
    fw_flush(st_p, &tx, out_p);
}

void fw_on_tx_failed(fw_state *st_p, fw_out_frames *out_p)
{
    fw_pending_tx tx;
    out_p->count = 0u;
    fw_pending_clear(&tx);
    if (mode_fault(&st_p->mode, FW_FAULT_TX_FAILED) == MODE_TR_FAULTED) {
        fw_zero_torque(st_p, &tx);
        tx.status = true;
    }
    fw_flush(st_p, &tx, out_p);
}

void fw_on_clock_lost(fw_state *st_p, fw_out_frames *out_p)
{
    fw_pending_tx tx;
    out_p->count = 0u;
    fw_pending_clear(&tx);
    /* Like the watchdog, only RUN is guarded: torque is already zero elsewhere. */
    if (st_p->mode.mode == FW_MODE_RUN && mode_fault(&st_p->mode, FW_FAULT_CLOCK_LOST) == MODE_TR_FAULTED) {
        fw_zero_torque(st_p, &tx);
        tx.status = true;
    }
    fw_flush(st_p, &tx, out_p);
}

fw_mode_t fw_mode(const fw_state *st_p)
{
    return st_p->mode.mode;
}

fw_fault_t fw_fault(const fw_state *st_p)
{
    return st_p->mode.fault;
}

uint32_t fw_steps_done(const fw_state *st_p)
{
    return st_p->steps_done;
}

uint32_t fw_clock_frames(const fw_state *st_p)
{
    return st_p->clock_frames;
}

uint32_t fw_rejects(const fw_state *st_p, proto_reject_t why)
{
    return (unsigned)why < (unsigned)PROTO_REJ_CLASSES ? st_p->proto.rejects[why] : 0u;
}

uint32_t fw_lost_frames(const fw_state *st_p)
{
    return st_p->proto.lost_frames;
}
