/* libFuzzer harness of the firmware core: frame checks (proto.c), E2E, set assembly, mode machine, controller.
 *
 * The input is a little program of CAN events fed to fw_on_frame / fw_on_tick
 * of the REAL core with the REAL controller (oismc.c + the committed
 * constants), so UBSan also sees the fixed-point arithmetic on every input the
 * fuzzer finds. Format (firmware/fuzz/README.md):
 *
 *   byte 0          options: bit 0 = clock from CAN (fw_set_clock FW_CLOCK_CAN)
 *   then records, until the input ends (a truncated record is ignored):
 *   0x00..0x3F  raw frame:      id = FUZZ_IDS[op & 15]; 1 byte (dlc in bits 0-3, 9..15 = 8;
 *                               bit 4 extended, bit 5 remote); 8 data bytes
 *   0x40..0x7F  protected:      id = FUZZ_IDS[op & 15], dlc 8; 8 data bytes whose byte 0 is
 *                               replaced by the E2E CRC of the id's data ID (counter as given)
 *   0x80..0xBF  in sequence:    as protected, with the counter set to the successor of the
 *                               receiver's reference (so the fuzzer reaches complete sets, RUN,
 *                               controller steps, faults)
 *   0xC0..0xCF  fw_on_tick      0xD0 fw_on_clock_lost      0xD1 fw_on_tx_failed      else no-op
 *
 * The oracle (any violation is __builtin_trap(), which libFuzzer reports):
 *   - each frame's verdict equals an independent re-derivation of docs/protocol.md's rules
 *     (bitwise CRC-8H2F, own little-endian decoding, own counter reference): accepted <=> the
 *     CRC is right, the counter 1..MaxDeltaCounter ahead (or the first), every value in range;
 *     a rejection is counted in exactly the class the rules name;
 *   - every emitted frame is a standard 8-byte firmware frame with a correct E2E CRC and
 *     counter, its message's counter advancing by exactly one;
 *   - torque never exceeds the design's limit, and is zero unless the firmware is in RUN;
 *   - FwStatus is consistent (a fault code iff FAULT), the core's mode likewise.
 *
 * Built with -DFUZZ_REPLAY it is instead a program that reads inputs from files and
 * prints a trace ("V verdict" per frame, "O id data" per emitted frame), which
 * tests/test_fuzz.py compares with the Python model (twmr.fwmodel) on the corpus.
 */
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fw.h"
#include "twmr.h"
#include "twmr_e2e.h"

#define FUZZ_CHECK(cond)                                                                            \
    do {                                                                                            \
        if (!(cond)) {                                                                              \
            fprintf(stderr, "fuzz oracle violated: %s (%s:%d)\n", #cond, __FILE__, __LINE__);       \
            __builtin_trap();                                                                       \
        }                                                                                           \
    } while (0)

static const uint32_t FUZZ_IDS[16] = {0x100u, 0x101u, 0x102u, 0x103u, 0x104u, 0x105u, 0x106u, 0x107u,
                                      0x108u, 0x109u, 0x10Fu, 0x000u, 0x7FFu, 0x102u, 0x103u, 0x104u};

/* ---------------------------------------------------------------- independent oracle */
/* Bit by bit, MSB first, CRC-8H2F (TWMR_E2E_CRC8_POLY): no table shared with proto.c. */
static uint8_t oracle_crc8(uint16_t data_id, const uint8_t *d)
{
    uint8_t buf[9];
    uint8_t reg = 0u;
    unsigned i, b;
    buf[0] = (uint8_t)(data_id & 0xFFu);
    buf[1] = (uint8_t)(data_id >> 8);
    memcpy(&buf[2], &d[1], 7u);
    for (i = 0u; i < 9u; i++) {
        reg = (uint8_t)(reg ^ buf[i]);
        for (b = 0u; b < 8u; b++) {
            reg = (uint8_t)((reg & 0x80u) != 0u ? (uint8_t)(reg << 1) ^ TWMR_E2E_CRC8_POLY : (uint8_t)(reg << 1));
        }
    }
    return reg;
}

static int32_t le_s32(const uint8_t *p)
{
    uint32_t u = (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
    return (int32_t)u; /* two's complement (GCC/Clang define the conversion) */
}

static int16_t le_s16(const uint8_t *p)
{
    return (int16_t)(uint16_t)((uint16_t)p[0] | (uint16_t)((uint16_t)p[1] << 8));
}

/* Data ID of every message in the robot's block (0 = none). */
static uint16_t data_id_of(uint32_t id)
{
    if (id >= 0x100u && id <= 0x109u) {
        return (uint16_t)(0x5400u + (id - 0x100u));
    }
    return 0u;
}

typedef struct {
    bool seen[5];
    uint8_t last[5];
    bool clock_seen;
    uint32_t clock_tick;
    bool tx_seen[5];
    uint8_t tx_last[5];
} oracle_state;

/* The index of a consumed message (the order of proto_rx_t), or -1. */
static int consumed_index(uint32_t id, bool clock_can)
{
    switch (id) {
    case 0x100u:
        return 0;
    case 0x102u:
        return 1;
    case 0x103u:
        return 2;
    case 0x104u:
        return 3;
    case 0x108u:
        return clock_can ? 4 : -1;
    default:
        return -1;
    }
}

/* The verdict the rules of docs/protocol.md give: a proto_reject_t, or -1 for accepted. */
static int oracle_verdict(oracle_state *o, const can_frame_t *f, bool clock_can)
{
    int rx = (f->flags & (CAN_FRAME_FLAG_EXT | CAN_FRAME_FLAG_RTR)) != 0u ? -1 : consumed_index(f->id, clock_can);
    uint8_t counter;
    const uint8_t *d = f->data;
    if (rx < 0) {
        return PROTO_REJ_WRONG_ID;
    }
    if (f->dlc != 8u) {
        return PROTO_REJ_WRONG_DLC;
    }
    counter = (uint8_t)(d[1] & 0x0Fu);
    if (counter == 15u || d[0] != oracle_crc8(data_id_of(f->id), d)) {
        return PROTO_REJ_BAD_CRC;
    }
    if (o->seen[rx]) {
        if (counter == o->last[rx]) {
            return PROTO_REJ_REPEATED_COUNTER;
        }
        if ((uint8_t)((counter + 15u - o->last[rx]) % 15u) > TWMR_E2E_MAX_DELTA_COUNTER) {
            o->last[rx] = counter;
            return PROTO_REJ_SKIPPED_COUNTER;
        }
    }
    o->seen[rx] = true;
    o->last[rx] = counter;
    switch (rx) {
    case 0:
        if ((d[1] >> 4) > 4u || le_s32(&d[2]) == INT32_MIN || le_s16(&d[6]) == INT16_MIN) {
            return PROTO_REJ_OUT_OF_RANGE;
        }
        return -1;
    case 1:
        if (le_s16(&d[2]) == INT16_MIN || le_s16(&d[4]) == INT16_MIN || le_s16(&d[6]) == INT16_MIN) {
            return PROTO_REJ_OUT_OF_RANGE;
        }
        return -1;
    case 2:
    case 3:
        if (le_s32(&d[2]) == INT32_MIN || le_s16(&d[6]) == INT16_MIN) {
            return PROTO_REJ_OUT_OF_RANGE;
        }
        return -1;
    default: {
        uint32_t tick = (uint32_t)le_s32(&d[2]);
        uint32_t advance = tick - o->clock_tick;
        if (!o->clock_seen) {
            o->clock_seen = true;
            o->clock_tick = tick;
            return -1;
        }
        if (advance == 0u || advance > PROTO_CLOCK_MAX_ADVANCE) {
            return PROTO_REJ_OUT_OF_RANGE;
        }
        o->clock_tick = tick;
        return -1;
    }
    }
}

static int tx_index(uint32_t id)
{
    switch (id) {
    case 0x101u:
        return 0;
    case 0x105u:
        return 1;
    case 0x106u:
        return 2;
    case 0x107u:
        return 3;
    case 0x109u:
        return 4;
    default:
        return -1;
    }
}

static void oracle_outputs(oracle_state *o, const fw_state *fw_p, const fw_out_frames *out_p, FILE *trace)
{
    unsigned i;
    FUZZ_CHECK(out_p->count <= FW_MAX_OUT_FRAMES);
    for (i = 0u; i < out_p->count; i++) {
        const can_frame_t *f = &out_p->frame[i];
        int tx = tx_index(f->id);
        uint8_t counter = (uint8_t)(f->data[1] & 0x0Fu);
        FUZZ_CHECK(tx >= 0 && f->flags == 0u && f->dlc == 8u);
        FUZZ_CHECK(counter != 15u && f->data[0] == oracle_crc8(data_id_of(f->id), f->data));
        FUZZ_CHECK(!o->tx_seen[tx] ? counter == 0u : counter == (uint8_t)((o->tx_last[tx] + 1u) % 15u));
        o->tx_seen[tx] = true;
        o->tx_last[tx] = counter;
        if (f->id == 0x101u) {
            int16_t tl = le_s16(&f->data[2]);
            int16_t tr = le_s16(&f->data[4]);
            int32_t lim = (int32_t)fw_p->cfg_p->torque_limit_raw;
            FUZZ_CHECK((int32_t)tl <= lim && (int32_t)tl >= -lim && (int32_t)tr <= lim && (int32_t)tr >= -lim);
            FUZZ_CHECK((tl == 0 && tr == 0) || fw_p->mode.mode == FW_MODE_RUN);
            FUZZ_CHECK((f->data[1] >> 4) != 15u || (tl == 0 && tr == 0)); /* unsolicited: always zero */
        } else if (f->id == 0x105u) {
            uint8_t mode = (uint8_t)(f->data[1] >> 4);
            FUZZ_CHECK(mode <= 2u);
            FUZZ_CHECK((mode == 2u) == (f->data[2] != 0u));
        } else if (f->id == 0x109u) {
            uint32_t hash = (uint32_t)le_s32(&f->data[3]);
            FUZZ_CHECK(f->data[2] == TWMR_PROTOCOL_VERSION && hash == fw_p->cfg_p->design_tag && f->data[7] == 0u);
        }
        if (trace != NULL) {
            unsigned j;
            fprintf(trace, "O %03X ", (unsigned)f->id);
            for (j = 0u; j < 8u; j++) {
                fprintf(trace, "%02X", f->data[j]);
            }
            fputc('\n', trace);
        }
    }
    FUZZ_CHECK((fw_p->mode.mode == FW_MODE_FAULT) == (fw_p->mode.fault != FW_FAULT_NONE));
}

/* ------------------------------------------------------------------------ the run */
static const char *const VERDICT_NAMES[PROTO_REJ_CLASSES] = {"wrong_id",         "wrong_dlc",
                                                              "bad_crc",          "repeated_counter",
                                                              "skipped_counter",  "out_of_range"};

static void fuzz_run(const uint8_t *data, size_t size, FILE *trace)
{
    static fw_state fw; /* static: reset by fw_init; keeps the 1 KiB state off the fuzzer's stack */
    static oracle_state o;
    fw_out_frames out;
    size_t pos = 1u;
    bool clock_can;
    if (size < 1u) {
        return;
    }
    clock_can = (data[0] & 0x01u) != 0u;
    fw_init(&fw, &OISMC_CONFIG);
    memset(&o, 0, sizeof(o));
    if (clock_can) {
        fw_set_clock(&fw, FW_CLOCK_CAN);
    }
    while (pos < size) {
        uint8_t op = data[pos++];
        if (op < 0xC0u) {
            can_frame_t f;
            uint32_t before[PROTO_REJ_CLASSES];
            uint32_t steps_before = fw.steps_done;
            int expected, got = -1;
            unsigned i;
            memset(&f, 0, sizeof(f));
            f.id = FUZZ_IDS[op & 0x0Fu];
            if (op < 0x40u) {
                uint8_t fl;
                if (pos + 9u > size) {
                    break;
                }
                fl = data[pos++];
                f.dlc = (uint8_t)((fl & 0x0Fu) > 8u ? 8u : (fl & 0x0Fu));
                f.flags = (uint8_t)(((fl & 0x10u) != 0u ? CAN_FRAME_FLAG_EXT : 0u) |
                                    ((fl & 0x20u) != 0u ? CAN_FRAME_FLAG_RTR : 0u));
                memcpy(f.data, &data[pos], 8u);
                pos += 8u;
            } else {
                uint16_t did = data_id_of(f.id);
                if (pos + 8u > size) {
                    break;
                }
                f.dlc = 8u;
                memcpy(f.data, &data[pos], 8u);
                pos += 8u;
                if (op >= 0x80u) {
                    int rx = consumed_index(f.id, clock_can);
                    uint8_t next = 0u;
                    if (rx >= 0 && o.seen[rx]) {
                        next = (uint8_t)((o.last[rx] + 1u) % 15u);
                    }
                    f.data[1] = (uint8_t)((f.data[1] & 0xF0u) | next);
                }
                if (did != 0u) {
                    f.data[0] = oracle_crc8(did, f.data);
                }
            }
            memcpy(before, fw.proto.rejects, sizeof(before));
            expected = oracle_verdict(&o, &f, clock_can);
            fw_on_frame(&fw, &f, &out);
            for (i = 0u; i < (unsigned)PROTO_REJ_CLASSES; i++) {
                uint32_t delta = fw.proto.rejects[i] - before[i];
                FUZZ_CHECK(delta <= 1u);
                if (delta == 1u) {
                    FUZZ_CHECK(got < 0); /* exactly one class */
                    got = (int)i;
                }
            }
            FUZZ_CHECK(got == expected);
            FUZZ_CHECK(fw.steps_done - steps_before <= 1u);
            FUZZ_CHECK(got < 0 || out.count == 0u); /* a rejected frame changes nothing else */
            if (trace != NULL) {
                fprintf(trace, "V %s\n", got < 0 ? "ok" : VERDICT_NAMES[got]);
            }
        } else if (op < 0xD0u) {
            fw_on_tick(&fw, &out);
            if (trace != NULL) {
                fputs("T\n", trace);
            }
        } else if (op == 0xD0u) {
            fw_on_clock_lost(&fw, &out);
            if (trace != NULL) {
                fputs("L\n", trace);
            }
        } else if (op == 0xD1u) {
            fw_on_tx_failed(&fw, &out);
            if (trace != NULL) {
                fputs("X\n", trace);
            }
        } else {
            continue;
        }
        oracle_outputs(&o, &fw, &out, trace);
    }
}

#ifdef FUZZ_REPLAY
/* Replay inputs (files) and print the trace; exit 0 unless a file cannot be read. */
int main(int argc, char **argv)
{
    int i;
    static uint8_t buf[1u << 20];
    for (i = 1; i < argc; i++) {
        FILE *f = fopen(argv[i], "rb");
        size_t n;
        if (f == NULL) {
            perror(argv[i]);
            return 2;
        }
        n = fread(buf, 1u, sizeof(buf), f);
        fclose(f);
        printf("# %s\n", argv[i]);
        fuzz_run(buf, n, stdout);
    }
    return 0;
}
#else
int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    fuzz_run(data, size, NULL);
    return 0;
}
#endif
