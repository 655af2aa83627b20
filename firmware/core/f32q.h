/* IEEE-754 binary32 <-> Q-format integers, exact integer code (no floating-point type anywhere).
 *
 * ODrive's CANSimple carries position (turns), velocity (turns/s) and torque
 * (N*m) as float32; the controller stays integer-only. These functions work on
 * the uint32 bit pattern. The bit-exact Python mirror is host/twmr/f32q.py;
 * tests/test_f32q.py checks both, bit for bit, against each other, against
 * exact rational oracles and against numpy's float32, under UBSan + ASan.
 *
 * Scales are generated constants (twmr codegen, bus_config.h): a value x is
 * mapped to x * K * 2^-k with K a uint32 (the real scale rounded to 32
 * significant bits, K >= 2^31 unless the scale is tiny) and k a shift.
 *
 * Decode (float32 -> integer):
 *   result = round(|x| * K * 2^-k), ties away from zero, then the sign of x;
 *   rejected (nothing written, a status returned for the caller to count):
 *   NaN, +-inf, denormals (exponent field 0, mantissa != 0: never sent by a
 *   healthy ODrive, whose estimates are normal or exactly 0), and results
 *   whose magnitude exceeds `limit` (the Q type's +-max, e.g. 32767).
 *   +0 and -0 decode to 0.
 * Encode (integer -> float32):
 *   x = v * K * 2^-k computed exactly as a 64-bit product, then rounded once
 *   to the nearest binary32, ties to even (IEEE-754's default rounding, what
 *   numpy.float32() of the exact value gives). 0 encodes as +0.
 *   Preconditions (the generator guarantees them): |v * K| < 2^63, and the
 *   result is a normal float32 or 0 (K >= 1 and 0 <= k <= 126 suffice).
 */
#ifndef F32Q_H
#define F32Q_H

#include <stdint.h>

#if defined(__GNUC__)
#define F32Q_INLINE static inline __attribute__((always_inline))
#else
#define F32Q_INLINE static inline
#endif

typedef enum {
    F32Q_OK = 0,
    F32Q_NAN = 1,
    F32Q_INF = 2,
    F32Q_DENORMAL = 3,
    F32Q_RANGE = 4
} f32q_status;

/* A scale x -> x * k_mul * 2^-k_shift. */
typedef struct {
    uint32_t k_mul;
    int32_t k_shift;
} f32q_scale;

/* Rejections per class since boot (uint32, wrap). */
typedef struct {
    uint32_t nan, inf, denormal, range;
} f32q_rejects;

#define F32Q_SIGN_BIT 0x80000000u
#define F32Q_EXP_MASK 0x7F800000u
#define F32Q_FRAC_MASK 0x007FFFFFu
#define F32Q_HIDDEN_BIT 0x00800000u
/* Biased exponent 150 = 127 + 23: value = mantissa * 2^(e - 150). */
#define F32Q_EXP_BIAS_MANT 150

/* Count a status in its class (F32Q_OK counts nothing). */
F32Q_INLINE void f32q_count(f32q_rejects *r_p, f32q_status s) {
    switch (s) {
    case F32Q_NAN: r_p->nan++; break;
    case F32Q_INF: r_p->inf++; break;
    case F32Q_DENORMAL: r_p->denormal++; break;
    case F32Q_RANGE: r_p->range++; break;
    case F32Q_OK: default: break;
    }
}

/* Decode float32 `bits` through `sc` into *out_p (|*out_p| <= limit, limit <= INT32_MAX). */
F32Q_INLINE f32q_status f32q_decode(uint32_t bits, f32q_scale sc, uint32_t limit, int32_t *out_p) {
    uint32_t e = (bits & F32Q_EXP_MASK) >> 23;
    uint32_t f = bits & F32Q_FRAC_MASK;
    uint64_t p;
    uint64_t mag;
    int32_t s;
    if (e == 0xFFu) {
        return f != 0u ? F32Q_NAN : F32Q_INF;
    }
    if (e == 0u) {
        if (f != 0u) {
            return F32Q_DENORMAL;
        }
        *out_p = 0;
        return F32Q_OK;
    }
    p = (uint64_t)(f | F32Q_HIDDEN_BIT) * (uint64_t)sc.k_mul; /* < 2^56 */
    /* |x| * K * 2^-k = p * 2^(e - 150 - k): shift right by s. */
    s = (int32_t)F32Q_EXP_BIAS_MANT + sc.k_shift - (int32_t)e;
    if (s <= 0) {
        /* a left shift: p >= 2^23 (K >= 1), so any s <= -9 already exceeds 2^31 */
        if (s < -8 || p > ((uint64_t)limit >> (uint32_t)(-s))) {
            return F32Q_RANGE;
        }
        mag = p << (uint32_t)(-s);
    } else if (s >= 58) {
        mag = 0u; /* p < 2^56: p * 2^-58 < 1/4 */
    } else {
        mag = (p + ((uint64_t)1 << (uint32_t)(s - 1))) >> (uint32_t)s; /* ties away from zero */
    }
    if (mag > (uint64_t)limit) {
        return F32Q_RANGE;
    }
    *out_p = (bits & F32Q_SIGN_BIT) != 0u ? -(int32_t)mag : (int32_t)mag;
    return F32Q_OK;
}

/* Number of significant bits of a nonzero uint64. */
F32Q_INLINE uint32_t f32q_bitlen64(uint64_t a) {
    uint32_t n = 0u;
    while (a != 0u) {
        a >>= 1;
        n++;
    }
    return n;
}

/* Encode v * K * 2^-k as float32 bits, round to nearest, ties to even. */
F32Q_INLINE uint32_t f32q_encode(int32_t v, f32q_scale sc) {
    int64_t prod = (int64_t)v * (int64_t)sc.k_mul;
    uint32_t sign = prod < 0 ? F32Q_SIGN_BIT : 0u;
    uint64_t a = prod < 0 ? (uint64_t)0 - (uint64_t)prod : (uint64_t)prod;
    uint32_t len;
    uint64_t m;
    int32_t biased;
    if (a == 0u) {
        return 0u;
    }
    len = f32q_bitlen64(a);
    if (len <= 24u) {
        m = a << (24u - len);
    } else {
        uint32_t sh = len - 24u;
        uint64_t rem = a & (((uint64_t)1 << sh) - 1u);
        uint64_t half = (uint64_t)1 << (sh - 1u);
        m = a >> sh;
        if (rem > half || (rem == half && (m & 1u) != 0u)) {
            m++;
            if (m == ((uint64_t)1 << 24)) { /* rounded up to the next power of two */
                m >>= 1;
                len++;
            }
        }
    }
    /* value = m * 2^(len - 24 - k) = 1.f * 2^(len - 1 - k) */
    biased = (int32_t)len - 1 - sc.k_shift + 127;
    return sign | ((uint32_t)biased << 23) | ((uint32_t)m & F32Q_FRAC_MASK);
}

/* The sign flip of a float32 (exact; maps a direction of -1 onto the wire value). */
F32Q_INLINE uint32_t f32q_negate(uint32_t bits) { return bits ^ F32Q_SIGN_BIT; }

#endif /* F32Q_H */
