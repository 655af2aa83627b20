/* Fixed-point discrete-time OISMC: the portable controller core (docs/fixed-point.md).
 *
 * The arithmetic is fixed here once; every design-dependent number (word
 * length, formats, gains, limits) comes from the generated constants in
 * firmware/generated/oismc_config.{h,c} (`twmr codegen`). The Python twin
 * (host/twmr/twin.py) mirrors oismc.c line for line. No heap, no floating
 * point, no libm; C11. */
#ifndef OISMC_H
#define OISMC_H

#include <stdint.h>

#include "oismc_config.h" /* generated: OISMC_WORD_BITS, formats, design hash */

#if OISMC_WORD_BITS == 32
typedef int32_t oismc_word; /* every controller signal */
typedef int64_t oismc_acc;  /* products and their sums: 32 x 32 -> 64 (SMLAL on a Cortex-M4) */
#define OISMC_WORD_MAX INT32_MAX
#elif OISMC_WORD_BITS == 16
typedef int16_t oismc_word;
typedef int32_t oismc_acc; /* 16 x 16 -> 32 */
#define OISMC_WORD_MAX INT16_MAX
#else
#error "OISMC_WORD_BITS must be 16 or 32"
#endif

/* Smoothing of the switching term (oismc_config.smoothing). */
#define OISMC_SMOOTHING_RELAY 0u      /* s / (|s| + delta), eq. 4.37 */
#define OISMC_SMOOTHING_SATURATION 1u /* s / max(|s|, delta) */
#define OISMC_SMOOTHING_SIGN 2u       /* s / |s|, phi(0) = 0 */

/* Fraction bits of phi (|phi| <= 1.0 = 2^14) and of the relay's normalised magnitudes. */
#define OISMC_PHI_FRAC_BITS 14
#define OISMC_NORM_BITS 14

/* Bits of saturation_flags: which narrowing clamped in this step (docs/fixed-point.md section 3). */
#define OISMC_FLAG_E(j) (1u << (j))                   /* e[0..5]: tilt .. yaw rate */
#define OISMC_FLAG_UE(i) (1u << (6 + (i)))            /* nominal torque u_e[0..1] */
#define OISMC_FLAG_S(i) (1u << (8 + (i)))             /* sliding variable s[0..1] */
#define OISMC_FLAG_US(i) (1u << (10 + (i)))           /* switching torque u_s[0..1] */
#define OISMC_FLAG_P(i) (1u << (12 + (i)))            /* prediction p[0..1] */
#define OISMC_FLAG_TORQUE_LIMIT(i) (1u << (14 + (i))) /* torque_raw[i] hit the torque limit */

/* Raw sensor and setpoint integers in the wire units of docs/interfaces.md. */
typedef struct {
    int16_t pitch_raw, pitch_rate_raw, yaw_rate_raw;
    int32_t enc_left_raw, enc_right_raw;
    int16_t speed_left_raw, speed_right_raw;
    int32_t position_ref_raw;
    int16_t heading_ref_raw;
} oismc_input;

/* The design's constants (generated). Each linear map is
 * y = narrow(sum_j c_j x_j, shift): the coefficients are chosen so that the
 * accumulator cannot overflow for any input (docs/fixed-point.md section 4).
 * The shifts are the compile-time constants OISMC_SHIFT_* of oismc_config.h
 * (a constant 64-bit shift is 2-3 Cortex-M4 instructions, a variable one a
 * dozen), so a table only fits the header generated with it: both carry the
 * design's tag (the first 32 bits of its SHA-256). */
typedef struct {
    uint32_t design_tag; /* == OISMC_DESIGN_TAG of the matching oismc_config.h */
    /* input stage: int32 coefficients, int64 accumulators, -> e[0..5] */
    int32_t in_tilt_pitch;                     /* e[0] tilt = pitch */
    int32_t in_rate_pitch_rate;                /* e[1] tilt rate = pitch rate */
    int32_t in_pos_enc_left, in_pos_enc_right; /* e[2] = R (enc mean + pitch) - position_ref */
    int32_t in_pos_pitch, in_pos_ref;
    int32_t in_vel_speed_left, in_vel_speed_right; /* e[3] = R (speed mean + pitch rate) */
    int32_t in_vel_pitch_rate;
    int32_t in_yaw_enc_left, in_yaw_enc_right; /* e[4] = R (enc_l - enc_r) / D - heading_ref */
    int32_t in_yaw_ref;
    int32_t in_yaw_rate; /* e[5] yaw rate = gyro */
    /* u_e = -K e */
    oismc_word ue_e[2][6];
    /* s = s + G e - p */
    oismc_word s_e[2][6];
    oismc_word s_s[2];
    oismc_word s_p[2];
    /* u_s = -(eta M) phi - (k M) s */
    oismc_word us_phi[2][2];
    oismc_word us_s[2][2];
    /* torque = u_e + u_s, clamped to +-torque_limit_raw */
    oismc_word t_ue[2];
    oismc_word t_us[2];
    /* p = (G Phi) e + (G Gam) u_e: the prediction of G e at the next sample */
    oismc_word p_e[2][6];
    oismc_word p_ue[2][2];
    oismc_word delta_raw;     /* delta in LSB of s, >= 1 */
    int16_t torque_limit_raw; /* in torque_raw LSB (2^-8 N*m) */
    uint8_t smoothing;        /* OISMC_SMOOTHING_* */
} oismc_config;

/* Controller state. s, p, primed and the counters carry over between steps;
 * the rest is the last step's intermediates, kept for telemetry and for the
 * bit-exact comparison with the twin. */
typedef struct {
    oismc_word s[2];           /* sliding variable, LSB 2^-OISMC_S_FRAC_BITS N*m*s */
    oismc_word p[2];           /* prediction of G e for the next step */
    oismc_word e[6];           /* error state x - x_ref */
    oismc_word u_e[2];         /* nominal torque */
    oismc_word u_s[2];         /* switching torque */
    oismc_word phi[2];         /* smoothed unit vector, Q14 */
    uint32_t norm_shift;       /* relay: normalisation shift n */
    uint32_t root;             /* relay: isqrt(b0^2 + b1^2) */
    uint32_t den;              /* relay: divisor (>= 1 unless sign smoothing at s = 0) */
    uint32_t saturation_count; /* clamps since reset (narrowings and torque limit), wraps */
    uint32_t saturation_flags; /* OISMC_FLAG_* of the last step */
    uint8_t primed;            /* 0 after reset: the next step captures x(0), s = 0 */
} oismc_state;

typedef struct {
    int16_t torque_raw[2];     /* left, right: 2^-8 N*m */
    int32_t s_raw[2];          /* s widened to int32, LSB 2^-OISMC_S_FRAC_BITS N*m*s */
    uint32_t saturation_count; /* as in the state */
    uint16_t saturation_flags; /* OISMC_FLAG_* of this step */
} oismc_output;

void oismc_reset(oismc_state *st_p); /* next step captures x(0): s(0) = 0 */
void oismc_step(const oismc_config *cfg_p, oismc_state *st_p, const oismc_input *in_p, oismc_output *out_p);

/* floor(sqrt(q)) for every uint32 q (integer Newton iteration from above); exported for the tests. */
uint32_t oismc_isqrt32(uint32_t q);

extern const oismc_config OISMC_CONFIG; /* generated from the design */

#endif /* OISMC_H */
