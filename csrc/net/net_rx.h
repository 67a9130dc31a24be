/* The network client's receive path (rinions/net/client/), without Python.
 *
 * Plain C99, no Python. One rn_rx serves one client-port socket and one shared-memory set
 * (shm_joint.h). rn_rx_poll waits for datagrams and handles TRANSFER, nearly all traffic,
 * completely: source address and relay key checked, joint records decoded strictly
 * (wire_codec.h), the UUID's network channel allocated on first sight (1..20, then 21),
 * stale (duplicated or reordered) frames dropped by the minute clock, and the frame
 * published under the channel's seqlock. Every other command from the relay is handed
 * back to the caller. The rules are those of rinions/net/client/channels.py, which stays the
 * reference; tests check that both give the same shared memory.
 *
 * Times are nanoseconds of the wire's one monotonic clock (rn_wire_clock_ns, wire_codec.h),
 * which is Python's time.monotonic. One thread uses an rn_rx at a time; the counters may be
 * read from another thread (a snapshot, not atomic as a whole).
 */
#ifndef RINIONS_NET_RX_H
#define RINIONS_NET_RX_H

#include <stddef.h>
#include <stdint.h>

#include "playout.h"
#include "shm_joint.h"

#define RN_RX_REMOTES 21     /* network channels 1..21 */
#define RN_RX_REFUSED 64     /* UUIDs refused by a full table, remembered for the retry */
#define RN_RX_SLOT 2048      /* receive slot: larger datagrams are counted as too_long */

/* rn_rx_poll results (negative: -errno of the socket) */
#define RN_RX_IDLE 0      /* timeout_ms passed */
#define RN_RX_OTHER 1     /* a datagram for the caller is in out[0..*out_len) */
#define RN_RX_PUBLISHED 2 /* observe mode: a frame was published, see rn_rx_last */

/* rn_rx_write results besides a channel 1..21 */
#define RN_RX_STALE (-1)         /* not newer than the UUID's last frame */
#define RN_RX_CHANNELS_FULL (-2) /* no free network channel (or refused lately) */
#define RN_RX_BAD_UUID (-3)      /* the UUID is not 36 printable ASCII characters */
#define RN_RX_SHM_ERROR (-4)     /* the shared-memory call failed */
#define RN_RX_EMPTY (-5)         /* no joint records */

typedef struct rn_rx rn_rx;

/* What rn_rx_poll saw and did; datagrams it handed back are counted only in the first
 * three fields. Malformed TRANSFERs are counted by rinions.net.codec's reason. */
typedef struct rn_rx_counters {
    int64_t datagrams;  /* from the relay address with our key, any command */
    int64_t bytes;      /* their sizes */
    int64_t last_rx_ns; /* rn_wire_clock_ns() of the last of them; 0 before */
    int64_t published;  /* frames written into shared memory */
    int64_t rtt_ms;     /* minute-clock delay of our own last echo; -1 before one */
    int64_t foreign_address;
    int64_t wrong_key;
    int64_t runt;
    int64_t too_long;
    int64_t num_too_large;
    int64_t record_past_end;
    int64_t bad_mode;
    int64_t bad_joint;
    int64_t non_finite;
    int64_t empty;
    int64_t stale;
    int64_t channels_full;
    int64_t bad_uuid;
    int64_t shm_error;
    int64_t absurd_rotation; /* records dropped: quaternion length outside the limits */
    int64_t absurd_position; /* records dropped: a position coordinate beyond the limit */
    int64_t idle_released;   /* channels freed after their sender was silent */
    int64_t played;          /* frames the playout buffer wrote on its clock */
    int64_t own_echoes;      /* TRANSFERs carrying our own UUID (the relay's echo) */
} rn_rx_counters;

/* What a record must be to reach shared memory (rinions.net.client.channels): a rotation's
 * length within [rot_min, rot_max] (then normalised), positions within +-pos_limit m. */
typedef struct rn_rx_limits {
    double rot_min, rot_max, pos_limit;
} rn_rx_limits;
void rn_rx_get_limits(rn_rx_limits *out);

/* A receive path writing into shm (opened for writing; not owned). A backward minute-clock
 * step larger than resync_ms, or a pause longer than resync_after_ns since a UUID's last
 * frame, is accepted as a new start; a UUID refused by a full table is tried again after
 * retry_full_after_ns. Returns 0, RJ_EINVAL, or RJ_ESYS when memory ran out. */
int rn_rx_create(rn_rx **out, rj_set *shm, int resync_ms, int64_t resync_after_ns,
                 int64_t retry_full_after_ns);
void rn_rx_destroy(rn_rx *rx);

/* Accept datagrams only from the relay ip:port (network order) carrying key (key_len <= 16
 * bytes, compared without case); own_uuid is ours, whose echo gives the round trip. */
int rn_rx_set_session(rn_rx *rx, uint32_t relay_ip_be, uint16_t relay_port_be,
                      const char *key, size_t key_len, const char *own_uuid, size_t uuid_len);

/* Observe mode on (1) or off (0): rn_rx_poll returns RN_RX_PUBLISHED after each frame
 * accepted (published on arrival, or taken into the playout buffer). */
void rn_rx_observe(rn_rx *rx, int on);
/* Every channel's playout buffer (playout.h: kind, fixed_ms), and how long a sender may be
 * silent before its channel is freed by rn_rx_expire (0: never). */
void rn_rx_configure(rn_rx *rx, int playout_kind, double fixed_ms, int64_t release_after_ns);

/* Hand-over (on != 0): every datagram that passes the address and key checks, TRANSFERs too,
 * comes back as RN_RX_OTHER; the caller checks and writes them (authenticated groups verify
 * frames in Python, so this library links no crypto). */
void rn_rx_hand_over(rn_rx *rx, int on);

/* Receive from fd (non-blocking or not) for up to timeout_ms, handling TRANSFERs, and write
 * buffered channels on the playout clock (rn_rx_tick every RN_PO tick) meanwhile; returns
 * RN_RX_IDLE when the time is up, RN_RX_OTHER with a datagram for the caller (out must have
 * RN_RX_SLOT bytes), RN_RX_PUBLISHED (observe mode), or -errno. Datagrams received but not
 * yet handled are kept for the next call. */
int rn_rx_poll(rn_rx *rx, intptr_t fd, int timeout_ms, unsigned char *out, size_t cap,
               int32_t *out_len);

/* Write decoded joint records for uuid (uuid_len bytes, as in the header) at minute-clock
 * msec, seen at now_ns when the minute clock read minute_now (-1: read it): the same rules
 * as a TRANSFER in rn_rx_poll. Returns the channel or an RN_RX_* drop code (not counted;
 * records dropped by the limits are). */
int rn_rx_write(rn_rx *rx, const char *uuid, size_t uuid_len, int msec,
                const uint16_t *numbers, const uint16_t *modes, const double *positions,
                const double *rotations, int count, int64_t now_ns, int minute_now);

/* The playout clock at now_ns: every buffered channel written as shown then. Returns how many
 * were written, or RN_RX_SHM_ERROR. */
int rn_rx_tick(rn_rx *rx, int64_t now_ns);
/* Free the channels whose sender was silent longer than release_after_ns; how many. */
int rn_rx_expire(rn_rx *rx, int64_t now_ns);
/* Remote slot i (0..RN_RX_REMOTES-1): its channel (0: unused), UUID into uuid_out[37] and
 * playout figures (a snapshot; the receive thread may be writing them). */
int rn_rx_remote_figures(const rn_rx *rx, int i, char *uuid_out, rn_playout_figures *out);

/* A DELETE: forget uuid and clear its index slot and channel. Returns the channel, 0 when
 * it had none, or a negative RJ_* code. */
int rn_rx_delete(rn_rx *rx, const char *uuid, size_t uuid_len);
/* Forget every remote and clear network slots and channels 1..21. */
int rn_rx_clear(rn_rx *rx);

/* The channel of uuid (any case), 0 when none. */
int rn_rx_channel_of(const rn_rx *rx, const char *uuid, size_t uuid_len);
int rn_rx_channels_in_use(const rn_rx *rx);
void rn_rx_get_counters(const rn_rx *rx, rn_rx_counters *out);

/* The last frame published (observe mode): its channel (0 none), UUID into uuid_out[37]
 * and minute clock into *msec. The frame itself is in the scratch arrays: flags[34],
 * positions[34*3], rotations[34*4], flags 0 on joints the datagram did not carry. */
int rn_rx_last(const rn_rx *rx, char *uuid_out, int *msec);
uint16_t *rn_rx_scratch_flags(rn_rx *rx);
double *rn_rx_scratch_positions(rn_rx *rx);
double *rn_rx_scratch_rotations(rn_rx *rx);


#endif
