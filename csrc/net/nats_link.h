/* Relay nodes' NATS data link in C (the C engine of rinions/net/relay/cluster.py).
 *
 * Plain C99, no Python. A group's copies for the other nodes are published into the
 * group's NATS subject by the data-port thread itself, one message per receive batch
 * (relay_path.h's direct outbox), which also writes it to the connection; the other nodes'
 * batches are sent to this node's members by rn_nats_run, the one thread that reads the
 * connection (the client runs on it as on an external event loop, natsOptions_SetEventLoop),
 * with no hand-over to a delivery thread. Neither goes through Python or its event loop. The
 * rules are in rinions/net/relay/cluster_rules.py and cluster_peers.py (the Python
 * reference, nats-py); rinions/net/relay/cluster_link_native.py is the only caller.
 *
 * The NATS C client (libnats, the NATS project's "cnats") is loaded at run time
 * (rn_nats_load), so the C core builds and runs where it is not installed; only its
 * stable public functions are used, declared here as in its nats.h.
 */
#ifndef RINIONS_NATS_LINK_H
#define RINIONS_NATS_LINK_H

#include <stddef.h>
#include <stdint.h>

#include "relay_path.h"

/* A batch longer than this is not one of ours (rinions/net/relay/cluster_rules.py's
 * MAX_BATCH_BYTES: no node packs more). */
#define RN_NATS_MAX_BATCH 60000

typedef struct rn_nats_link rn_nats_link;   /* one NATS connection */
typedef struct rn_nats_route rn_nats_route; /* one group's subject on it */

/* What a route did since its counts were last taken (rn_nats_route_take). */
typedef struct rn_nats_counts {
    int64_t messages_out, bytes_out, datagrams_out, dropped_offline;
    int64_t messages_in, bytes_in, datagrams_in, bad_batches, handed_over;
} rn_nats_counts;

/* Load the NATS C client from `library` (a file name or path) once: 0, or -1 with a
 * message in err. */
int rn_nats_load(const char *library, char *err, size_t errlen);

/* Connect to `url` (nats://[USER:PASSWORD@]HOST:PORT), reconnecting for ever when the
 * connection is lost: 0, or -1 with a message in err. */
int rn_nats_connect(const char *url, const char *name, rn_nats_link **out, char *err,
                    size_t errlen);
int rn_nats_connected(rn_nats_link *link); /* 1 while connected */
int64_t rn_nats_reconnects(rn_nats_link *link); /* times it reconnected */
/* The link's loop, on a thread of its own from connect to close: it reads the connection,
 * sends what arrives to the routes' groups and writes what a publishing thread left. Returns
 * once rn_nats_close was called. */
void rn_nats_run(rn_nats_link *link);
void rn_nats_close(rn_nats_link *link); /* after every route is closed: rn_nats_run returns */
void rn_nats_free(rn_nats_link *link);  /* once rn_nats_run has returned */

/* Route the group `g` (its lock, data socket fd) through `subject`: its tap copies are
 * published there (g's outbox must hold the batch magic in its first out_head bytes), and
 * batches from there starting with `magic` are sent to its members other than the tap.
 * While the group's fast path is off or it has rate limits, a batch goes to the relay logic
 * instead: as one datagram from fd to 127.0.0.1:tap_port. 0, or -1 with a message in err. */
int rn_nats_route_open(rn_nats_link *link, const char *subject, const unsigned char *magic,
                       size_t magic_len, rn_relay_group *g, rn_relay_lock *lock, intptr_t fd,
                       uint16_t tap_port, rn_nats_route **out, char *err, size_t errlen);
/* Holding the group's lock: add the route's counts to *into and zero them. */
void rn_nats_route_take(rn_nats_route *route, rn_nats_counts *into);
/* Stop both directions (waits for a delivery in flight, takes the group's lock) and free
 * the route. */
void rn_nats_route_close(rn_nats_route *route);

#endif
