/* Batched UDP fan-out for the animation relay (rinions/relay.py).
 *
 * Plain C99, no Python. Addresses are IPv4 in network byte order, exactly what a
 * sockaddr_in holds, so the relay's destination tables are passed without conversion.
 * On Linux sendmmsg/recvmmsg move a whole batch per system call; elsewhere a plain
 * sendto/recvfrom loop gives the same results.
 */
#ifndef RINIONS_FANOUT_H
#define RINIONS_FANOUT_H

#include <stddef.h>
#include <stdint.h>

#define RN_FANOUT_SLOT 2048 /* receive slot: the original's 2048-byte buffer */
#define RN_FANOUT_BATCH 64  /* datagrams per receive call */

/* Send one datagram to n destinations (or to the n destinations idx[0..n-1] when idx is
 * not NULL). Returns the number sent; a negative errno when nothing could be sent. */
int rn_fanout_send(intptr_t fd, const unsigned char *data, size_t len,
                   const uint32_t *ip_be, const uint16_t *port_be,
                   const int32_t *idx, int n);

/* Send a batch of datagrams, each to those of its destinations whose index k lies in
 * [lo, hi): item j is data[j] (len[j] bytes) to the destinations 0..count[j]-1 (idx[j]
 * NULL) or to the count[j] destinations idx[j][0..count[j]-1]. Messages of several items
 * share one sendmmsg call and leave in item order, so every receiver gets the items in
 * order; two threads may send disjoint ranges of the same batch concurrently. failed[j]
 * (when not NULL) gets the number of item j's sends in the range that failed. Returns the
 * number of datagrams sent. */
long rn_fanout_batch(intptr_t fd, void **data, const size_t *len, int32_t **idx,
                     const int32_t *count, int items, const uint32_t *ip_be,
                     const uint16_t *port_be, int lo, int hi, int32_t *failed);

/* Send every datagram of a packed body, (u16 big-endian length, bytes) entries back to back
 * (a relay-cluster batch after its magic), in order, each to the count destinations idx
 * (NULL: 0..count-1) of a table of table_n. *entries gets the number of datagrams. Returns
 * the sends done, or -1 (nothing sent) when the body is not a whole number of entries or
 * one is not what a relay forwards: shorter than a header, longer than RN_FANOUT_SLOT, or
 * (key not NULL) with another key in its 16-byte key field. */
long rn_fanout_packed(intptr_t fd, const unsigned char *body, size_t len, int32_t *idx,
                      int32_t count, const uint32_t *ip_be, const uint16_t *port_be,
                      int table_n, const unsigned char *key, int32_t *entries);

/* Receive up to max datagrams without blocking into buf (max slots of `slot` bytes).
 * lens[i] is the datagram size, or -1 when it was larger than a slot (truncated).
 * Returns the number received (0 when none is waiting) or a negative errno. */
int rn_recv_batch(intptr_t fd, unsigned char *buf, size_t slot, int max,
                  int32_t *lens, uint32_t *ip_be, uint16_t *port_be);

/* Like rn_recv_batch, but waits: first spins (non-blocking receives) for up to spin_us
 * microseconds, then blocks up to timeout_ms for the socket to become readable. Returns 0
 * on timeout. Called without the GIL, so a relay thread can wait here cheaply. */
int rn_recv_wait(intptr_t fd, unsigned char *buf, size_t slot, int max, int32_t *lens,
                 uint32_t *ip_be, uint16_t *port_be, int spin_us, int timeout_ms);

/* rn_recv_wait with the wait in microseconds (rounded up to milliseconds where the
 * platform only waits that finely). */
int rn_recv_wait_us(intptr_t fd, unsigned char *buf, size_t slot, int max, int32_t *lens,
                    uint32_t *ip_be, uint16_t *port_be, int spin_us, long timeout_us);

/* Benchmark ceiling: receive and send every datagram to the n destinations, for up to
 * `limit` received datagrams or until `idle_ms` pass without one. Returns the number of
 * datagrams received; *sent gets the number sent. */
long rn_forward_loop(intptr_t fd, const uint32_t *ip_be, const uint16_t *port_be, int n,
                     long limit, int idle_ms, long *sent);

#endif
