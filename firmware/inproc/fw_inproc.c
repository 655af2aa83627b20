/* The firmware core as a shared library, driven in-process by the host (host/twmr/inproc.py, ctypes).
 *
 * No port: the caller is the port. It owns the state buffer (fw_inproc_state_size() bytes, no heap
 * here), hands every frame to fw_inproc_on_frame() and gets back the frames the core sends, as the
 * Linux port would put them on the bus. The same core sources as every port (proto.c, mode.c, fw.c,
 * oismc.c + the generated C); built by `make -C firmware/inproc` into build/inproc/.
 *
 * Frames out: up to FW_MAX_OUT_FRAMES, written as ids[i] and data[8 i .. 8 i + 7] (ids[i] bits 28-31:
 * 0 for DLC 8, else 1 + the DLC; the core sends standard IDs only); the return value
 * is their count; fw_inproc_on_frame adds 16 x (1 + the rejection class) when the frame was rejected.
 */
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#include "fw.h"

size_t fw_inproc_state_size(void);
unsigned fw_inproc_max_out(void);
void fw_inproc_start(void *st_p, int clock_can);
unsigned fw_inproc_boot(void *st_p, uint32_t *ids_p, uint8_t *data_p);
unsigned fw_inproc_on_frame(void *st_p, uint32_t id, uint8_t flags, uint8_t dlc, const uint8_t *in_p,
                            uint32_t *ids_p, uint8_t *data_p);
unsigned fw_inproc_on_tick(void *st_p, uint32_t *ids_p, uint8_t *data_p);
unsigned fw_inproc_on_clock_lost(void *st_p, uint32_t *ids_p, uint8_t *data_p);
void fw_inproc_summary(const void *st_p, uint32_t *rejects_p, uint32_t *counts_p);
#if BUS_PROFILE == BUS_PROFILE_ODRIVE
void fw_inproc_f32_rejects(const void *st_p, uint32_t *counts_p);
#endif

size_t fw_inproc_state_size(void)
{
    return sizeof(fw_state);
}

unsigned fw_inproc_max_out(void)
{
    return FW_MAX_OUT_FRAMES;
}

static unsigned fw_inproc_copy(const fw_out_frames *out_p, uint32_t *ids_p, uint8_t *data_p)
{
    unsigned i;
    for (i = 0u; i < out_p->count; i++) {
        /* A DLC other than 8 (the ODrive profile's Clear_Errors) as 1 + DLC in bits 28-31. */
        uint32_t dlc_tag = out_p->frame[i].dlc == CAN_FRAME_DATA_MAX ? 0u : (uint32_t)out_p->frame[i].dlc + 1u;
        ids_p[i] = out_p->frame[i].id | (dlc_tag << 28);
        memcpy(&data_p[8u * i], out_p->frame[i].data, 8u);
    }
    return out_p->count;
}

void fw_inproc_start(void *st_p, int clock_can)
{
    fw_state *fw_p = (fw_state *)st_p;
    fw_init(fw_p, &OISMC_CONFIG);
    if (clock_can != 0) {
        fw_set_clock(fw_p, FW_CLOCK_CAN);
    }
}

unsigned fw_inproc_boot(void *st_p, uint32_t *ids_p, uint8_t *data_p)
{
    fw_out_frames out;
    fw_on_boot((fw_state *)st_p, &out);
    return fw_inproc_copy(&out, ids_p, data_p);
}

unsigned fw_inproc_on_frame(void *st_p, uint32_t id, uint8_t flags, uint8_t dlc, const uint8_t *in_p,
                            uint32_t *ids_p, uint8_t *data_p)
{
    can_frame_t f;
    fw_out_frames out;
    uint32_t before[PROTO_REJ_CLASSES];
    unsigned i, verdict = 0u;
    fw_state *fw_p = (fw_state *)st_p;
    f.id = id;
    f.flags = flags;
    f.dlc = dlc > CAN_FRAME_DATA_MAX ? (uint8_t)CAN_FRAME_DATA_MAX : dlc;
    memset(f.data, 0, sizeof(f.data));
    memcpy(f.data, in_p, f.dlc);
    memcpy(before, fw_p->proto.rejects, sizeof(before));
    fw_on_frame(fw_p, &f, &out);
    for (i = 0u; i < (unsigned)PROTO_REJ_CLASSES; i++) {
        if (fw_p->proto.rejects[i] != before[i]) {
            verdict = i + 1u;
        }
    }
    return fw_inproc_copy(&out, ids_p, data_p) | (verdict << 4);
}

unsigned fw_inproc_on_tick(void *st_p, uint32_t *ids_p, uint8_t *data_p)
{
    fw_out_frames out;
    fw_on_tick((fw_state *)st_p, &out);
    return fw_inproc_copy(&out, ids_p, data_p);
}

unsigned fw_inproc_on_clock_lost(void *st_p, uint32_t *ids_p, uint8_t *data_p)
{
    fw_out_frames out;
    fw_on_clock_lost((fw_state *)st_p, &out);
    return fw_inproc_copy(&out, ids_p, data_p);
}

/* The exit summary: rejects per class (proto_reject_t order), then counts_p = {steps_done, mode,
 * fault, lost_frames, incomplete_sets, controller_steps}. */
void fw_inproc_summary(const void *st_p, uint32_t *rejects_p, uint32_t *counts_p)
{
    const fw_state *fw_p = (const fw_state *)st_p;
    unsigned i;
    for (i = 0u; i < (unsigned)PROTO_REJ_CLASSES; i++) {
        rejects_p[i] = fw_p->proto.rejects[i];
    }
    counts_p[0] = fw_p->steps_done;
    counts_p[1] = (uint32_t)fw_p->mode.mode;
    counts_p[2] = (uint32_t)fw_p->mode.fault;
    counts_p[3] = fw_p->proto.lost_frames;
    counts_p[4] = fw_p->proto.incomplete_sets;
    counts_p[5] = fw_p->controller_steps;
}

#if BUS_PROFILE == BUS_PROFILE_ODRIVE
/* ODrive profile: the float32 values from the drives rejected, {nan, inf, denormal, range}. */
void fw_inproc_f32_rejects(const void *st_p, uint32_t *counts_p)
{
    const f32q_rejects *r_p = fw_f32_rejects((const fw_state *)st_p);
    counts_p[0] = r_p->nan;
    counts_p[1] = r_p->inf;
    counts_p[2] = r_p->denormal;
    counts_p[3] = r_p->range;
}
#endif
