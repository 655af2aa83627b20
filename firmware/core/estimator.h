/* Attitude estimator: pitch and gyro bias from a raw IMU (ICM-42688-P LSBs) and the wheel speeds.
 *
 * A two-state steady-state Kalman filter (a complementary filter with gyro
 * bias) designed by host/twmr/estimator.py from the design file; its integer
 * constants are generated (firmware/generated/estimator_config.c, twmr
 * codegen). The Python twin twmr.estimator.step mirrors est_step line for
 * line; tests/test_estimator.py checks them bit for bit (UBSan + ASan).
 * Integer only, no dynamic memory. */
#ifndef ESTIMATOR_H
#define ESTIMATOR_H

#include <stdint.h>

#include "estimator_config.h" /* generated: the maps' shifts EST_S_* (compile-time constants) */

#define EST_THETA_FRAC 28        /* pitch state: Q28 rad */
#define EST_BIAS_FRAC 16         /* bias states and corrected rates: 2^-16 gyro LSB */
#define EST_PITCH_FRAC 13        /* pitch_raw: 2^-13 rad (docs/interfaces.md) */
#define EST_THIRD_Q32 1431655765 /* round(2^32 / 3) */

#define EST_FLAG_THETA (1u << 0)
#define EST_FLAG_S (1u << 1)
#define EST_FLAG_BIAS (1u << 2)
#define EST_FLAG_PITCH (1u << 3)
#define EST_FLAG_RATE (1u << 4)
#define EST_FLAG_YAW (1u << 5)
#define EST_FLAG_BIAS_Z (1u << 6)

/* Every multiply is a 64-bit product of an int32 coefficient narrowed by a
 * rounding shift (EST_S_* of estimator_config.h, one per map); each shift keeps
 * the worst-case accumulator below 2^62. */
typedef struct {
    int32_t c_dt;        /* rate -> pitch increment over Ts (EST_S_DT) */
    int32_t c_dv;        /* d(speed sum) -> sin(pitch) (EST_S_ACC) */
    int32_t c_dr;        /* d(rate) -> sin(pitch) (EST_S_ACC) */
    int32_t c_ax;        /* acc_x -> sin(pitch) (EST_S_ACC) */
    int32_t k1;          /* pitch gain (EST_S_K1) */
    int32_t k2;          /* bias gain (EST_S_K2) */
    int32_t c_rate;      /* corrected rate -> pitch_rate_raw, 2^-10 rad/s (EST_S_RATE) */
    int32_t c_yaw;       /* corrected yaw gyro -> yaw_rate_raw, 2^-10 rad/s, eq. 3.39 sign (EST_S_YAW) */
    int32_t c_ye;        /* speed difference -> expected yaw gyro (EST_S_YE) */
    int32_t kz;          /* yaw bias gain (EST_S_KZ) */
    int32_t bias_max;    /* |bias| limit, 2^-16 gyro LSB */
    uint32_t design_tag; /* EST_DESIGN_TAG of the matching header */
} est_config;

typedef struct {
    int16_t gyro_x, gyro_y, gyro_z; /* LSBs, body axes x forward, y left, z up */
    int16_t acc_x, acc_y, acc_z;
} est_imu;

typedef struct {
    int32_t theta;     /* pitch, Q28 rad */
    int32_t bias;      /* pitch gyro bias, 2^-16 LSB */
    int32_t bias_z;    /* yaw gyro bias, 2^-16 LSB */
    int32_t sum_prev;  /* last speed_left + speed_right */
    int64_t rate_prev; /* last corrected pitch rate, 2^-16 LSB */
    uint8_t primed;    /* 0: the next step starts from the accelerometer */
    uint32_t saturation_count;
    uint32_t saturation_flags;
} est_state;

typedef struct {
    int16_t pitch_raw, pitch_rate_raw, yaw_rate_raw; /* the controller's IMU inputs */
} est_output;

void est_init(est_state *st_p);  /* everything 0 */
void est_reset(est_state *st_p); /* restart from the accelerometer; the bias estimates are kept */
void est_step(const est_config *cfg_p, est_state *st_p, const est_imu *imu_p, int16_t speed_left_raw,
              int16_t speed_right_raw, est_output *out_p);

extern const est_config EST_CONFIG; /* generated from the design */

#endif /* ESTIMATOR_H */
