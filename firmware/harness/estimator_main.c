/* Host harness for tests/test_estimator.py: runs est_step on binary records from stdin.
 *
 *   stdin:  the est_config as 12 int32 words (twmr.estimator.C_FIELDS order; design_tag as its bits; the
 *           shifts are compiled in from estimator_config.h, so a design's header must be on -I),
 *           then records of 16 int32: gyro_x, gyro_y, gyro_z, acc_x, acc_y, acc_z, speed_left,
 *           speed_right, then the state before: theta, bias, bias_z, sum_prev, rate_prev (low word,
 *           high word), primed, saturation_count
 *   stdout: per record 12 int32: pitch_raw, pitch_rate_raw, yaw_rate_raw, then the state after:
 *           theta, bias, bias_z, sum_prev, rate_prev (low, high), primed, saturation_count, saturation_flags
 *   `estimator_main generated` ignores the stdin config and uses the generated EST_CONFIG, and first
 *   writes its 12 words and the 8 EST_S_* shifts (so the test can compare them with the Python quantiser).
 * Only the harness uses stdio. */
#include <stdint.h>
#include <stdio.h>
#include <string.h>

#include "estimator.h"

#define CFG_WORDS 12
#define IN_WORDS 16
#define OUT_WORDS 12

static int16_t i16(int32_t v) { return (int16_t)v; } /* the driver sends int16 values */
static uint8_t u8(int32_t v) { return (uint8_t)v; }
static const int32_t SHIFTS[8] = {EST_S_DT, EST_S_ACC, EST_S_K1, EST_S_K2, EST_S_RATE, EST_S_YAW, EST_S_YE, EST_S_KZ};

static void to_words(const est_config *c, int32_t *w)
{
    w[0] = c->c_dt; w[1] = c->c_dv; w[2] = c->c_dr; w[3] = c->c_ax; w[4] = c->k1; w[5] = c->k2;
    w[6] = c->c_rate; w[7] = c->c_yaw; w[8] = c->c_ye; w[9] = c->kz; w[10] = c->bias_max;
    memcpy(&w[11], &c->design_tag, sizeof w[11]);
}

static void from_words(const int32_t *w, est_config *c)
{
    c->c_dt = w[0]; c->c_dv = w[1]; c->c_dr = w[2]; c->c_ax = w[3]; c->k1 = w[4]; c->k2 = w[5];
    c->c_rate = w[6]; c->c_yaw = w[7]; c->c_ye = w[8]; c->kz = w[9]; c->bias_max = w[10];
    memcpy(&c->design_tag, &w[11], sizeof c->design_tag);
}

int main(int argc, char **argv)
{
    int32_t cw[CFG_WORDS];
    int32_t in[IN_WORDS];
    int32_t out[OUT_WORDS];
    est_config cfg;
    int generated = argc > 1 && strcmp(argv[1], "generated") == 0;
    if (generated) {
        cfg = EST_CONFIG;
        to_words(&cfg, cw);
        if (fwrite(cw, sizeof cw, 1, stdout) != 1 || fwrite(SHIFTS, sizeof SHIFTS, 1, stdout) != 1) {
            return 1;
        }
    } else {
        if (fread(cw, sizeof cw, 1, stdin) != 1) {
            fprintf(stderr, "estimator_main: no config on stdin\n");
            return 2;
        }
        from_words(cw, &cfg);
    }
    while (fread(in, sizeof in, 1, stdin) == 1) {
        est_imu imu;
        est_state st;
        est_output o;
        uint64_t lo, hi;
        imu.gyro_x = i16(in[0]); imu.gyro_y = i16(in[1]); imu.gyro_z = i16(in[2]);
        imu.acc_x = i16(in[3]); imu.acc_y = i16(in[4]); imu.acc_z = i16(in[5]);
        memset(&st, 0x5A, sizeof st); /* a missed assignment would show */
        st.theta = in[8]; st.bias = in[9]; st.bias_z = in[10]; st.sum_prev = in[11];
        lo = (uint32_t)in[12];
        hi = (uint32_t)in[13];
        st.rate_prev = (int64_t)(lo | (hi << 32));
        st.primed = u8(in[14]);
        memcpy(&st.saturation_count, &in[15], sizeof st.saturation_count);
        memset(&o, 0x5A, sizeof o);
        est_step(&cfg, &st, &imu, i16(in[6]), i16(in[7]), &o);
        out[0] = o.pitch_raw; out[1] = o.pitch_rate_raw; out[2] = o.yaw_rate_raw;
        out[3] = st.theta; out[4] = st.bias; out[5] = st.bias_z; out[6] = st.sum_prev;
        lo = (uint64_t)st.rate_prev & 0xFFFFFFFFu;
        hi = (uint64_t)st.rate_prev >> 32;
        out[7] = (int32_t)(uint32_t)lo;
        out[8] = (int32_t)(uint32_t)hi;
        out[9] = st.primed;
        memcpy(&out[10], &st.saturation_count, sizeof out[10]);
        memcpy(&out[11], &st.saturation_flags, sizeof out[11]);
        if (fwrite(out, sizeof out, 1, stdout) != 1) {
            return 1;
        }
    }
    return 0;
}
