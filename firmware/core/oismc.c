/* Fixed-point discrete-time OISMC: one control step (docs/fixed-point.md).
 *
 * Every multiply-accumulate is a "linear map" whose coefficients the
 * generator chose so that the accumulator cannot overflow for ANY input
 * (section 4); every narrowing rounds half up and saturates, and every clamp
 * is counted (section 3); the relay uses only 32-bit unsigned arithmetic with
 * a divisor that cannot be zero (section 5). host/twmr/twin.py mirrors this
 * file line for line: change both or neither.
 *
 * Speed (Cortex-M4 budget: < 800 instructions per step): the helpers are
 * forced inline so that each narrowing's shift is a compile-time constant
 * (OISMC_SHIFT_*), and the 6-term dot products are unrolled; at -Os gcc
 * would otherwise call them and shift 64-bit values by a variable amount. */
#include "oismc.h"

#include <limits.h>

#if defined(__GNUC__)
#define OISMC_INLINE inline __attribute__((always_inline))
/* An empty asm that "may change" w: the narrowed word is then an opaque
 * 32-bit value. Without it gcc keeps the clamped 64-bit accumulator for the
 * next products (the clamp proves they are equal) and multiplies 64 x 32 bits
 * in five instructions instead of one SMLAL. No effect on the value. */
#define OISMC_OPAQUE(w) __asm__("" : "+r"(w))
#else
#define OISMC_INLINE inline
#define OISMC_OPAQUE(w) ((void)0)
#endif

/* The rounding shift relies on >> of a negative signed value being an
 * arithmetic (sign-extending) shift. C11 6.5.7p5 leaves it
 * implementation-defined (not undefined); GCC defines it so. Refuse to build
 * anywhere it does not hold. */
_Static_assert((-1 >> 1) == -1, "arithmetic right shift of negative int required");
_Static_assert(((int64_t)-3 >> 1) == -2, "arithmetic right shift of negative int64_t required");

/* Every narrowing shifts by 1 .. accumulator bits - 2 (the generator guarantees it). */
#define OISMC_ACC_BITS (2 * OISMC_WORD_BITS)
_Static_assert(OISMC_SHIFT_IN0 >= 1 && OISMC_SHIFT_IN0 <= 62 && OISMC_SHIFT_IN1 >= 1 && OISMC_SHIFT_IN1 <= 62
                   && OISMC_SHIFT_IN2 >= 1 && OISMC_SHIFT_IN2 <= 62 && OISMC_SHIFT_IN3 >= 1 && OISMC_SHIFT_IN3 <= 62
                   && OISMC_SHIFT_IN4 >= 1 && OISMC_SHIFT_IN4 <= 62 && OISMC_SHIFT_IN5 >= 1 && OISMC_SHIFT_IN5 <= 62,
               "input-stage shifts out of range");
_Static_assert(OISMC_SHIFT_UE >= 1 && OISMC_SHIFT_UE <= OISMC_ACC_BITS - 2 && OISMC_SHIFT_S >= 1
                   && OISMC_SHIFT_S <= OISMC_ACC_BITS - 2 && OISMC_SHIFT_US >= 1 && OISMC_SHIFT_US <= OISMC_ACC_BITS - 2
                   && OISMC_SHIFT_T >= 1 && OISMC_SHIFT_T <= OISMC_ACC_BITS - 2 && OISMC_SHIFT_P >= 1
                   && OISMC_SHIFT_P <= OISMC_ACC_BITS - 2,
               "core shifts out of range");

/* A clamp happened: flag the signal for this step and count it. */
static void saturated(oismc_state *st_p, uint32_t flag)
{
    st_p->saturation_flags |= flag;
    st_p->saturation_count++; /* unsigned: wraps modulo 2^32 by definition */
}

/* narrow(acc, n) = clamp((acc + 2^(n-1)) >> n, -WMAX, WMAX), counted: round
 * half up, then saturate. The generator bounded |acc| + 2^(n-1) by the
 * accumulator's maximum, so the addition cannot overflow. */
static OISMC_INLINE oismc_word narrow(oismc_acc acc, unsigned shift, oismc_state *st_p, uint32_t flag)
{
    oismc_acc v = (acc + ((oismc_acc)1 << (shift - 1u))) >> shift;
    oismc_word w;
    if (v > OISMC_WORD_MAX) {
        w = OISMC_WORD_MAX;
        saturated(st_p, flag);
    } else if (v < -OISMC_WORD_MAX) {
        w = -OISMC_WORD_MAX;
        saturated(st_p, flag);
    } else {
        w = (oismc_word)v;
    }
    OISMC_OPAQUE(w);
    return w;
}

/* The input stage's narrowing: int64 accumulator (the wire carries int32). */
static OISMC_INLINE oismc_word narrow_in(int64_t acc, unsigned shift, oismc_state *st_p, uint32_t flag)
{
    int64_t v = (acc + ((int64_t)1 << (shift - 1u))) >> shift;
    oismc_word w;
    if (v > OISMC_WORD_MAX) {
        w = OISMC_WORD_MAX;
        saturated(st_p, flag);
    } else if (v < -OISMC_WORD_MAX) {
        w = -OISMC_WORD_MAX;
        saturated(st_p, flag);
    } else {
        w = (oismc_word)v;
    }
    OISMC_OPAQUE(w);
    return w;
}

static OISMC_INLINE int64_t mul_in(int32_t c, int32_t x)
{
    return (int64_t)c * (int64_t)x; /* |product| <= 2^62 */
}

static OISMC_INLINE oismc_acc mul(oismc_word c, oismc_word x)
{
    return (oismc_acc)c * (oismc_acc)x; /* W x W -> 2W, cannot overflow */
}

/* Unrolled; every partial sum is within the generator's bound. */
static OISMC_INLINE oismc_acc dot6(const oismc_word c[6], const oismc_word x[6])
{
    return mul(c[0], x[0]) + mul(c[1], x[1]) + mul(c[2], x[2]) + mul(c[3], x[3]) + mul(c[4], x[4]) + mul(c[5], x[5]);
}

/* |v| as uint32, defined for the most negative word too. */
static OISMC_INLINE uint32_t magnitude(oismc_word v)
{
    return v < 0 ? 0u - (uint32_t)v : (uint32_t)v;
}

/* Unsigned round-half-up shift; n = 0 leaves v. v <= 2^31 and n <= 18 here: no wrap. */
static OISMC_INLINE uint32_t round_shift_u(uint32_t v, uint32_t n)
{
    return (v + ((1u << n) >> 1)) >> n;
}

/* Number of significant bits of v (0 for 0). */
static OISMC_INLINE uint32_t bitlen32(uint32_t v)
{
#if defined(__GNUC__) && UINT_MAX == 0xFFFFFFFFu
    return v == 0u ? 0u : 32u - (uint32_t)__builtin_clz(v); /* one CLZ on a Cortex-M4 */
#else
    uint32_t n = 0u;
    while (v != 0u) {
        v >>= 1;
        n++;
    }
    return n;
#endif
}

uint32_t oismc_isqrt32(uint32_t q)
{
    /* Integer Newton (Heron) iteration from above: from any x >= floor(sqrt(q)),
     * x' = (x + q / x) / 2 (floor divisions) decreases strictly until
     * x = floor(sqrt(q)), where x' >= x. The start 2^ceil(L/2), L = bitlen(q),
     * is above sqrt(q) (q < 2^L) by at most 2x, so about five divisions
     * (UDIV) suffice. x <= 2^16 and q / x <= 2^16 + 2: no wrap. */
    uint32_t x;
    uint32_t y;
    if (q == 0u) {
        return 0u;
    }
    x = 1u << ((bitlen32(q) + 1u) >> 1);
    y = (x + q / x) >> 1;
    while (y < x) {
        x = y;
        y = (x + q / x) >> 1;
    }
    return x;
}

void oismc_reset(oismc_state *st_p)
{
    /* Member by member (no memset call; the struct is small and the
     * compiler keeps it to a few stores). */
    unsigned j;
    for (j = 0u; j < 2u; j++) {
        st_p->s[j] = 0;
        st_p->p[j] = 0;
        st_p->u_e[j] = 0;
        st_p->u_s[j] = 0;
        st_p->phi[j] = 0;
    }
    for (j = 0u; j < 6u; j++) {
        st_p->e[j] = 0;
    }
    st_p->norm_shift = 0u;
    st_p->root = 0u;
    st_p->den = 0u;
    st_p->saturation_count = 0u;
    st_p->saturation_flags = 0u;
    st_p->primed = 0u;
}

void oismc_step(const oismc_config *cfg_p, oismc_state *st_p, const oismc_input *in_p, oismc_output *out_p)
{
    unsigned i;
    st_p->saturation_flags = 0u;

    /* 1. error state e = x - x_ref from the raw integers (interfaces.md mapping) */
    st_p->e[0] = narrow_in(mul_in(cfg_p->in_tilt_pitch, in_p->pitch_raw), OISMC_SHIFT_IN0, st_p, OISMC_FLAG_E(0));
    st_p->e[1] =
        narrow_in(mul_in(cfg_p->in_rate_pitch_rate, in_p->pitch_rate_raw), OISMC_SHIFT_IN1, st_p, OISMC_FLAG_E(1));
    st_p->e[2] = narrow_in(
        mul_in(cfg_p->in_pos_enc_left, in_p->enc_left_raw) + mul_in(cfg_p->in_pos_enc_right, in_p->enc_right_raw)
            + mul_in(cfg_p->in_pos_pitch, in_p->pitch_raw) + mul_in(cfg_p->in_pos_ref, in_p->position_ref_raw),
        OISMC_SHIFT_IN2, st_p, OISMC_FLAG_E(2));
    st_p->e[3] = narrow_in(mul_in(cfg_p->in_vel_speed_left, in_p->speed_left_raw)
                               + mul_in(cfg_p->in_vel_speed_right, in_p->speed_right_raw)
                               + mul_in(cfg_p->in_vel_pitch_rate, in_p->pitch_rate_raw),
                           OISMC_SHIFT_IN3, st_p, OISMC_FLAG_E(3));
    st_p->e[4] = narrow_in(mul_in(cfg_p->in_yaw_enc_left, in_p->enc_left_raw)
                               + mul_in(cfg_p->in_yaw_enc_right, in_p->enc_right_raw)
                               + mul_in(cfg_p->in_yaw_ref, in_p->heading_ref_raw),
                           OISMC_SHIFT_IN4, st_p, OISMC_FLAG_E(4));
    st_p->e[5] = narrow_in(mul_in(cfg_p->in_yaw_rate, in_p->yaw_rate_raw), OISMC_SHIFT_IN5, st_p, OISMC_FLAG_E(5));

    /* 2. nominal torque u_e = -K e */
    for (i = 0u; i < 2u; i++) {
        st_p->u_e[i] = narrow(dot6(cfg_p->ue_e[i], st_p->e), OISMC_SHIFT_UE, st_p, OISMC_FLAG_UE(i));
    }

    /* 3. sliding variable: s = 0 on the first step after reset (captures
     * x(0)), else s + G e - p with the previous step's s and p */
    for (i = 0u; i < 2u; i++) {
        if (st_p->primed != 0u) {
            st_p->s[i] =
                narrow(dot6(cfg_p->s_e[i], st_p->e) + mul(cfg_p->s_s[i], st_p->s[i]) + mul(cfg_p->s_p[i], st_p->p[i]),
                       OISMC_SHIFT_S, st_p, OISMC_FLAG_S(i));
        } else {
            st_p->s[i] = 0;
        }
    }

    /* 4. relay phi = s / (|s| + delta) on normalised magnitudes, 32-bit only */
    {
        uint32_t a0 = magnitude(st_p->s[0]);
        uint32_t a1 = magnitude(st_p->s[1]);
        uint32_t m = a0 > a1 ? a0 : a1;
        uint32_t n = m < (1u << OISMC_NORM_BITS) ? 0u : bitlen32(m) - OISMC_NORM_BITS;
        uint32_t b0 = round_shift_u(a0, n); /* <= 2^14 */
        uint32_t b1 = round_shift_u(a1, n);
        uint32_t r = oismc_isqrt32(b0 * b0 + b1 * b1); /* q <= 2^29 */
        uint32_t d = round_shift_u((uint32_t)cfg_p->delta_raw, n);
        uint32_t den;
        if (cfg_p->smoothing == OISMC_SMOOTHING_SATURATION) {
            den = r > d ? r : d;
        } else if (cfg_p->smoothing == OISMC_SMOOTHING_SIGN) {
            den = r;
        } else {
            den = r + d;
        }
        st_p->norm_shift = n;
        st_p->root = r;
        st_p->den = den;
        /* den >= 1 for relay and saturation by construction (delta_raw >= 1;
         * n > 0 implies r >= 2^13); 0 only for sign at s = 0, where phi = 0.
         * b_i <= r <= den, so the quotient is at most 2^14. */
        if (den == 0u) {
            st_p->phi[0] = 0;
            st_p->phi[1] = 0;
        } else {
            uint32_t q0 = (b0 << OISMC_PHI_FRAC_BITS) / den; /* unsigned: truncates */
            uint32_t q1 = (b1 << OISMC_PHI_FRAC_BITS) / den;
            st_p->phi[0] = (oismc_word)(st_p->s[0] < 0 ? -(int32_t)q0 : (int32_t)q0);
            st_p->phi[1] = (oismc_word)(st_p->s[1] < 0 ? -(int32_t)q1 : (int32_t)q1);
        }
    }

    /* 5. switching torque u_s = -(eta M) phi - (k M) s */
    for (i = 0u; i < 2u; i++) {
        st_p->u_s[i] = narrow(mul(cfg_p->us_phi[i][0], st_p->phi[0]) + mul(cfg_p->us_phi[i][1], st_p->phi[1])
                                  + mul(cfg_p->us_s[i][0], st_p->s[0]) + mul(cfg_p->us_s[i][1], st_p->s[1]),
                              OISMC_SHIFT_US, st_p, OISMC_FLAG_US(i));
    }

    /* 6. torque = u_e + u_s in wire units, clamped to the torque limit */
    for (i = 0u; i < 2u; i++) {
        oismc_acc v = (mul(cfg_p->t_ue[i], st_p->u_e[i]) + mul(cfg_p->t_us[i], st_p->u_s[i])
                       + ((oismc_acc)1 << (OISMC_SHIFT_T - 1)))
                      >> OISMC_SHIFT_T;
        if (v > cfg_p->torque_limit_raw) {
            v = cfg_p->torque_limit_raw;
            saturated(st_p, OISMC_FLAG_TORQUE_LIMIT(i));
        } else if (v < -cfg_p->torque_limit_raw) {
            v = -cfg_p->torque_limit_raw;
            saturated(st_p, OISMC_FLAG_TORQUE_LIMIT(i));
        }
        out_p->torque_raw[i] = (int16_t)v;
    }

    /* 7. prediction p = (G Phi) e + (G Gam) u_e of G e at the next sample */
    for (i = 0u; i < 2u; i++) {
        st_p->p[i] = narrow(dot6(cfg_p->p_e[i], st_p->e) + mul(cfg_p->p_ue[i][0], st_p->u_e[0])
                                + mul(cfg_p->p_ue[i][1], st_p->u_e[1]),
                            OISMC_SHIFT_P, st_p, OISMC_FLAG_P(i));
    }
    st_p->primed = 1u;

    out_p->s_raw[0] = (int32_t)st_p->s[0];
    out_p->s_raw[1] = (int32_t)st_p->s[1];
    out_p->saturation_count = st_p->saturation_count;
    out_p->saturation_flags = (uint16_t)st_p->saturation_flags;
}
