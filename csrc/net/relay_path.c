/* The relay's TRANSFER fast path; see relay_path.h. */
#if !defined(_WIN32) && !defined(_GNU_SOURCE) && !defined(_POSIX_C_SOURCE)
#define _POSIX_C_SOURCE 200809L /* clock_gettime under -std=c99 */
#endif

#include "relay_path.h"

#include <errno.h>
#include <stdlib.h>
#include <string.h>

#include "_wire.h"
#include "fanout.h"

#ifdef _WIN32
#include <windows.h>
struct rn_relay_lock {
    CRITICAL_SECTION cs;
};
#else
#include <pthread.h>
struct rn_relay_lock {
    pthread_mutex_t mutex;
};
#endif

/* The public header's lengths are the wire's (_wire.h); a mismatch does not compile. */
typedef char rp_key_length_is_the_wire_s[RN_RELAY_KEY_LENGTH == RN_WIRE_KEY_LENGTH ? 1 : -1];
typedef char rp_uuid_length_is_the_wire_s[RN_RELAY_UUID_LENGTH == RN_WIRE_UUID_LENGTH ? 1 : -1];

/* The UUID field up to its NUL, lower case, NUL padded (relay_state._uuid_key). */
static void rp_uuid_key(const unsigned char *field, unsigned char *key)
{
    rn_wire_uuid_key(field, RN_WIRE_UUID_LENGTH, key);
}

/* The registrant that sent d from ip_be, or -1 (not registered, or its UUID differs). */
static int rp_sender(const rn_relay_group *g, const unsigned char *d, uint32_t ip_be)
{
    uint16_t port_be;
    int k;
    memcpy(&port_be, d + RN_WIRE_OFF_PORT, 2); /* network order, as port_be[] holds it */
    for (k = 0; k < g->members; k++) {
        const unsigned char *uuid = d + RN_WIRE_OFF_UUID;
        unsigned char key[RN_RELAY_UUID_LENGTH];
        if (g->ip_be[k] != ip_be || g->port_be[k] != port_be)
            continue;
        if (memcmp(uuid, g->uuid_field + (size_t)k * RN_RELAY_UUID_LENGTH,
                   RN_RELAY_UUID_LENGTH) == 0)
            return k;
        rp_uuid_key(uuid, key);
        return memcmp(key, g->uuid_key + (size_t)k * RN_RELAY_UUID_LENGTH,
                      RN_RELAY_UUID_LENGTH) == 0 ? k : -1;
    }
    return -1;
}

void rn_relay_tap_flush(rn_relay_group *g)
{
    if (g->publish == NULL || g->out_count == 0)
        return;
    g->publish(g->publish_ctx, g->outbox, g->out_used, g->out_count);
    g->out_used = g->out_head;
    g->out_count = 0;
    g->flushed_at = rn_relay_now();
}

/* End of a receive batch (lock held): publish the copies now, or leave them for the window;
 * returns when they are due (0: nothing waits). */
static double rp_tap_due(rn_relay_group *g, double now)
{
    double due;
    if (g->publish == NULL || g->out_count == 0)
        return 0;
    due = g->flushed_at + g->flush_window;
    if (now >= due) {
        rn_relay_tap_flush(g);
        return 0;
    }
    return due;
}

/* Direct outbox: d after the copies waiting (published first when it would not fit);
 * 0 when it does not fit even then (counted). */
static int rp_to_direct(rn_relay_group *g, const unsigned char *d, int32_t len)
{
    if (g->out_used + 2 + (size_t)len > g->out_cap)
        rn_relay_tap_flush(g);
    if (g->out_used + 2 + (size_t)len > g->out_cap) {
        g->out_dropped++;
        return 0;
    }
    g->outbox[g->out_used] = (unsigned char)(len >> 8);
    g->outbox[g->out_used + 1] = (unsigned char)(len & 0xFF);
    memcpy(g->outbox + g->out_used + 2, d, (size_t)len);
    g->out_used += 2 + (size_t)len;
    g->out_count++;
    return 1;
}

int rn_relay_tap_put(rn_relay_group *g, const unsigned char *d, int32_t len)
{
    return g->outbox != NULL && g->publish != NULL ? rp_to_direct(g, d, len) : 0;
}

/* The tap's copy of d: into the outbox (counted as a forward), and the bell rung once; or
 * into the direct outbox. */
static void rp_to_tap(intptr_t fd, rn_relay_group *g, const unsigned char *d, int32_t len)
{
    unsigned char bell = 0;
    int32_t tap = g->tap;
    if (g->outbox == NULL)
        return;
    if (g->publish != NULL) {
        if (rp_to_direct(g, d, len)) {
            g->datagrams_out++;
            g->bytes_out += len;
        }
        return;
    }
    if (g->out_used + 2 + (size_t)len > g->out_cap && g->out_head > 0) { /* room at the front */
        memmove(g->outbox, g->outbox + g->out_head, g->out_used - g->out_head);
        g->out_used -= g->out_head;
        g->out_head = 0;
    }
    if (g->out_used + 2 + (size_t)len > g->out_cap) {
        g->out_dropped++;
        return;
    }
    g->outbox[g->out_used] = (unsigned char)(len >> 8);
    g->outbox[g->out_used + 1] = (unsigned char)(len & 0xFF);
    memcpy(g->outbox + g->out_used + 2, d, (size_t)len);
    g->out_used += 2 + (size_t)len;
    g->datagrams_out++;
    g->bytes_out += len;
    if (g->bell) {
        g->bell = 0;
        rn_fanout_send(fd, &bell, 1, g->ip_be, g->port_be, &tap, 1);
    }
}

/* idx/n without the tap (into g->picks); 1 when the tap was among them. */
static int rp_without_tap(rn_relay_group *g, const int32_t **idx, int *n)
{
    int j, m = 0, found = 0;
    const int32_t *in = *idx;
    for (j = 0; j < *n; j++) {
        int32_t k = in == NULL ? j : in[j];
        if (k == g->tap)
            found = 1;
        else
            g->picks[m++] = k;
    }
    *idx = g->picks;
    *n = m;
    return found;
}

long rn_relay_outbox_take(rn_relay_group *g, rn_relay_lock *lock, unsigned char *dst,
                          size_t cap, int32_t *count)
{
    size_t head, at;
    int32_t k = 0;
    rn_relay_lock_acquire(lock);
    head = at = g->out_head;
    while (at + 2 <= g->out_used) {
        size_t entry = 2 + (((size_t)g->outbox[at] << 8) | g->outbox[at + 1]);
        if (at + entry - head > cap) {
            if (at == head) { /* one entry over cap (not with the relay's slots): let it go */
                at += entry;
                head = at;
                g->out_dropped++;
                continue;
            }
            break;
        }
        at += entry;
        k++;
    }
    memcpy(dst, g->outbox + head, at - head);
    g->out_head = at;
    if (g->out_head >= g->out_used) { /* empty: start at the front, ring on the next copy */
        g->out_head = g->out_used = 0;
        g->bell = 1;
    }
    rn_relay_lock_release(lock);
    *count = k;
    return (long)(at - head);
}

int rn_relay_transfers(intptr_t fd, rn_relay_group *g, const unsigned char *buf, size_t slot,
                       const int32_t *lens, const uint32_t *ip_be, const uint16_t *port_be,
                       int start, int count, double now)
{
    int i;
    (void)port_be; /* the header port identifies the sender, not the source port */
    for (i = start; i < count; i++) {
        const unsigned char *d = buf + (size_t)i * slot;
        int32_t len = lens[i];
        int k, n, sent;
        const int32_t *idx = NULL;

        if (g->collect && g->items >= g->max_items)
            return i; /* the caller sends what was collected, then calls again */
        if (len < RN_WIRE_HEADER_SIZE || d[RN_WIRE_OFF_COM] != RN_WIRE_CMD_TRANSFER ||
            memcmp(d + RN_WIRE_OFF_KEY, g->key, RN_RELAY_KEY_LENGTH) != 0)
            return i;
        k = rp_sender(g, d, ip_be[i]);
        if (k < 0)
            return i;
        g->datagrams_in++;
        g->bytes_in += len;
        g->last_seen[k] = now;
        g->last_activity = now;
        n = g->members;
        if (g->throttled) { /* relay_state.Group._forward */
            int j, m = 0;
            for (j = 0; j < n; j++) {
                if (g->due[j] <= now) {
                    double next = g->due[j] + g->period[j];
                    g->due[j] = next > now ? next : now;
                    g->picks[m++] = j;
                }
            }
            if (m == 0)
                continue;
            idx = g->picks;
            n = m;
        }
        if (g->tap >= 0 && g->tap < g->members && rp_without_tap(g, &idx, &n)) {
            rp_to_tap(fd, g, d, len);
            if (n == 0)
                continue;
        }
        if (g->collect) {
            int j = g->items++;
            g->item_data[j] = (void *)d;
            g->item_len[j] = (size_t)len;
            g->item_count[j] = n;
            g->item_idx[j] = NULL;
            if (idx != NULL) {
                int32_t *copy = g->item_picks + (size_t)j * (size_t)g->members;
                memcpy(copy, idx, (size_t)n * sizeof *copy);
                g->item_idx[j] = copy;
            }
            g->datagrams_out += n; /* failures are taken back when the batch is sent */
            g->bytes_out += (int64_t)n * len;
            continue;
        }
        sent = rn_fanout_send(fd, d, (size_t)len, g->ip_be, g->port_be, idx, n);
        if (sent < 0)
            sent = 0;
        g->datagrams_out += sent;
        g->bytes_out += (int64_t)sent * len;
        g->send_failed += n - sent;
    }
    return count;
}

int rn_relay_lock_create(rn_relay_lock **out)
{
    rn_relay_lock *lock = (rn_relay_lock *)malloc(sizeof *lock);
    *out = lock;
    if (lock == NULL)
        return -1;
#ifdef _WIN32
    InitializeCriticalSection(&lock->cs);
#else
    if (pthread_mutex_init(&lock->mutex, NULL) != 0) {
        free(lock);
        *out = NULL;
        return -1;
    }
#endif
    return 0;
}

void rn_relay_lock_destroy(rn_relay_lock *lock)
{
    if (lock == NULL)
        return;
#ifdef _WIN32
    DeleteCriticalSection(&lock->cs);
#else
    pthread_mutex_destroy(&lock->mutex);
#endif
    free(lock);
}

void rn_relay_lock_acquire(rn_relay_lock *lock)
{
#ifdef _WIN32
    EnterCriticalSection(&lock->cs);
#else
    pthread_mutex_lock(&lock->mutex);
#endif
}

void rn_relay_lock_release(rn_relay_lock *lock)
{
#ifdef _WIN32
    LeaveCriticalSection(&lock->cs);
#else
    pthread_mutex_unlock(&lock->mutex);
#endif
}

double rn_relay_now(void)
{
    return (double)rn_wire_now_ns() / 1e9;
}

/* Send the collected datagrams (one rn_fanout_batch, in order), taking failures back from
 * the counts (collected sends were counted as sent). */
static void rp_send_collected(intptr_t fd, rn_relay_group *g)
{
    int32_t failed[RN_FANOUT_BATCH];
    int j, k = g->items;
    if (k == 0)
        return;
    g->items = 0;
    (void)rn_fanout_batch(fd, g->item_data, g->item_len, g->item_idx, g->item_count, k, g->ip_be,
                          g->port_be, 0, g->members, failed);
    for (j = 0; j < k; j++)
        if (failed[j] > 0) {
            g->datagrams_out -= failed[j];
            g->bytes_out -= (int64_t)failed[j] * (int64_t)g->item_len[j];
            g->send_failed += failed[j];
        }
}

int rn_relay_serve(intptr_t fd, rn_relay_group *g, rn_relay_lock *lock, unsigned char *buf,
                   size_t slot, int max, int32_t *lens, uint32_t *ip_be, uint16_t *port_be,
                   int split_min, int spin_us, int timeout_ms, int *count, int *next,
                   double *now)
{
    double deadline = rn_relay_now() + timeout_ms / 1000.0;
    double due = 0; /* when copies for the other nodes are to be published (0: none wait) */
    for (;;) {
        double t = rn_relay_now(), until = due > 0 ? due : deadline;
        int r, i;
        if (due <= 0 && t >= deadline)
            return RN_RELAY_IDLE;
        r = rn_recv_wait_us(fd, buf, slot, max, lens, ip_be, port_be, spin_us,
                            until > t ? (long)((until - t) * 1e6) + 1 : 0);
        if (r == -EINTR)
            continue;
        if (r < 0)
            return r;
        rn_relay_lock_acquire(lock);
        if (r == 0) { /* the window passed, or the timeout */
            due = rp_tap_due(g, rn_relay_now());
            rn_relay_lock_release(lock);
            continue;
        }
        *count = r;
        *now = rn_relay_now();
        if (g->members == 0 || (split_min > 0 && (long)r * g->members >= split_min)) {
            *next = 0;
            return RN_RELAY_PYTHON;
        }
        /* With a NATS route, this node's own members get their copies after the batch is
         * published: the other nodes' path is the longer one, and one call sends them all
         * (the arrays hold a whole receive batch) */
        g->collect = g->publish != NULL && g->item_data != NULL && max <= g->max_items &&
                     g->max_items <= RN_FANOUT_BATCH;
        g->items = 0;
        i = rn_relay_transfers(fd, g, buf, slot, lens, ip_be, port_be, 0, r, *now);
        if (i < r) {
            rp_send_collected(fd, g); /* before the relay logic handles datagram i */
            g->collect = 0;
            *next = i;
            return RN_RELAY_PYTHON;
        }
        due = rp_tap_due(g, *now); /* one NATS message per receive batch, or per window */
        rp_send_collected(fd, g);
        g->collect = 0;
        rn_relay_lock_release(lock);
    }
}
