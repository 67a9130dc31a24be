/* Relay nodes' NATS data link in C; see nats_link.h. */
#if !defined(_WIN32) && !defined(_GNU_SOURCE) && !defined(_POSIX_C_SOURCE)
#define _POSIX_C_SOURCE 200809L /* poll under -std=c99 */
#endif
#include "nats_link.h"

#include <stdbool.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fanout.h"

#ifdef _WIN32
#include <winsock2.h>
#include <windows.h>
#define NL_NO_SOCKET INVALID_SOCKET
#define nl_close_socket closesocket
#else
#include <arpa/inet.h>
#include <dlfcn.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>
#define NL_NO_SOCKET (-1)
#define nl_close_socket close
#endif

/* The NATS C client's types, opaque here, and its status values used (nats/status.h).
 * tests/test_relay_fanout.py compiles this unit with RN_NATS_HEADER against the client's own
 * nats.h, where rn_nats_header_check below fails to compile if a declaration or value here
 * differs from it. */
#ifdef RN_NATS_HEADER
#include <nats/nats.h>
#else
typedef struct natsConnection natsConnection;
typedef struct natsOptions natsOptions;
typedef struct natsSubscription natsSubscription;
typedef struct natsMsg natsMsg;
typedef struct __natsStatistics natsStatistics;
typedef int natsStatus;     /* an enum: NATS_OK is 0 */
typedef int natsConnStatus; /* an enum */
#ifdef _WIN32
typedef SOCKET natsSock;
#else
typedef int natsSock;
#endif
typedef natsStatus (*natsEvLoop_Attach)(void **userData, void *loop, natsConnection *nc,
                                        natsSock socket);
typedef natsStatus (*natsEvLoop_ReadAddRemove)(void *userData, bool add);
typedef natsStatus (*natsEvLoop_WriteAddRemove)(void *userData, bool add);
typedef natsStatus (*natsEvLoop_Detach)(void *userData);
typedef void (*natsConnectionHandler)(natsConnection *nc, void *closure);
#endif
#define NL_NATS_OK 0
#define NL_CONN_STATUS_CONNECTED 2 /* natsConnStatus: DISCONNECTED, CONNECTING, CONNECTED */

/* The functions used, as nats.h declares them, filled by rn_nats_load. */
typedef struct nl_table {
    natsStatus (*options_create)(natsOptions **opts);
    natsStatus (*options_set_url)(natsOptions *opts, const char *url);
    natsStatus (*options_set_name)(natsOptions *opts, const char *name);
    natsStatus (*options_set_no_echo)(natsOptions *opts, bool no_echo);
    natsStatus (*options_set_allow_reconnect)(natsOptions *opts, bool allow);
    natsStatus (*options_set_max_reconnect)(natsOptions *opts, int max);
    natsStatus (*options_set_reconnect_wait)(natsOptions *opts, int64_t ms);
    natsStatus (*options_set_timeout)(natsOptions *opts, int64_t ms);
    natsStatus (*options_set_ping_interval)(natsOptions *opts, int64_t ms);
    natsStatus (*options_set_send_asap)(natsOptions *opts, bool asap);
    natsStatus (*options_set_reconnected_cb)(natsOptions *opts, natsConnectionHandler cb,
                                             void *closure);
    natsStatus (*options_set_event_loop)(natsOptions *opts, void *loop, natsEvLoop_Attach attach,
                                         natsEvLoop_ReadAddRemove read,
                                         natsEvLoop_WriteAddRemove write,
                                         natsEvLoop_Detach detach);
    void (*options_destroy)(natsOptions *opts);
    natsStatus (*connect)(natsConnection **nc, natsOptions *opts);
    natsConnStatus (*status)(natsConnection *nc);
    void (*close)(natsConnection *nc);
    void (*destroy)(natsConnection *nc);
    natsStatus (*publish)(natsConnection *nc, const char *subject, const void *data, int len);
    void (*process_read)(natsConnection *nc);
    void (*process_write)(natsConnection *nc);
    natsStatus (*subscribe_sync)(natsSubscription **sub, natsConnection *nc, const char *subject);
    natsStatus (*set_pending_limits)(natsSubscription *sub, int msgs, int bytes);
    natsStatus (*get_pending)(natsSubscription *sub, int *msgs, int *bytes);
    natsStatus (*next_msg)(natsMsg **msg, natsSubscription *sub, int64_t timeout);
    natsStatus (*unsubscribe)(natsSubscription *sub);
    void (*sub_destroy)(natsSubscription *sub);
    const char *(*msg_data)(const natsMsg *msg);
    int (*msg_len)(const natsMsg *msg);
    void (*msg_destroy)(natsMsg *msg);
    const char *(*status_text)(natsStatus s);
    natsStatus (*stats_create)(natsStatistics **stats);
    natsStatus (*get_stats)(natsConnection *nc, natsStatistics *stats);
    natsStatus (*stats_counts)(const natsStatistics *stats, uint64_t *in_msgs,
                               uint64_t *in_bytes, uint64_t *out_msgs, uint64_t *out_bytes,
                               uint64_t *reconnects);
    void (*stats_destroy)(natsStatistics *stats);
} nl_table;
static nl_table nl;

static int nl_loaded;

#ifdef RN_NATS_HEADER
typedef char nl_ok_is_nats_ok[NL_NATS_OK == NATS_OK ? 1 : -1];
typedef char nl_connected_is_nats[NL_CONN_STATUS_CONNECTED == NATS_CONN_STATUS_CONNECTED ? 1 : -1];
void rn_nats_header_check(void);
void rn_nats_header_check(void) /* each slot takes the client's function without a cast */
{
    nl.options_create = natsOptions_Create;
    nl.options_set_url = natsOptions_SetURL;
    nl.options_set_name = natsOptions_SetName;
    nl.options_set_no_echo = natsOptions_SetNoEcho;
    nl.options_set_allow_reconnect = natsOptions_SetAllowReconnect;
    nl.options_set_max_reconnect = natsOptions_SetMaxReconnect;
    nl.options_set_reconnect_wait = natsOptions_SetReconnectWait;
    nl.options_set_timeout = natsOptions_SetTimeout;
    nl.options_set_ping_interval = natsOptions_SetPingInterval;
    nl.options_set_send_asap = natsOptions_SetSendAsap;
    nl.options_set_reconnected_cb = natsOptions_SetReconnectedCB;
    nl.options_set_event_loop = natsOptions_SetEventLoop;
    nl.options_destroy = natsOptions_Destroy;
    nl.connect = natsConnection_Connect;
    nl.status = natsConnection_Status;
    nl.close = natsConnection_Close;
    nl.destroy = natsConnection_Destroy;
    nl.publish = natsConnection_Publish;
    nl.process_read = natsConnection_ProcessReadEvent;
    nl.process_write = natsConnection_ProcessWriteEvent;
    nl.subscribe_sync = natsConnection_SubscribeSync;
    nl.set_pending_limits = natsSubscription_SetPendingLimits;
    nl.get_pending = natsSubscription_GetPending;
    nl.next_msg = natsSubscription_NextMsg;
    nl.unsubscribe = natsSubscription_Unsubscribe;
    nl.sub_destroy = natsSubscription_Destroy;
    nl.msg_data = natsMsg_GetData;
    nl.msg_len = natsMsg_GetDataLength;
    nl.msg_destroy = natsMsg_Destroy;
    nl.status_text = natsStatus_GetText;
    nl.stats_create = natsStatistics_Create;
    nl.get_stats = natsConnection_GetStats;
    nl.stats_counts = natsStatistics_GetCounts;
    nl.stats_destroy = natsStatistics_Destroy;
}
#endif

/* The connection runs on the relay's own event loop (natsOptions_SetEventLoop): one thread,
 * rn_nats_run, reads the socket and sends each batch to the members itself, with no hand-over
 * to a delivery thread; a publishing thread writes its own message out. */
#define NL_SPENT_MAX 256 /* delivered messages kept before they are destroyed together */
#define NL_SPENT_AGE 0.02 /* s: or once the oldest is this old, at the thread's next wake */

struct rn_nats_link {
    natsConnection *nc;
    rn_relay_lock *lock; /* fd, wants, stopping, reconnects */
    natsSock fd;
    int has_fd, want_read, want_write, stopping;
    int64_t reconnects;
    rn_relay_lock *write_lock; /* one writer at a time (see nl_write_out) */
    natsSock wake; /* a loopback UDP socket connected to itself: wakes rn_nats_run */
    rn_relay_lock *routes_lock; /* routes, and every delivery */
    rn_nats_route **routes; /* those that had messages lately first */
    int n_routes, cap_routes;
    natsStatistics *stats;  /* rn_nats_run's: how many messages the client has read */
    uint64_t in_msgs;
    /* Messages delivered, destroyed together (rn_nats_run's): natsMsg_Destroy hands each to
     * the client's collector thread and wakes it when it waits, one more thread woken per
     * message; a few dozen at a time cost one wake-up. */
    natsMsg *spent[NL_SPENT_MAX];
    int n_spent;
    double spent_since;
};

struct rn_nats_route {
    rn_nats_link *link;
    natsSubscription *sub;
    rn_relay_group *g;
    rn_relay_lock *lock; /* the group's */
    intptr_t fd;
    uint16_t tap_port;
    unsigned char magic[8];
    size_t magic_len;
    rn_nats_counts counts; /* under the group's lock */
    char subject[128];
};

#if defined(_MSC_VER)
#define NL_THREAD_LOCAL __declspec(thread)
#else
#define NL_THREAD_LOCAL __thread
#endif
static NL_THREAD_LOCAL int nl_publishing; /* this thread writes what it publishes itself */

static void nl_wake(rn_nats_link *link)
{
    char one = 1;
    (void)send(link->wake, &one, 1, 0); /* a full buffer is awake already */
}

static natsStatus nl_ev_attach(void **user, void *loop, natsConnection *nc, natsSock sock)
{
    rn_nats_link *link = (rn_nats_link *)loop;
    (void)nc;
    rn_relay_lock_acquire(link->lock);
    link->fd = sock;
    link->has_fd = 1;
    link->want_read = 1;
    rn_relay_lock_release(link->lock);
    *user = link;
    nl_wake(link);
    return NL_NATS_OK;
}

static natsStatus nl_ev_read(void *user, bool add)
{
    rn_nats_link *link = (rn_nats_link *)user;
    rn_relay_lock_acquire(link->lock);
    link->want_read = add;
    rn_relay_lock_release(link->lock);
    nl_wake(link);
    return NL_NATS_OK;
}

static natsStatus nl_ev_write(void *user, bool add)
{
    rn_nats_link *link = (rn_nats_link *)user;
    int changed;
    rn_relay_lock_acquire(link->lock);
    changed = link->want_write != (int)add;
    link->want_write = add;
    rn_relay_lock_release(link->lock);
    if (changed && add && !nl_publishing)
        nl_wake(link);
    return NL_NATS_OK;
}

static natsStatus nl_ev_detach(void *user)
{
    rn_nats_link *link = (rn_nats_link *)user;
    rn_relay_lock_acquire(link->lock);
    link->has_fd = 0;
    link->want_read = link->want_write = 0;
    rn_relay_lock_release(link->lock);
    nl_wake(link);
    return NL_NATS_OK;
}

static void nl_on_reconnected(natsConnection *nc, void *closure)
{
    rn_nats_link *link = (rn_nats_link *)closure;
    (void)nc;
    rn_relay_lock_acquire(link->lock);
    link->reconnects++;
    rn_relay_lock_release(link->lock);
}

/* Write what the client has buffered: 1 when some is left (the socket was full). Writers
 * take turns, and only while the client wants to write: natsConnection_ProcessWriteEvent on
 * an empty buffer sends 0 bytes, which the client takes for a closed connection. */
static int nl_write_out(rn_nats_link *link)
{
    int want, left;
    rn_relay_lock_acquire(link->write_lock);
    rn_relay_lock_acquire(link->lock);
    want = link->want_write;
    rn_relay_lock_release(link->lock);
    if (want)
        nl.process_write(link->nc);
    rn_relay_lock_acquire(link->lock);
    left = link->want_write;
    rn_relay_lock_release(link->lock);
    rn_relay_lock_release(link->write_lock);
    return left;
}

static void nl_error(char *err, size_t errlen, const char *what, natsStatus s)
{
    if (err != NULL && errlen > 0)
        snprintf(err, errlen, "%s: %s", what, nl.status_text ? nl.status_text(s) : "failed");
}

int rn_nats_load(const char *library, char *err, size_t errlen)
{
    static const struct {
        const char *name;
        size_t at;
    } syms[] = {
        {"natsOptions_Create", offsetof(nl_table, options_create)},
        {"natsOptions_SetURL", offsetof(nl_table, options_set_url)},
        {"natsOptions_SetName", offsetof(nl_table, options_set_name)},
        {"natsOptions_SetNoEcho", offsetof(nl_table, options_set_no_echo)},
        {"natsOptions_SetAllowReconnect", offsetof(nl_table, options_set_allow_reconnect)},
        {"natsOptions_SetMaxReconnect", offsetof(nl_table, options_set_max_reconnect)},
        {"natsOptions_SetReconnectWait", offsetof(nl_table, options_set_reconnect_wait)},
        {"natsOptions_SetTimeout", offsetof(nl_table, options_set_timeout)},
        {"natsOptions_SetPingInterval", offsetof(nl_table, options_set_ping_interval)},
        {"natsOptions_SetSendAsap", offsetof(nl_table, options_set_send_asap)},
        {"natsOptions_SetReconnectedCB", offsetof(nl_table, options_set_reconnected_cb)},
        {"natsOptions_SetEventLoop", offsetof(nl_table, options_set_event_loop)},
        {"natsOptions_Destroy", offsetof(nl_table, options_destroy)},
        {"natsConnection_Connect", offsetof(nl_table, connect)},
        {"natsConnection_Status", offsetof(nl_table, status)},
        {"natsConnection_Close", offsetof(nl_table, close)},
        {"natsConnection_Destroy", offsetof(nl_table, destroy)},
        {"natsConnection_Publish", offsetof(nl_table, publish)},
        {"natsConnection_ProcessReadEvent", offsetof(nl_table, process_read)},
        {"natsConnection_ProcessWriteEvent", offsetof(nl_table, process_write)},
        {"natsConnection_SubscribeSync", offsetof(nl_table, subscribe_sync)},
        {"natsSubscription_SetPendingLimits", offsetof(nl_table, set_pending_limits)},
        {"natsSubscription_GetPending", offsetof(nl_table, get_pending)},
        {"natsSubscription_NextMsg", offsetof(nl_table, next_msg)},
        {"natsSubscription_Unsubscribe", offsetof(nl_table, unsubscribe)},
        {"natsSubscription_Destroy", offsetof(nl_table, sub_destroy)},
        {"natsMsg_GetData", offsetof(nl_table, msg_data)},
        {"natsMsg_GetDataLength", offsetof(nl_table, msg_len)},
        {"natsMsg_Destroy", offsetof(nl_table, msg_destroy)},
        {"natsStatus_GetText", offsetof(nl_table, status_text)},
        {"natsStatistics_Create", offsetof(nl_table, stats_create)},
        {"natsConnection_GetStats", offsetof(nl_table, get_stats)},
        {"natsStatistics_GetCounts", offsetof(nl_table, stats_counts)},
        {"natsStatistics_Destroy", offsetof(nl_table, stats_destroy)},
    };
    nl_table table;
    size_t i;
#ifdef _WIN32
    HMODULE handle;
#else
    void *handle;
#endif
    typedef char nl_every_slot_named[sizeof syms / sizeof syms[0] * sizeof(void *) ==
                                         sizeof(nl_table) ? 1 : -1];
    (void)sizeof(nl_every_slot_named);
    if (nl_loaded)
        return 0;
#ifdef _WIN32
    handle = LoadLibraryA(library);
#else
    handle = dlopen(library, RTLD_NOW | RTLD_LOCAL);
#endif
    if (handle == NULL) {
        if (err != NULL && errlen > 0)
            snprintf(err, errlen, "cannot load %s", library);
        return -1;
    }
    for (i = 0; i < sizeof syms / sizeof syms[0]; i++) {
#ifdef _WIN32
        FARPROC f = GetProcAddress(handle, syms[i].name);
        void *sym;
        memcpy(&sym, &f, sizeof sym);
#else
        void *sym = dlsym(handle, syms[i].name);
#endif
        if (sym == NULL) {
            if (err != NULL && errlen > 0)
                snprintf(err, errlen, "%s has no %s (too old a NATS C client)", library,
                         syms[i].name);
            return -1; /* the library stays loaded: harmless */
        }
        memcpy((char *)&table + syms[i].at, &sym, sizeof sym); /* a function pointer's size */
    }
    nl = table;
    nl_loaded = 1;
    return 0;
}

static void nl_link_free(rn_nats_link *link)
{
    if (link->lock != NULL)
        rn_relay_lock_destroy(link->lock);
    if (link->routes_lock != NULL)
        rn_relay_lock_destroy(link->routes_lock);
    if (link->write_lock != NULL)
        rn_relay_lock_destroy(link->write_lock);
    if (link->wake != NL_NO_SOCKET)
        nl_close_socket(link->wake);
    if (link->stats != NULL)
        nl.stats_destroy(link->stats);
    free(link->routes);
    free(link);
}

static int nl_wake_open(rn_nats_link *link)
{
    struct sockaddr_in at;
#ifdef _WIN32
    int size = (int)sizeof at;
    u_long on = 1;
#else
    socklen_t size = (socklen_t)sizeof at;
#endif
    link->wake = socket(AF_INET, SOCK_DGRAM, 0);
    if (link->wake == NL_NO_SOCKET)
        return -1;
    memset(&at, 0, sizeof at);
    at.sin_family = AF_INET;
    at.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    if (bind(link->wake, (struct sockaddr *)&at, sizeof at) != 0 ||
        getsockname(link->wake, (struct sockaddr *)&at, &size) != 0 ||
        connect(link->wake, (struct sockaddr *)&at, sizeof at) != 0)
        return -1;
#ifdef _WIN32
    return ioctlsocket(link->wake, FIONBIO, &on) == 0 ? 0 : -1;
#else
    return fcntl(link->wake, F_SETFL, fcntl(link->wake, F_GETFL) | O_NONBLOCK) == 0 ? 0 : -1;
#endif
}

int rn_nats_connect(const char *url, const char *name, rn_nats_link **out, char *err,
                    size_t errlen)
{
    natsOptions *opts = NULL;
    natsStatus s;
    rn_nats_link *link;
    *out = NULL;
    if (!nl_loaded) {
        if (err != NULL && errlen > 0)
            snprintf(err, errlen, "the NATS C client is not loaded");
        return -1;
    }
    link = (rn_nats_link *)calloc(1, sizeof *link);
    if (link == NULL)
        goto no_memory;
    link->wake = NL_NO_SOCKET;
    if (rn_relay_lock_create(&link->lock) != 0 || rn_relay_lock_create(&link->routes_lock) != 0 ||
        rn_relay_lock_create(&link->write_lock) != 0 || nl_wake_open(link) != 0 ||
        nl.stats_create(&link->stats) != NL_NATS_OK) {
        nl_link_free(link);
        goto no_memory;
    }
    s = nl.options_create(&opts);
    if (s != NL_NATS_OK) {
        nl_link_free(link);
        nl_error(err, errlen, "options", s);
        return -1;
    }
    s = nl.options_set_url(opts, url);
    if (s == NL_NATS_OK)
        s = nl.options_set_name(opts, name);
    if (s == NL_NATS_OK)
        s = nl.options_set_no_echo(opts, true); /* our own batches are not for us */
    if (s == NL_NATS_OK)
        s = nl.options_set_allow_reconnect(opts, true);
    if (s == NL_NATS_OK)
        s = nl.options_set_max_reconnect(opts, -1);
    if (s == NL_NATS_OK)
        s = nl.options_set_reconnect_wait(opts, 500);
    if (s == NL_NATS_OK)
        s = nl.options_set_timeout(opts, 3000);
    if (s == NL_NATS_OK)
        s = nl.options_set_ping_interval(opts, 5000);
    if (s == NL_NATS_OK) /* a batch is already one receive batch's worth: no waiting for more */
        s = nl.options_set_send_asap(opts, true);
    if (s == NL_NATS_OK)
        s = nl.options_set_reconnected_cb(opts, nl_on_reconnected, link);
    if (s == NL_NATS_OK)
        s = nl.options_set_event_loop(opts, link, nl_ev_attach, nl_ev_read, nl_ev_write,
                                      nl_ev_detach);
    if (s == NL_NATS_OK)
        s = nl.connect(&link->nc, opts);
    nl.options_destroy(opts);
    if (s != NL_NATS_OK) {
        nl_link_free(link);
        nl_error(err, errlen, "connect", s);
        return -1;
    }
    *out = link;
    return 0;
no_memory:
    if (err != NULL && errlen > 0)
        snprintf(err, errlen, "out of memory");
    return -1;
}

int rn_nats_connected(rn_nats_link *link)
{
    return link != NULL && nl.status(link->nc) == NL_CONN_STATUS_CONNECTED;
}

int64_t rn_nats_reconnects(rn_nats_link *link)
{
    int64_t n;
    rn_relay_lock_acquire(link->lock);
    n = link->reconnects;
    rn_relay_lock_release(link->lock);
    return n;
}

/* g->publish: one batch into the route's subject (the data-port thread or the relay logic,
 * holding the group's lock), written to the socket by this thread. While NATS is away the
 * batch is dropped and counted: stale frames are no use later, and local members never wait
 * for NATS. */
static void nl_publish(void *ctx, const unsigned char *batch, size_t len, int32_t count)
{
    rn_nats_route *r = (rn_nats_route *)ctx;
    rn_nats_link *link = r->link;
    natsStatus s = !NL_NATS_OK;
    if (nl.status(link->nc) == NL_CONN_STATUS_CONNECTED) {
        nl_publishing = 1;
        s = nl.publish(link->nc, r->subject, batch, (int)len);
        nl_publishing = 0;
    }
    if (s != NL_NATS_OK) {
        r->counts.dropped_offline += count;
        return;
    }
    if (nl_write_out(link)) /* the socket took part of it: rn_nats_run writes the rest */
        nl_wake(link);
    r->counts.messages_out++;
    r->counts.bytes_out += (int64_t)len;
    r->counts.datagrams_out += count;
}

/* A batch from another node, holding the group's lock: to every member but the tap in C,
 * or (rate limits, members not yet proven, the fast path off) to the relay logic. */
static void nl_deliver(rn_nats_route *r, const unsigned char *data, size_t len)
{
    rn_relay_group *g = r->g;
    rn_nats_counts *c = &r->counts;
    const unsigned char *body;
    size_t size;
    c->messages_in++;
    c->bytes_in += (int64_t)len;
    if (len < r->magic_len || len > RN_NATS_MAX_BATCH ||
        memcmp(data, r->magic, r->magic_len) != 0) {
        c->bad_batches++;
        return;
    }
    body = data + r->magic_len;
    size = len - r->magic_len;
    if (g->members > 0 && !g->throttled) {
        int32_t n = 0, entries = 0;
        int j;
        long sent;
        for (j = 0; j < g->members; j++)
            if (j != g->tap)
                g->picks[n++] = j;
        sent = rn_fanout_packed(r->fd, body, size, g->picks, n, g->ip_be, g->port_be,
                                g->members, g->key, &entries);
        if (sent < 0) {
            c->bad_batches++;
            return;
        }
        c->datagrams_in += entries;
        g->datagrams_out += sent;
        if (entries > 0)
            g->bytes_out += sent * (int64_t)((size - 2 * (size_t)entries) / (size_t)entries);
        g->send_failed += (int64_t)entries * n - sent;
        return;
    }
    {
        uint32_t ip;
        uint16_t port;
        unsigned char *b = (unsigned char *)&ip; /* 127.0.0.1, network order */
        b[0] = 127;
        b[1] = 0;
        b[2] = 0;
        b[3] = 1;
        b = (unsigned char *)&port;
        b[0] = (unsigned char)(r->tap_port >> 8);
        b[1] = (unsigned char)(r->tap_port & 0xFF);
        if (rn_fanout_send(r->fd, data, len, &ip, &port, NULL, 1) == 1)
            c->handed_over++;
        else
            c->bad_batches++;
    }
}

/* Destroy the delivered messages kept (rn_nats_run's thread, or after it ended). */
static void nl_spent_free(rn_nats_link *link)
{
    int i;
    for (i = 0; i < link->n_spent; i++)
        nl.msg_destroy(link->spent[i]);
    link->n_spent = 0;
}

/* Keep a delivered message to destroy with others (all at once when full). */
static void nl_spent_keep(rn_nats_link *link, natsMsg *msg)
{
    if (link->n_spent == NL_SPENT_MAX)
        nl_spent_free(link);
    if (link->n_spent == 0)
        link->spent_since = rn_relay_now();
    link->spent[link->n_spent++] = msg;
}

/* How many messages the client has read so far. */
static uint64_t nl_messages_read(rn_nats_link *link)
{
    uint64_t in_msgs = link->in_msgs;
    if (nl.get_stats(link->nc, link->stats) == NL_NATS_OK)
        nl.stats_counts(link->stats, &in_msgs, NULL, NULL, NULL, NULL);
    return in_msgs;
}

/* The `arrived` messages the last read left in the routes' subscriptions, to their groups.
 * Routes that had some move to the front, so that with many groups a read looks at the busy
 * ones only; all are looked at when some cannot be found (a message for a route just closed,
 * or one the client dropped). */
static void nl_deliver_pending(rn_nats_link *link, uint64_t arrived)
{
    int i, busy = 0;
    rn_relay_lock_acquire(link->routes_lock);
    for (i = 0; i < link->n_routes && arrived > 0; i++) {
        rn_nats_route *r = link->routes[i];
        int msgs = 0;
        natsMsg *msg;
        if (nl.get_pending(r->sub, &msgs, NULL) != NL_NATS_OK || msgs <= 0)
            continue;
        while (msgs-- > 0 && nl.next_msg(&msg, r->sub, 0) == NL_NATS_OK) {
            int len = nl.msg_len(msg);
            if (len >= 0) {
                rn_relay_lock_acquire(r->lock);
                nl_deliver(r, (const unsigned char *)nl.msg_data(msg), (size_t)len);
                rn_relay_lock_release(r->lock);
            }
            nl_spent_keep(link, msg);
            if (arrived > 0)
                arrived--;
        }
        link->routes[i] = link->routes[busy];
        link->routes[busy++] = r;
    }
    rn_relay_lock_release(link->routes_lock);
}

/* Wait until the wake socket or the connection's socket (for what the client wants) is
 * ready: 0 with the connection socket's readable/writable flags set; -1 when the wait
 * failed; -2 when the connection's socket is no longer one (closed under us). */
static int nl_wait(rn_nats_link *link, natsSock fd, int want_read, int want_write, int *readable,
                   int *writable)
{
    char drain[64];
    int woken;
#ifdef _WIN32
    fd_set rd, wr;
    FD_ZERO(&rd);
    FD_ZERO(&wr);
    FD_SET(link->wake, &rd);
    if (want_read)
        FD_SET(fd, &rd);
    if (want_write)
        FD_SET(fd, &wr);
    if (select(0, &rd, &wr, NULL, NULL) == SOCKET_ERROR)
        return WSAGetLastError() == WSAENOTSOCK ? -2 : -1;
    woken = FD_ISSET(link->wake, &rd);
    *readable = want_read && FD_ISSET(fd, &rd);
    *writable = want_write && FD_ISSET(fd, &wr);
#else
    struct pollfd p[2];
    nfds_t n = 1;
    p[0].fd = link->wake;
    p[0].events = POLLIN;
    p[0].revents = 0;
    if (want_read || want_write) {
        p[1].fd = fd;
        p[1].events = (short)((want_read ? POLLIN : 0) | (want_write ? POLLOUT : 0));
        p[1].revents = 0;
        n = 2;
    }
    if (poll(p, n, -1) < 0)
        return -1;
    if (n == 2 && (p[1].revents & POLLNVAL))
        return -2;
    woken = p[0].revents != 0;
    *readable = n == 2 && (p[1].revents & (POLLIN | POLLHUP | POLLERR));
    *writable = n == 2 && (p[1].revents & POLLOUT);
#endif
    if (woken)
        while (recv(link->wake, drain, sizeof drain, 0) > 0)
            ;
    return 0;
}

void rn_nats_run(rn_nats_link *link)
{
    for (;;) {
        natsSock fd;
        int has_fd, want_read, want_write, readable = 0, writable = 0;
        rn_relay_lock_acquire(link->lock);
        if (link->stopping) {
            rn_relay_lock_release(link->lock);
            return;
        }
        fd = link->fd;
        has_fd = link->has_fd;
        want_read = has_fd && link->want_read;
        want_write = has_fd && link->want_write;
        rn_relay_lock_release(link->lock);
        switch (nl_wait(link, fd, want_read, want_write, &readable, &writable)) {
        case 0:
            break;
        case -2: /* wait for the client to attach its next socket */
            rn_relay_lock_acquire(link->lock);
            if (link->has_fd && link->fd == fd)
                link->has_fd = 0;
            rn_relay_lock_release(link->lock);
            continue;
        default:
            continue;
        }
        if (readable) {
            uint64_t read_before = link->in_msgs;
            nl.process_read(link->nc);
            link->in_msgs = nl_messages_read(link);
            if (link->in_msgs != read_before)
                nl_deliver_pending(link, link->in_msgs - read_before);
        }
        if (link->n_spent > 0 && rn_relay_now() - link->spent_since >= NL_SPENT_AGE)
            nl_spent_free(link);
        if (writable)
            nl_write_out(link);
    }
}

void rn_nats_close(rn_nats_link *link)
{
    if (link == NULL)
        return;
    nl.close(link->nc);
    rn_relay_lock_acquire(link->lock);
    link->stopping = 1;
    rn_relay_lock_release(link->lock);
    nl_wake(link);
}

void rn_nats_free(rn_nats_link *link)
{
    if (link == NULL)
        return;
    nl_spent_free(link);
    nl.destroy(link->nc);
    nl_link_free(link);
}

int rn_nats_route_open(rn_nats_link *link, const char *subject, const unsigned char *magic,
                       size_t magic_len, rn_relay_group *g, rn_relay_lock *lock, intptr_t fd,
                       uint16_t tap_port, rn_nats_route **out, char *err, size_t errlen)
{
    rn_nats_route *r;
    natsStatus s;
    *out = NULL;
    if (strlen(subject) >= sizeof r->subject || magic_len > sizeof r->magic ||
        g->out_head != magic_len || g->outbox == NULL) {
        if (err != NULL && errlen > 0)
            snprintf(err, errlen, "bad route (subject, magic or outbox)");
        return -1;
    }
    r = (rn_nats_route *)calloc(1, sizeof *r);
    if (r == NULL)
        goto no_memory;
    r->link = link;
    r->g = g;
    r->lock = lock;
    r->fd = fd;
    r->tap_port = tap_port;
    memcpy(r->magic, magic, magic_len);
    r->magic_len = magic_len;
    strcpy(r->subject, subject);
    rn_relay_lock_acquire(link->routes_lock);
    if (link->n_routes == link->cap_routes) {
        int cap = link->cap_routes ? 2 * link->cap_routes : 8;
        rn_nats_route **grown =
            (rn_nats_route **)realloc(link->routes, (size_t)cap * sizeof *grown);
        if (grown == NULL) {
            rn_relay_lock_release(link->routes_lock);
            free(r);
            goto no_memory;
        }
        link->routes = grown;
        link->cap_routes = cap;
    }
    s = nl.subscribe_sync(&r->sub, link->nc, r->subject);
    if (s == NL_NATS_OK) /* no limit on messages, 64 MB waiting at most */
        s = nl.set_pending_limits(r->sub, -1, 64 << 20);
    if (s != NL_NATS_OK) {
        rn_relay_lock_release(link->routes_lock);
        nl_error(err, errlen, "subscribe", s);
        if (r->sub != NULL) {
            nl.unsubscribe(r->sub);
            nl.sub_destroy(r->sub);
        }
        free(r);
        return -1;
    }
    link->routes[link->n_routes++] = r;
    rn_relay_lock_release(link->routes_lock);
    rn_relay_lock_acquire(lock);
    g->publish_ctx = r;
    g->publish = nl_publish;
    rn_relay_lock_release(lock);
    *out = r;
    return 0;
no_memory:
    if (err != NULL && errlen > 0)
        snprintf(err, errlen, "out of memory");
    return -1;
}

void rn_nats_route_take(rn_nats_route *route, rn_nats_counts *into)
{
    rn_nats_counts *c = &route->counts;
    into->messages_out += c->messages_out;
    into->bytes_out += c->bytes_out;
    into->datagrams_out += c->datagrams_out;
    into->dropped_offline += c->dropped_offline;
    into->messages_in += c->messages_in;
    into->bytes_in += c->bytes_in;
    into->datagrams_in += c->datagrams_in;
    into->bad_batches += c->bad_batches;
    into->handed_over += c->handed_over;
    memset(c, 0, sizeof *c);
}

void rn_nats_route_close(rn_nats_route *route)
{
    rn_nats_link *link = route->link;
    int i;
    rn_relay_lock_acquire(link->routes_lock); /* no delivery is using the group after this */
    for (i = 0; i < link->n_routes; i++)
        if (link->routes[i] == route) {
            link->routes[i] = link->routes[--link->n_routes];
            break;
        }
    rn_relay_lock_release(link->routes_lock);
    rn_relay_lock_acquire(route->lock);
    rn_relay_tap_flush(route->g);
    route->g->publish = NULL;
    route->g->publish_ctx = NULL;
    rn_relay_lock_release(route->lock);
    nl.unsubscribe(route->sub);
    nl.sub_destroy(route->sub);
    free(route);
}
