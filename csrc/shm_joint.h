/*
 * shm_joint.h - the named per-joint shared memory read by patched Second Life / OpenSim
 * viewers (Rinions compatible).  Plain C99, no Python: usable from any C/C++ program.
 *
 * Layout (RINIONS_SPEC.md section 1, Appendix A):
 *   34 joint segments named "mPelvis" ... "Avatar" (rj_segment_name), each 22 channels of
 *   64-byte records  <u16 flags, u16 joint number, u16 0, u16 0, f64 px,py,pz, f64 qx,qy,qz,qw>
 *   at byte 64*channel, and the index segment "AnimationIndex": 22 records of 40 bytes
 *   (36 ASCII UUID characters + 4 unused) at byte 40*channel; empty when the first byte is 0.
 *   Channel 0 is local data, channels 1..21 network data (the viewer sees 0..20).
 *
 * Names: Windows CreateFileMappingA/OpenFileMappingA with exactly prefix+name (the viewer
 * opens the bare names: use an empty prefix); POSIX shm_open("/" prefix name).
 *
 * Extension (ignored by the viewer and every original reader): bytes 4..7 of the mPelvis
 * record of channel n hold a little-endian u32 seqlock counter for the whole of channel n,
 * odd while a frame is being written.  A reader copies the channel between two even, equal
 * counter values; after RJ_READ_RETRIES attempts it returns RJ_EBUSY instead of a torn
 * frame.  Bytes 4..7 of all other records stay 0.
 *
 * One writer per segment set (a process-wide lock enforces it); any number of readers.
 * Every function bounds-checks its arguments and returns a negative RJ_E* code on error.
 */
#ifndef RINIONS_SHM_JOINT_H
#define RINIONS_SHM_JOINT_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* ---- format constants (tests/test_formats.py checks them against rinions/formats.py) ---- */
#define RJ_JOINT_COUNT 34
#define RJ_SEGMENT_COUNT 35 /* 34 joint segments + the index segment */
#define RJ_INDEX_SEGMENT 34 /* segment number of "AnimationIndex" in this API */
#define RJ_CHANNEL_COUNT 22
#define RJ_VIEWER_CHANNEL_COUNT 21
#define RJ_LOCAL_CHANNEL 0
#define RJ_FIRST_NETWORK_CHANNEL 1
#define RJ_LAST_NETWORK_CHANNEL 21
#define RJ_RECORD_SIZE 64
#define RJ_INDEX_RECORD_SIZE 40
#define RJ_UUID_LENGTH 36
#define RJ_SEGMENT_SIZE 1408       /* RJ_RECORD_SIZE * RJ_CHANNEL_COUNT */
#define RJ_INDEX_SEGMENT_SIZE 880  /* RJ_INDEX_RECORD_SIZE * RJ_CHANNEL_COUNT */
#define RJ_REC_OFF_FLAGS 0
#define RJ_REC_OFF_NUMBER 2
#define RJ_REC_OFF_SEQ 4
#define RJ_REC_OFF_POSITION 8
#define RJ_REC_OFF_ROTATION 32

#define RJ_FLAG_POSITION 0x0001
#define RJ_FLAG_ROTATION 0x0002
#define RJ_FLAG_ANGLE 0x0004
#define RJ_FLAG_NAME 0x0010
#define RJ_FLAG_IPADDR 0x0040
#define RJ_FLAG_LAPTIME 0x0080
#define RJ_FLAG_TRACKING 0x0100
#define RJ_FLAG_PROFILE_UPPER 0x1000
#define RJ_FLAG_AVATAR_TRAILER 0x2000

#define RJ_MAX_PREFIX 64
#define RJ_READ_RETRIES 2000

/* ---- open flags ---- */
#define RJ_OPEN_READ 0x0    /* open existing segments read-only; missing ones are retried by rj_refresh */
#define RJ_OPEN_WRITE 0x1   /* create or open every segment read/write (takes the writer lock) */
#define RJ_OPEN_KEEP 0x2    /* POSIX: do not unlink our segments on rj_close */
#define RJ_OPEN_NOCLEAR 0x4 /* do not zero-fill the segments on open and close */

/* ---- error codes ---- */
#define RJ_OK 0
#define RJ_EINVAL (-1)    /* bad argument (NULL pointer, bad flags, prefix too long) */
#define RJ_EJOINT (-2)    /* joint number outside 0..33 */
#define RJ_ECHANNEL (-3)  /* channel outside 0..21 */
#define RJ_EUUID (-4)     /* UUID not exactly 36 printable ASCII characters */
#define RJ_ENOSPACE (-5)  /* the channel lies beyond a segment made smaller by someone else */
#define RJ_EBUSY (-6)     /* no consistent read within RJ_READ_RETRIES (a writer is mid-frame) */
#define RJ_EFULL (-7)     /* no free network channel in the index */
#define RJ_ESYS (-8)      /* an operating-system call failed (see rj_os_error) */
#define RJ_ENOTFOUND (-9) /* UUID not in the index */
#define RJ_EREADONLY (-10)/* write on a set opened for reading */
#define RJ_ENOSEGMENT (-11)/* the segment does not exist (reader) */
#define RJ_ELOCKED (-12)  /* another live writer owns this segment set */

/* One joint record exactly as it lies in shared memory (64 bytes, little-endian hosts). */
typedef struct rj_record {
    uint16_t flags;
    uint16_t number;
    uint32_t seq; /* our seqlock (mPelvis record only), 0 elsewhere */
    double position[3];
    double rotation[4]; /* x, y, z, w */
} rj_record;

typedef struct rj_set rj_set;

/* Segment name of joint 0..33, or "AnimationIndex" for RJ_INDEX_SEGMENT; NULL otherwise. */
const char *rj_segment_name(int segment);
/* A short English text for an RJ_* code. */
const char *rj_strerror(int code);

/* Open the whole set.  prefix may be NULL or "" (the viewer's names). */
int rj_open(rj_set **out, const char *prefix, int flags);
/* Zero-fill (writer, unless RJ_OPEN_NOCLEAR), unmap, and unlink POSIX segments this set
 * created (or adopted from a crashed writer) unless RJ_OPEN_KEEP. NULL is allowed. */
void rj_close(rj_set *set);
/* Reader: open segments that were missing and reopen ones whose writer has gone (unlinked).
 * Returns the number of segments now mapped. */
int rj_refresh(rj_set *set);
/* Mapped size in bytes of a segment (0..34), 0 when it is not mapped. */
size_t rj_segment_size(const rj_set *set, int segment);
/* Channels usable in every mapped joint segment and the index (22, or 21 after a viewer). */
int rj_channel_count(const rj_set *set);
/* errno / GetLastError() of the last RJ_ESYS. */
int rj_os_error(const rj_set *set);

/* ---- records ---- */
/* Write one whole record (its seq field is ignored) under the channel's seqlock. */
int rj_write_record(rj_set *set, int channel, int joint, const rj_record *record);
/* Publish a frame: for every joint j whose flags[j] has POSITION or ROTATION, write
 * flags[j] and the joint number, positions[3j..3j+2] if POSITION, rotations[4j..4j+3]
 * (x y z w) if ROTATION; other joints and slots keep their values.  One seqlock section.
 * Returns the number of records written (joints in too-small segments are skipped). */
int rj_publish(rj_set *set, int channel, const uint16_t *flags, const double *positions,
               const double *rotations);
/* Zero the channel's 34 records (one seqlock section). */
int rj_clear_channel(rj_set *set, int channel);
/* Read one record consistently.  Missing segment: RJ_ENOSEGMENT. */
int rj_read_record(const rj_set *set, int channel, int joint, rj_record *out);
/* Read the whole channel consistently into 34 records; records of missing segments are
 * zero and their bit is set in *missing (bit j = joint j) when missing is not NULL. */
int rj_read_channel(const rj_set *set, int channel, rj_record *out, uint64_t *missing);
/* The same, into separate arrays (flags[34], numbers[34], positions[102], rotations[136]). */
int rj_read_channel_arrays(const rj_set *set, int channel, uint16_t *flags, uint16_t *numbers,
                           double *positions, double *rotations, uint64_t *missing);

/* ---- index ---- */
/* Set (uuid of 36 characters) or clear (uuid NULL) index slot `channel`. */
int rj_set_uuid(rj_set *set, int channel, const char *uuid);
/* Copy slot `channel` into out[37] (NUL-terminated); returns 1 if set, 0 if empty. */
int rj_get_uuid(const rj_set *set, int channel, char *out);
/* First channel in first..last whose slot equals uuid (case-insensitive, 36 chars). */
int rj_find_channel(const rj_set *set, const char *uuid, int first, int last);
/* The uuid's network channel: existing, else the first free of 1..20, else 21. RJ_EFULL. */
int rj_allocate_channel(rj_set *set, const char *uuid);
/* The same; a NEW channel first receives this frame (as rj_publish; NULL arrays: none) and
 * only then its index slot names the uuid, so no reader sees the name with an empty channel. */
int rj_allocate_channel_with(rj_set *set, const char *uuid, const uint16_t *flags,
                             const double *positions, const double *rotations);
/* Clear the uuid's network slot and that same channel's records; returns the channel. */
int rj_release_uuid(rj_set *set, const char *uuid);
/* Clear index slots 1..21 and channels 1..21 of every joint segment. */
int rj_clear_network(rj_set *set);
/* Zero every segment completely (what the original does at start-up and shutdown). */
int rj_clear_all(rj_set *set);

#ifdef __cplusplus
}
#endif
#endif /* RINIONS_SHM_JOINT_H */
