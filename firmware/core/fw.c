/* Glue of the core: frames in -> checks -> mode machine -> maybe a control step -> frames out (see fw.h). */
#include "fw.h"

#include "twmr.h"
#include "twmr_e2e.h"

#if BUS_PROFILE == BUS_PROFILE_ODRIVE
#include "imu.h"
#include "imu_e2e.h"
#include "odrive.h"
#endif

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
#if BUS_PROFILE == BUS_PROFILE_ODRIVE
    uint8_t axis_cmds; /* FW_AXIS_CMD_* for both axes, sent left then right in this order */
    uint32_t axis_state_req;
#endif
} fw_pending_tx;

#if BUS_PROFILE == BUS_PROFILE_ODRIVE
#define FW_AXIS_CMD_CLEAR_ERRORS (0x01u)
#define FW_AXIS_CMD_CONTROLLER_MODE (0x02u)
#define FW_AXIS_CMD_AXIS_STATE (0x04u)
/* ODrive enums (twmr.wire.odrive: AxisState, ControlMode, InputMode). */
#define FW_ODRIVE_AXIS_STATE_IDLE (1u)
#define FW_ODRIVE_AXIS_STATE_CLOSED_LOOP (8u)
#define FW_ODRIVE_CONTROL_MODE_TORQUE (1u)
#define FW_ODRIVE_INPUT_MODE_PASSTHROUGH (1u)
#define FW_ODRIVE_CMD_BITS (5u)
#define FW_ODRIVE_CMD_MASK (0x1Fu)
#endif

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
#if BUS_PROFILE == BUS_PROFILE_ODRIVE
    tx_p->axis_cmds = 0u;
    tx_p->axis_state_req = FW_ODRIVE_AXIS_STATE_IDLE;
#endif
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
#if BUS_PROFILE == BUS_PROFILE_ODRIVE
    est_init(&st_p->est);
    for (i = 0u; i < FW_AXES; i++) {
        st_p->axis[i].enc_raw = 0;
        st_p->axis[i].speed_raw = 0;
        st_p->axis[i].enc_age = FW_ODRIVE_ENC_STALE_TICKS;
        st_p->axis[i].hb_age = FW_ODRIVE_HEARTBEAT_STALE_TICKS;
        st_p->axis[i].axis_error = 0u;
        st_p->axis[i].axis_state = 0u;
    }
    st_p->f32_rejects.nan = 0u;
    st_p->f32_rejects.inf = 0u;
    st_p->f32_rejects.denormal = 0u;
    st_p->f32_rejects.range = 0u;
    st_p->imu_counter = 0u;
#endif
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

#if BUS_PROFILE == BUS_PROFILE_ODRIVE
static const uint32_t fw_odrive_node[FW_AXES] = {ODRIVE_LEFT_NODE_ID, ODRIVE_RIGHT_NODE_ID};
static const int32_t fw_odrive_direction[FW_AXES] = {ODRIVE_DIRECTION_LEFT, ODRIVE_DIRECTION_RIGHT};

/* Append one CANSimple frame (no CRC, no counter: the protocol has none). */
static void fw_emit_odrive(fw_out_frames *out_p, unsigned axis, uint32_t cmd, const uint8_t *packed_p, uint8_t dlc)
{
    can_frame_t *f_p;
    unsigned i;
    if (out_p->count >= FW_MAX_OUT_FRAMES) {
        return; /* cannot happen: one call emits each message at most once per axis */
    }
    f_p = &out_p->frame[out_p->count];
    f_p->id = (fw_odrive_node[axis] << FW_ODRIVE_CMD_BITS) | cmd;
    f_p->flags = 0u;
    f_p->dlc = dlc;
    for (i = 0u; i < CAN_FRAME_DATA_MAX; i++) {
        f_p->data[i] = i < dlc ? packed_p[i] : 0u;
    }
    out_p->count++;
}

static void fw_put_u32le(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)((v >> 8) & 0xFFu);
    p[2] = (uint8_t)((v >> 16) & 0xFFu);
    p[3] = (uint8_t)(v >> 24);
}

static uint32_t fw_get_u32le(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

/* Per axis, in this order: Clear_Errors, Set_Controller_Mode, Set_Input_Torque, Set_Axis_State. The
 * torque at the motor is direction * wheel torque / gear ratio: the direction applied to the integer, the
 * scale (2^-8 N*m / gear ratio) by f32q_encode, so a zero torque is +0.0 on both sides. Set_Input_Torque
 * carries float32 on the wire: packed from its bit pattern, no float type here. */
static void fw_flush_axes(const fw_pending_tx *tx_p, fw_out_frames *out_p)
{
    static const f32q_scale torque_scale = {ODRIVE_SCALE_TORQUE_MUL, ODRIVE_SCALE_TORQUE_SHIFT};
    uint8_t buf[CAN_FRAME_DATA_MAX];
    unsigned a;
    for (a = 0u; a < FW_AXES; a++) {
        if ((tx_p->axis_cmds & FW_AXIS_CMD_CLEAR_ERRORS) != 0u) {
            struct odrive_clear_errors_t m;
            (void)odrive_clear_errors_init(&m);
            (void)odrive_clear_errors_pack(buf, &m, sizeof(buf));
            fw_emit_odrive(out_p, a, ODRIVE_CLEAR_ERRORS_FRAME_ID, buf, (uint8_t)ODRIVE_CLEAR_ERRORS_LENGTH);
        }
        if ((tx_p->axis_cmds & FW_AXIS_CMD_CONTROLLER_MODE) != 0u) {
            struct odrive_set_controller_mode_t m;
            (void)odrive_set_controller_mode_init(&m);
            m.control_mode = FW_ODRIVE_CONTROL_MODE_TORQUE;
            m.input_mode = FW_ODRIVE_INPUT_MODE_PASSTHROUGH;
            (void)odrive_set_controller_mode_pack(buf, &m, sizeof(buf));
            fw_emit_odrive(out_p, a, ODRIVE_SET_CONTROLLER_MODE_FRAME_ID, buf,
                           (uint8_t)ODRIVE_SET_CONTROLLER_MODE_LENGTH);
        }
        if (tx_p->torque) {
            /* |torque_raw| <= 32767: the product with +-1 cannot overflow */
            int32_t motor_raw = fw_odrive_direction[a] * (int32_t)tx_p->torque_raw[a];
            fw_put_u32le(&buf[0], f32q_encode(motor_raw, torque_scale));
            fw_put_u32le(&buf[4], 0u);
            fw_emit_odrive(out_p, a, ODRIVE_SET_INPUT_TORQUE_FRAME_ID, buf, (uint8_t)ODRIVE_SET_INPUT_TORQUE_LENGTH);
        }
        if ((tx_p->axis_cmds & FW_AXIS_CMD_AXIS_STATE) != 0u) {
            struct odrive_set_axis_state_t m;
            (void)odrive_set_axis_state_init(&m);
            m.axis_requested_state = tx_p->axis_state_req;
            (void)odrive_set_axis_state_pack(buf, &m, sizeof(buf));
            fw_emit_odrive(out_p, a, ODRIVE_SET_AXIS_STATE_FRAME_ID, buf, (uint8_t)ODRIVE_SET_AXIS_STATE_LENGTH);
        }
    }
}
#endif

static void fw_flush(fw_state *st_p, const fw_pending_tx *tx_p, fw_out_frames *out_p)
{
    uint8_t buf[CAN_FRAME_DATA_MAX];
#if BUS_PROFILE == BUS_PROFILE_ODRIVE
    fw_flush_axes(tx_p, out_p);
#else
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
#endif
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
#if BUS_PROFILE == BUS_PROFILE_ODRIVE
    /* and both axes to IDLE: a drive must not hold a torque if this firmware stops talking */
    tx_p->axis_cmds = (uint8_t)(tx_p->axis_cmds | FW_AXIS_CMD_AXIS_STATE);
    tx_p->axis_state_req = FW_ODRIVE_AXIS_STATE_IDLE;
#endif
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
#if BUS_PROFILE == BUS_PROFILE_ODRIVE
    if (mode_on_step(&st_p->mode, in_p->pitch_raw) == MODE_TR_FAULTED) {
        /* TILT_LIMIT: this step's torque is zero already; the drives go to IDLE as on any fault */
        tx_p->axis_cmds = (uint8_t)(tx_p->axis_cmds | FW_AXIS_CMD_AXIS_STATE);
        tx_p->axis_state_req = FW_ODRIVE_AXIS_STATE_IDLE;
    }
#else
    (void)mode_on_step(&st_p->mode, in_p->pitch_raw);
#endif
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

#if BUS_PROFILE == BUS_PROFILE_ODRIVE
static void fw_latch(fw_state *st_p, fw_fault_t fault, fw_pending_tx *tx_p)
{
    if (mode_fault(&st_p->mode, fault) == MODE_TR_FAULTED) {
        fw_zero_torque(st_p, tx_p);
        tx_p->status = true;
    }
}

/* The freshness watchdog of each axis: ages count control periods (saturating); in RUN a stale axis
 * latches NODE_STALE. */
static void fw_odrive_tick(fw_state *st_p, fw_pending_tx *tx_p)
{
    unsigned a;
    bool stale = false;
    for (a = 0u; a < FW_AXES; a++) {
        fw_axis *ax_p = &st_p->axis[a];
        /* Stale when this many whole periods passed without one (as the sensor watchdog: N - 1
         * missed periods are ridden through); the age saturates one past the limit. */
        if (ax_p->enc_age <= FW_ODRIVE_ENC_STALE_TICKS) {
            ax_p->enc_age++;
        }
        if (ax_p->hb_age <= FW_ODRIVE_HEARTBEAT_STALE_TICKS) {
            ax_p->hb_age++;
        }
        stale = stale || ax_p->enc_age > FW_ODRIVE_ENC_STALE_TICKS || ax_p->hb_age > FW_ODRIVE_HEARTBEAT_STALE_TICKS;
    }
    if (stale && st_p->mode.mode == FW_MODE_RUN) {
        fw_latch(st_p, FW_FAULT_NODE_STALE, tx_p);
    }
}
#endif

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
#if BUS_PROFILE == BUS_PROFILE_ODRIVE
    fw_odrive_tick(st_p, tx_p);
#endif
    st_p->ticks_since_heartbeat++;
    if (st_p->ticks_since_heartbeat >= FW_HEARTBEAT_TICKS) {
        st_p->ticks_since_heartbeat = 0u;
        tx_p->status = true;
        tx_p->rejects = true;
    } else if (fw_rejects_total(st_p) != st_p->rejects_reported) {
        tx_p->rejects = true;
    }
}

#if BUS_PROFILE == BUS_PROFILE_ODRIVE
/* A valid IMU Sample: the estimator (in every mode, so it has converged when RUN begins), then one
 * control step with the latest encoder estimates of both axes. */
static void fw_odrive_imu(fw_state *st_p, const can_frame_t *in_p, fw_pending_tx *tx_p)
{
    struct imu_sample_t m;
    est_imu imu;
    est_output est;
    oismc_input input;
    (void)imu_sample_unpack(&m, in_p->data, CAN_FRAME_DATA_MAX);
    imu.gyro_x = 0; /* not on the wire: the estimator reads y, z and acc x only */
    imu.gyro_y = m.gyro_y;
    imu.gyro_z = m.gyro_z;
    imu.acc_x = m.accel_x;
    imu.acc_y = 0;
    imu.acc_z = 0;
    est_step(&EST_CONFIG, &st_p->est, &imu, st_p->axis[0].speed_raw, st_p->axis[1].speed_raw, &est);
    input.pitch_raw = est.pitch_raw;
    input.pitch_rate_raw = est.pitch_rate_raw;
    input.yaw_rate_raw = est.yaw_rate_raw;
    input.enc_left_raw = st_p->axis[0].enc_raw;
    input.enc_right_raw = st_p->axis[1].enc_raw;
    input.speed_left_raw = st_p->axis[0].speed_raw;
    input.speed_right_raw = st_p->axis[1].speed_raw;
    input.position_ref_raw = st_p->proto.position_ref_raw;
    input.heading_ref_raw = st_p->proto.heading_ref_raw;
    st_p->imu_counter = (uint8_t)(in_p->data[1] & 0x0Fu);
    fw_control_step(st_p, &input, st_p->imu_counter, tx_p);
    tx_p->rejects = fw_rejects_total(st_p) != st_p->rejects_reported;
}

/* Get_Encoder_Estimates: motor turns and turns/s (float32) -> wheel counts and 2^-9 rad/s. The direction
 * is a sign flip of the float (exact); NaN, inf, denormals and values beyond the Q range are rejected,
 * counted per class and as OUT_OF_RANGE, and the axis keeps its last valid values (its age grows). */
static void fw_odrive_encoder(fw_state *st_p, unsigned a, const can_frame_t *in_p)
{
    static const f32q_scale pos_scale = {ODRIVE_SCALE_POS_MUL, ODRIVE_SCALE_POS_SHIFT};
    static const f32q_scale vel_scale = {ODRIVE_SCALE_VEL_MUL, ODRIVE_SCALE_VEL_SHIFT};
    uint32_t pos_bits = fw_get_u32le(&in_p->data[0]);
    uint32_t vel_bits = fw_get_u32le(&in_p->data[4]);
    int32_t enc = 0;
    int32_t speed = 0;
    f32q_status ps;
    f32q_status vs;
    if (fw_odrive_direction[a] < 0) {
        pos_bits = f32q_negate(pos_bits);
        vel_bits = f32q_negate(vel_bits);
    }
    ps = f32q_decode(pos_bits, pos_scale, ODRIVE_POS_LIMIT, &enc);
    vs = f32q_decode(vel_bits, vel_scale, ODRIVE_VEL_LIMIT, &speed);
    if (ps != F32Q_OK || vs != F32Q_OK) {
        f32q_count(&st_p->f32_rejects, ps);
        f32q_count(&st_p->f32_rejects, vs);
        proto_count_reject(&st_p->proto, PROTO_REJ_OUT_OF_RANGE);
        return;
    }
    st_p->axis[a].enc_raw = enc;
    st_p->axis[a].speed_raw = (int16_t)speed; /* |speed| <= ODRIVE_VEL_LIMIT = 32767 */
    st_p->axis[a].enc_age = 0u;
}

/* Frames of this profile that proto.c does not know: the IMU Sample and CANSimple from our two nodes.
 * False: not one of them (proto_on_frame takes HostCommand and SimClock, and rejects the rest). */
static bool fw_odrive_frame(fw_state *st_p, const can_frame_t *in_p, fw_pending_tx *tx_p)
{
    unsigned a;
    uint32_t cmd;
    if ((in_p->flags & (CAN_FRAME_FLAG_EXT | CAN_FRAME_FLAG_RTR)) != 0u) {
        return false;
    }
    if (in_p->id == IMU_SAMPLE_FRAME_ID) {
        if (proto_accept_protected(&st_p->proto, PROTO_RX_IMU, IMU_SAMPLE_E2E_DATA_ID, in_p)) {
            fw_odrive_imu(st_p, in_p, tx_p);
        }
        return true;
    }
    for (a = 0u; a < FW_AXES; a++) {
        if ((in_p->id >> FW_ODRIVE_CMD_BITS) == fw_odrive_node[a]) {
            break;
        }
    }
    if (a == FW_AXES) {
        return false;
    }
    cmd = in_p->id & FW_ODRIVE_CMD_MASK;
    if (cmd != ODRIVE_HEARTBEAT_FRAME_ID && cmd != ODRIVE_GET_ENCODER_ESTIMATES_FRAME_ID) {
        proto_count_reject(&st_p->proto, PROTO_REJ_WRONG_ID); /* a command to the drive, or another message */
        return true;
    }
    if (in_p->dlc != CAN_FRAME_DATA_MAX) {
        proto_count_reject(&st_p->proto, PROTO_REJ_WRONG_DLC);
        return true;
    }
    if (cmd == ODRIVE_GET_ENCODER_ESTIMATES_FRAME_ID) {
        fw_odrive_encoder(st_p, a, in_p);
    } else {
        struct odrive_heartbeat_t m;
        (void)odrive_heartbeat_unpack(&m, in_p->data, CAN_FRAME_DATA_MAX);
        st_p->axis[a].axis_error = m.axis_error;
        st_p->axis[a].axis_state = m.axis_state;
        st_p->axis[a].hb_age = 0u;
        if (m.axis_error != 0u && st_p->mode.mode == FW_MODE_RUN) {
            fw_latch(st_p, FW_FAULT_AXIS_ERROR, tx_p);
        }
    }
    return true;
}
#endif

void fw_on_frame(fw_state *st_p, const can_frame_t *in_p, fw_out_frames *out_p)
{
    fw_pending_tx tx;
    oismc_input input;
    proto_event ev;

    out_p->count = 0u;
    fw_pending_clear(&tx);
#if BUS_PROFILE == BUS_PROFILE_ODRIVE
    if (fw_odrive_frame(st_p, in_p, &tx)) {
        fw_flush(st_p, &tx, out_p);
        return;
    }
#endif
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
#if BUS_PROFILE == BUS_PROFILE_ODRIVE
            /* torque control with passthrough input, then closed loop (ODrive arms only without an error) */
            tx.axis_cmds = (uint8_t)(FW_AXIS_CMD_CONTROLLER_MODE | FW_AXIS_CMD_AXIS_STATE);
            tx.axis_state_req = FW_ODRIVE_AXIS_STATE_CLOSED_LOOP;
#endif
            break;
        case MODE_TR_DISABLED:
            fw_zero_torque(st_p, &tx);
            tx.status = true;
            break;
        case MODE_TR_CLEARED:
            tx.status = true;
#if BUS_PROFILE == BUS_PROFILE_ODRIVE
            tx.axis_cmds = FW_AXIS_CMD_CLEAR_ERRORS; /* the drives' latched errors too (their watchdog's) */
#endif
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

#if BUS_PROFILE == BUS_PROFILE_ODRIVE
const f32q_rejects *fw_f32_rejects(const fw_state *st_p)
{
    return &st_p->f32_rejects;
}
#endif
