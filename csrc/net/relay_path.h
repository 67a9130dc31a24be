/* The relay's TRANSFER fast path (the C engine of rinions/relay.py), without Python.
 *
 * Plain C99, no Python. The relay logic lives in rinions/net/relay/state.py (sans-I/O);
 * this file repeats only its rule for the one datagram that is nearly all traffic: a
 * TRANSFER with the group's key from a registrant (source address and header port) whose
 * UUID matches is forwarded unchanged to every registrant whose rate limit allows it, and
 * the sender's last-seen time is refreshed. Anything else stops the fast path and goes to
 * the Python logic, in arrival order, so a REGIST or LOGOUT takes effect for the datagrams
 * after it exactly as there. The tables are the C engine's copies of the group's
 * (rinions/net/relay/relay_native.py, the only caller); the caller holds the group's lock
 * while the fast path runs.
 */
#ifndef RINIONS_RELAY_PATH_H
#define RINIONS_RELAY_PATH_H

#include <stddef.h>
#include <stdint.h>

#define RN_RELAY_KEY_LENGTH 16
#define RN_RELAY_UUID_LENGTH 36

typedef struct rn_relay_group {
    /* the group (read) */
    const unsigned char *key; /* the 16-byte key field, compared exactly */
    int members;
    const uint32_t *ip_be;           /* member source IPv4 = destination, network order */
    const uint16_t *port_be;         /* member NAT port = destination = header port */
    const unsigned char *uuid_field; /* members x 36: the UUID fields as registered */
    const unsigned char *uuid_key;   /* members x 36: up to the NUL, lower case, NUL padded */
    const double *period;            /* seconds between forwards per receiver (0: all) */
    int throttled;                   /* any period > 0 */
    /* the group (written) */
    double *last_seen; /* per member: refreshed by its TRANSFERs */
    double *due;       /* per member: next time a forward to it is allowed */
    int32_t *picks;    /* members scratch entries */
    double last_activity;
    /* counters, added to (the caller folds them into its Stats and zeroes them) */
    int64_t datagrams_in, bytes_in, datagrams_out, bytes_out, send_failed;
    /* collect mode (a big batch whose sends are split between two threads, see
     * rn_fanout_batch; and in rn_relay_serve with a publisher, so that this node's members
     * get a receive batch after it is published): instead of sending, item `items` gets
     * the datagram (a pointer into buf), its size, its destinations (NULL: all, else a copy
     * in item_picks) and their count, counted as sent; the fast path stops when max_items
     * are collected */
    int collect;
    int items, max_items;
    void **item_data;
    size_t *item_len;
    int32_t **item_idx;
    int32_t *item_count;
    int32_t *item_picks; /* max_items x members */
    /* the cluster's tap (rinions/net/relay/cluster.py): member `tap` (-1: none) is not sent
     * to; its copies are appended to the outbox as (u16 big-endian length, bytes) entries,
     * the body of a cluster batch, and when `bell` is set one 1-byte datagram rings the tap
     * (then bell is 0 until rn_relay_outbox_take empties the outbox). A copy that does not
     * fit is counted in out_dropped. */
    int tap;
    int bell;
    unsigned char *outbox;
    size_t out_cap, out_used; /* entries are out_head..out_used-1 */
    int64_t out_dropped;
    size_t out_head;
    /* direct outbox (csrc/net/nats_link.c): when publish is set there is no bell; the
     * outbox's first out_head bytes hold a batch's magic, the copies follow, and the batch
     * (out_count copies) is handed to publish(publish_ctx, ...) by rn_relay_tap_flush at the
     * end of each receive batch, or first when the next copy would not fit */
    void (*publish)(void *ctx, const unsigned char *batch, size_t len, int32_t count);
    void *publish_ctx;
    int32_t out_count;
    /* rn_relay_serve publishes a receive batch's copies at once unless the last batch went
     * less than flush_window seconds ago: then they wait, with the next ones, until that
     * much time has passed (fewer, bigger NATS messages under load; at most flush_window
     * of added delay). flushed_at: when rn_relay_tap_flush last published. */
    double flush_window, flushed_at;
} rn_relay_group;

/* The group's lock: the data-port thread holds it while the fast path touches the group's
 * tables, the relay logic and housekeeping hold it while they change them. */
typedef struct rn_relay_lock rn_relay_lock;
int rn_relay_lock_create(rn_relay_lock **out); /* 0, or -1 when out of memory */
void rn_relay_lock_destroy(rn_relay_lock *lock);
void rn_relay_lock_acquire(rn_relay_lock *lock);
void rn_relay_lock_release(rn_relay_lock *lock);

/* Seconds of the monotonic clock Python's time.monotonic reads (CLOCK_MONOTONIC; on
 * Windows GetTickCount64, as Python before 3.13). */
double rn_relay_now(void);

#define RN_RELAY_IDLE 0   /* timeout_ms passed; the lock is not held */
#define RN_RELAY_PYTHON 1 /* datagram *next of the *count received needs the relay logic */

/* The data-port loop: wait for datagrams (lock not held), then, holding the lock, forward
 * every good TRANSFER with rn_relay_transfers, for up to timeout_ms. Returns RN_RELAY_PYTHON
 * with the lock HELD when datagram *next of the batch (*count datagrams in buf, received at
 * *now) needs the relay logic, or the whole batch does (*next 0: a batch of at least
 * split_min sends, when split_min > 0, or a group without members); the caller handles the
 * rest of the batch and releases the lock. Returns RN_RELAY_IDLE or a negative errno without
 * the lock. With a publisher (a NATS route) the members of this node get a batch's copies
 * after it is published (or left for the window), all in one rn_fanout_batch call. */
int rn_relay_serve(intptr_t fd, rn_relay_group *g, rn_relay_lock *lock, unsigned char *buf,
                   size_t slot, int max, int32_t *lens, uint32_t *ip_be, uint16_t *port_be,
                   int split_min, int spin_us, int timeout_ms, int *count, int *next,
                   double *now);

/* Handle datagrams start..count-1 of a receive batch (rn_recv_batch's buf, slot, lens,
 * ip_be, port_be) through the fast path at time now, forwarding from socket fd. Returns
 * the index of the first datagram the fast path does not handle (count when it handled
 * them all); that one and the rest are the caller's. */
int rn_relay_transfers(intptr_t fd, rn_relay_group *g, const unsigned char *buf, size_t slot,
                       const int32_t *lens, const uint32_t *ip_be, const uint16_t *port_be,
                       int start, int count, double now);

/* Holding the lock, move the outbox's first whole entries, at most cap bytes, to dst;
 * *count gets their number. Returns the bytes moved (0: empty). Re-arms the bell once the
 * outbox is empty. */
long rn_relay_outbox_take(rn_relay_group *g, rn_relay_lock *lock, unsigned char *dst,
                          size_t cap, int32_t *count);

/* Direct outbox: hand the copies packed since the last flush to g->publish (nothing when
 * there are none); the caller holds the lock. */
void rn_relay_tap_flush(rn_relay_group *g);

/* The tap's copy of a datagram the relay logic forwards (the caller holds the lock and
 * counts it): 1, or 0 when it was not taken (no direct outbox, or no room: counted). */
int rn_relay_tap_put(rn_relay_group *g, const unsigned char *d, int32_t len);

#endif
