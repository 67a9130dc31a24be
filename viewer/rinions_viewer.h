/*
 * rinions_viewer.h - the Rinions reader for viewer code (Second Life / OpenSim viewers).
 * Plain C99 that also compiles as C++17; no Python, no heap use after rv_source_open.
 *
 * What it does (spec sections 1.7 and 2, with the bugs of 9.1 fixed):
 *   A keyframe motion whose asset UUID is in the AnimationIndex takes, per frame, the
 *   rotation (and the position, for joints the animation moves) of the 19 joints the
 *   patched viewer knows from shared memory instead of its keyframe curves.  Wherever
 *   shared memory has no usable value - joint not one of the 19, segment missing, record
 *   never written or cleared (flags 0, all-zero quaternion), non-finite numbers, the UUID
 *   not in the index, a writer that died without clearing the index (stale), no
 *   consistent frame read yet - the answer is "keep the keyframe value", never identity
 *   or zero.  Scale always keeps the keyframe value (the original returned 0,0,0).
 *
 * Render-loop rules: rv_update never allocates, never blocks, never waits on a lock; the
 * writer's seqlock (bytes 4..7 of the channel's mPelvis record, docs/compatibility.md) is
 * read with at most RV_READ_ATTEMPTS tries, and a busy read keeps the previous frame's
 * values.  Missing or replaced segments are looked for at most every RV_REFRESH_SECONDS.
 *
 * Not thread-safe: use one rv_source and its motions from one thread (the viewer's main
 * thread, where LLCharacter updates its motions).
 *
 * The layout constants (record sizes, offsets, flag bits) come from the C core's header
 * shm_joint.h, the one place they live in C.  Only the header is needed, not shm_joint.c.
 */
#ifndef RINIONS_VIEWER_H
#define RINIONS_VIEWER_H

#include <stdint.h>

#include "shm_joint.h"

#ifdef __cplusplus
extern "C" {
#endif

#define RV_JOINT_COUNT 19          /* the joints the patched viewer drives (spec 1.7) */
#define RV_NO_JOINT (-1)           /* rv_joint_slot: not one of them: keep the keyframes */
#define RV_READ_ATTEMPTS 4         /* seqlock tries per frame before "busy" */
#define RV_SPIN_LIMIT 64           /* pause instructions per try while the writer is mid-frame */
#define RV_REFRESH_SECONDS 0.5     /* how often missing / replaced segments are looked for */
#define RV_DEFAULT_STALE_SECONDS 1.5 /* seqlock counter frozen this long: writer is gone */

/* rv_motion.state after rv_update */
#define RV_STATE_OFF 0     /* UUID not in the index (or no index): keyframes */
#define RV_STATE_LIVE 1    /* values of this frame */
#define RV_STATE_BUSY 2    /* writer mid-frame: the previous frame's values are kept */
#define RV_STATE_STALE 3   /* writer stopped moving its seqlock counter: keyframes */

typedef struct rv_source rv_source; /* the process's read-only mappings (opaque) */

/* Per keyframe motion: embed it by value in the motion object (no heap). */
typedef struct rv_motion {
    char uuid[RJ_UUID_LENGTH + 1]; /* lower case; empty: never matches */
    int channel;                   /* channel found by the last rv_update, -1 none */
    int state;                     /* RV_STATE_* */
    uint32_t rotation_ok;          /* bit s: rotation[s] is usable (slot s of rv_joint_slot) */
    uint32_t position_ok;          /* bit s: position[s] is usable */
    uint32_t frames_busy;          /* counters for diagnostics (monotonic) */
    uint32_t frames_live;
    double rotation[RV_JOINT_COUNT][4]; /* x y z w, SL frame, exactly as written */
    double position[RV_JOINT_COUNT][3]; /* metres, SL frame, joint position offset */
} rv_motion;

/* Open the source.  prefix NULL: $RINIONS_SHM_PREFIX or "" (the names a viewer opens).
 * Succeeds with nothing mapped when Rinions is not running; segments appear later by
 * themselves.  Returns RJ_OK, RJ_EINVAL (bad prefix) or RJ_ESYS (out of memory). */
int rv_source_open(rv_source **out, const char *prefix);
void rv_source_close(rv_source *source);
/* Seconds the seqlock counter may stay unchanged before its writer counts as gone
 * (default RV_DEFAULT_STALE_SECONDS; a value <= 0 turns the detection off). */
void rv_source_set_stale_seconds(rv_source *source, double seconds);
/* Number of segments mapped now (0..20: 19 joints + the index), for diagnostics. */
int rv_source_mapped(const rv_source *source);

/* Slot 0..18 of one of the 19 joint names ("mPelvis" ...), RV_NO_JOINT otherwise.
 * Look it up once per joint when the animation is loaded, not per frame. */
int rv_joint_slot(const char *joint_name);
/* Name and SHM joint number (segment) of a slot; NULL / -1 outside 0..18. */
const char *rv_slot_name(int slot);
int rv_slot_segment(int slot);

/* Set up a motion for its animation asset UUID (36 characters, any case).
 * Returns RJ_OK or RJ_EUUID (the motion then never matches). */
int rv_motion_init(rv_motion *motion, const char *uuid);
/* Once per frame, before the per-joint updates: find the UUID in the index, check the
 * writer is alive, copy one consistent frame.  now: a monotonic clock in seconds (the
 * viewer's frame time).  Returns motion->state. */
int rv_update(rv_source *source, rv_motion *motion, double now);
/* 1 and out[4] = x y z w when slot's rotation comes from shared memory; 0: keep keyframe. */
int rv_rotation(const rv_motion *motion, int slot, double out[4]);
/* 1 and out[3] when slot's position comes from shared memory; 0: keep keyframe. */
int rv_position(const rv_motion *motion, int slot, double out[3]);
/* Always 0: scale keeps the keyframe value (the original's (0,0,0) stub is a bug, 9.1.9). */
int rv_scale(const rv_motion *motion, int slot, double out[3]);

#ifdef __cplusplus
}
#endif
#endif /* RINIONS_VIEWER_H */
