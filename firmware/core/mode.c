/* The mode state machine and the sensor watchdog (see mode.h). */
#include "mode.h"

void mode_init(mode_state *st_p)
{
    st_p->mode = FW_MODE_IDLE;
    st_p->fault = FW_FAULT_NONE;
    st_p->missed_periods = 0u;
    st_p->steps_pending = 0u;
}

mode_transition_t mode_fault(mode_state *st_p, fw_fault_t fault)
{
    if (st_p->mode == FW_MODE_FAULT) {
        return MODE_TR_NONE;
    }
    st_p->mode = FW_MODE_FAULT;
    st_p->fault = fault;
    st_p->missed_periods = 0u;
    return MODE_TR_FAULTED;
}

mode_transition_t mode_on_request(mode_state *st_p, uint8_t request)
{
    switch (request) {
    case MODE_REQ_ENABLE:
        if (st_p->mode != FW_MODE_IDLE) {
            return MODE_TR_NONE;
        }
        st_p->mode = FW_MODE_RUN;
        /* The watchdog starts counting from the enable, not from the last
         * step seen while idle. */
        st_p->missed_periods = 0u;
        st_p->steps_pending = 0u;
        return MODE_TR_ENABLED;
    case MODE_REQ_DISABLE:
        if (st_p->mode != FW_MODE_RUN) {
            return MODE_TR_NONE;
        }
        st_p->mode = FW_MODE_IDLE;
        return MODE_TR_DISABLED;
    case MODE_REQ_CLEAR_FAULT:
        if (st_p->mode != FW_MODE_FAULT) {
            return MODE_TR_NONE;
        }
        st_p->mode = FW_MODE_IDLE;
        st_p->fault = FW_FAULT_NONE;
        return MODE_TR_CLEARED;
    default:
        return MODE_TR_NONE;
    }
}

mode_transition_t mode_on_step(mode_state *st_p, int16_t pitch_raw)
{
    int32_t tilt = (int32_t)pitch_raw;
    if (st_p->steps_pending < UINT8_MAX) {
        st_p->steps_pending++;
    }
    if (tilt < 0) {
        tilt = -tilt; /* int32: no overflow even for INT16_MIN */
    }
    if (st_p->mode == FW_MODE_RUN && tilt > MODE_TILT_LIMIT_RAW) {
        return mode_fault(st_p, FW_FAULT_TILT_LIMIT);
    }
    return MODE_TR_NONE;
}

mode_transition_t mode_on_tick(mode_state *st_p)
{
    bool stepped = st_p->steps_pending > 0u;
    if (stepped) {
        st_p->steps_pending--;
    }
    if (st_p->mode != FW_MODE_RUN) {
        /* Torque is already zero outside RUN: nothing to guard. */
        st_p->missed_periods = 0u;
        return MODE_TR_NONE;
    }
    if (stepped) {
        st_p->missed_periods = 0u;
        return MODE_TR_NONE;
    }
    if (st_p->missed_periods < MODE_WATCHDOG_PERIODS) {
        st_p->missed_periods++;
    }
    if (st_p->missed_periods >= MODE_WATCHDOG_PERIODS) {
        return mode_fault(st_p, FW_FAULT_WATCHDOG);
    }
    return MODE_TR_NONE;
}

void mode_on_clock_done(mode_state *st_p)
{
    st_p->steps_pending = 0u;
}
