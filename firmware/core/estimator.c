/* The attitude estimator (estimator.h); twmr.estimator.step is its line-for-line twin. */
#include "estimator.h"

#include <string.h>

#if defined(__GNUC__)
#define EST_INLINE static inline __attribute__((always_inline))
#else
#define EST_INLINE static inline
#endif

#define INT32_LIM 2147483647
#define INT16_LIM 32767

/* (v + 2^(n-1)) >> n with n a compile-time constant >= 1; >> of a negative int64 is arithmetic (gcc, clang, arm-none-eabi). */
EST_INLINE int64_t round_shift(int64_t v, int n)
{
    return (v + ((int64_t)1 << (n - 1))) >> n;
}

EST_INLINE int64_t mul32(int32_t a, int32_t b)
{
    return (int64_t)a * b;
}

EST_INLINE void saturated(est_state *st_p, uint32_t flag)
{
    st_p->saturation_flags |= flag;
    st_p->saturation_count++;
}

/* One unsigned compare for -lim <= v <= lim in the common path (|v| < 2^62 everywhere: v + lim cannot overflow). */
EST_INLINE int64_t clamp(int64_t v, int64_t lim, est_state *st_p, uint32_t flag)
{
    if ((uint64_t)(v + lim) > (uint64_t)(2 * lim)) {
        saturated(st_p, flag);
        return v > 0 ? lim : -lim;
    }
    return v;
}

void est_init(est_state *st_p)
{
    memset(st_p, 0, sizeof *st_p);
}

void est_reset(est_state *st_p)
{
    st_p->primed = 0u;
}

void est_step(const est_config *cfg_p, est_state *st_p, const est_imu *imu_p, int16_t speed_left_raw,
              int16_t speed_right_raw, est_output *out_p)
{
    int64_t rate, rate_z, dsum, drate, meas, pred, e, ez;
    int32_t fa, s, s2; /* Q28 */
    int32_t speed_sum = (int32_t)speed_left_raw + (int32_t)speed_right_raw;
    st_p->saturation_flags = 0u;
    rate = (int64_t)imu_p->gyro_y * ((int64_t)1 << EST_BIAS_FRAC) - st_p->bias;
    if (st_p->primed != 0u) {
        dsum = (int64_t)speed_sum - st_p->sum_prev;
        drate = rate - st_p->rate_prev;
    } else {
        dsum = 0;
        drate = 0;
    }
    /* s = (A - f_x) / g with A = R dV/dt + (R + h) d(rate)/dt and fa = -f_x / g (|fa| < 2^30: the part's
     * 4 g full scale, checked by the quantiser). |dsum| <= 2^17, |acc_x| <= 2^15: one smull each on the M4. */
    fa = (int32_t)round_shift(mul32(imu_p->acc_x, cfg_p->c_ax), EST_S_ACC);
    s = (int32_t)clamp(round_shift(mul32((int32_t)dsum, cfg_p->c_dv) + drate * cfg_p->c_dr, EST_S_ACC) + fa,
                       (int64_t)1 << EST_THETA_FRAC, st_p, EST_FLAG_S);
    /* The accelerometer feels A cos(pitch), not A: sin(pitch) = s - (A / g)(1 - cos), 1 - cos = s^2 / 2, and
     * asin(x) = x + x^3 / 6: meas = s + s^2 (s / 6 - (s - fa) / 2) = s + s^2 (fa - 2 s / 3) / 2
     * (twmr.control.estimator); |fa - 2 s / 3| < 2^31, |s^2 (...)| < 2^59. */
    s2 = (int32_t)round_shift(mul32(s, s), EST_THETA_FRAC);
    meas = s + round_shift(mul32(s2, fa - 2 * (int32_t)round_shift(mul32(s, EST_THIRD_Q32), 32)), EST_THETA_FRAC + 1);
    if (st_p->primed != 0u) {
        pred = st_p->theta + round_shift(rate * cfg_p->c_dt, EST_S_DT);
        e = meas - pred;
        st_p->theta = (int32_t)clamp(pred + round_shift(e * cfg_p->k1, EST_S_K1), INT32_LIM, st_p, EST_FLAG_THETA);
        st_p->bias =
            (int32_t)clamp(st_p->bias + round_shift(e * cfg_p->k2, EST_S_K2), cfg_p->bias_max, st_p, EST_FLAG_BIAS);
    } else {
        st_p->theta = (int32_t)meas; /* |meas| < 2^28 + 2^28 (2^30 + 2^28) / 2^29 < 2^30 */
        st_p->primed = 1u;
    }
    st_p->sum_prev = speed_sum;
    st_p->rate_prev = rate;
    out_p->pitch_raw =
        (int16_t)clamp(round_shift(st_p->theta, EST_THETA_FRAC - EST_PITCH_FRAC), INT16_LIM, st_p, EST_FLAG_PITCH);
    out_p->pitch_rate_raw =
        (int16_t)clamp(round_shift(rate * cfg_p->c_rate, EST_S_RATE), INT16_LIM, st_p, EST_FLAG_RATE);
    rate_z = (int64_t)imu_p->gyro_z * ((int64_t)1 << EST_BIAS_FRAC) - st_p->bias_z;
    out_p->yaw_rate_raw = (int16_t)clamp(round_shift(rate_z * cfg_p->c_yaw, EST_S_YAW), INT16_LIM, st_p, EST_FLAG_YAW);
    ez = rate_z - round_shift(mul32((int32_t)speed_left_raw - speed_right_raw, cfg_p->c_ye), EST_S_YE);
    st_p->bias_z =
        (int32_t)clamp(st_p->bias_z + round_shift(ez * cfg_p->kz, EST_S_KZ), cfg_p->bias_max, st_p, EST_FLAG_BIAS_Z);
}
