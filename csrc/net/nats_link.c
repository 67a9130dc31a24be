/* Relay nodes' NATS data link in C; see nats_link.h. */
#include "nats_link.h"

#include <stdbool.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fanout.h"

#ifdef _WIN32
#include <windows.h>
#else
#include <dlfcn.h>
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
typedef int natsStatus;     /* an enum: NATS_OK is 0 */
typedef int natsConnStatus; /* an enum */
typedef void (*natsMsgHandler)(natsConnection *nc, natsSubscription *sub, natsMsg *msg,
                               void *closure);
typedef void (*natsOnCompleteCB)(void *closure);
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
    natsStatus (*options_use_global_delivery)(natsOptions *opts, bool global);
    void (*options_destroy)(natsOptions *opts);
    natsStatus (*connect)(natsConnection **nc, natsOptions *opts);
    natsConnStatus (*status)(natsConnection *nc);
    void (*close)(natsConnection *nc);
    void (*destroy)(natsConnection *nc);
    natsStatus (*publish)(natsConnection *nc, const char *subject, const void *data, int len);
    natsStatus (*subscribe)(natsSubscription **sub, natsConnection *nc, const char *subject,
                            natsMsgHandler cb, void *closure);
    natsStatus (*set_pending_limits)(natsSubscription *sub, int msgs, int bytes);
    natsStatus (*set_on_complete)(natsSubscription *sub, natsOnCompleteCB cb, void *closure);
    natsStatus (*unsubscribe)(natsSubscription *sub);
    void (*sub_destroy)(natsSubscription *sub);
    const char *(*msg_data)(const natsMsg *msg);
    int (*msg_len)(const natsMsg *msg);
    void (*msg_destroy)(natsMsg *msg);
    const char *(*status_text)(natsStatus s);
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
    nl.options_use_global_delivery = natsOptions_UseGlobalMessageDelivery;
    nl.options_destroy = natsOptions_Destroy;
    nl.connect = natsConnection_Connect;
    nl.status = natsConnection_Status;
    nl.close = natsConnection_Close;
    nl.destroy = natsConnection_Destroy;
    nl.publish = natsConnection_Publish;
    nl.subscribe = natsConnection_Subscribe;
    nl.set_pending_limits = natsSubscription_SetPendingLimits;
    nl.set_on_complete = natsSubscription_SetOnCompleteCB;
    nl.unsubscribe = natsSubscription_Unsubscribe;
    nl.sub_destroy = natsSubscription_Destroy;
    nl.msg_data = natsMsg_GetData;
    nl.msg_len = natsMsg_GetDataLength;
    nl.msg_destroy = natsMsg_Destroy;
    nl.status_text = natsStatus_GetText;
}
#endif

struct rn_nats_link {
    natsConnection *nc;
};

struct rn_nats_route {
    rn_nats_link *link;
    natsSubscription *sub;
    rn_relay_lock *guard; /* guards `g`: held while a delivery uses the group */
    rn_relay_group *g;    /* NULL once closed */
    rn_relay_lock *lock;  /* the group's */
    intptr_t fd;
    uint16_t tap_port;
    unsigned char magic[8];
    size_t magic_len;
    rn_nats_counts counts; /* under the group's lock */
    char subject[128];
};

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
        {"natsOptions_UseGlobalMessageDelivery", offsetof(nl_table, options_use_global_delivery)},
        {"natsOptions_Destroy", offsetof(nl_table, options_destroy)},
        {"natsConnection_Connect", offsetof(nl_table, connect)},
        {"natsConnection_Status", offsetof(nl_table, status)},
        {"natsConnection_Close", offsetof(nl_table, close)},
        {"natsConnection_Destroy", offsetof(nl_table, destroy)},
        {"natsConnection_Publish", offsetof(nl_table, publish)},
        {"natsConnection_Subscribe", offsetof(nl_table, subscribe)},
        {"natsSubscription_SetPendingLimits", offsetof(nl_table, set_pending_limits)},
        {"natsSubscription_SetOnCompleteCB", offsetof(nl_table, set_on_complete)},
        {"natsSubscription_Unsubscribe", offsetof(nl_table, unsubscribe)},
        {"natsSubscription_Destroy", offsetof(nl_table, sub_destroy)},
        {"natsMsg_GetData", offsetof(nl_table, msg_data)},
        {"natsMsg_GetDataLength", offsetof(nl_table, msg_len)},
        {"natsMsg_Destroy", offsetof(nl_table, msg_destroy)},
        {"natsStatus_GetText", offsetof(nl_table, status_text)},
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

int rn_nats_connect(const char *url, const char *name, rn_nats_link **out, char *err,
                    size_t errlen)
{
    natsOptions *opts = NULL;
    natsConnection *nc = NULL;
    natsStatus s;
    rn_nats_link *link;
    *out = NULL;
    if (!nl_loaded) {
        if (err != NULL && errlen > 0)
            snprintf(err, errlen, "the NATS C client is not loaded");
        return -1;
    }
    s = nl.options_create(&opts);
    if (s != NL_NATS_OK) {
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
    if (s == NL_NATS_OK) /* one delivery thread for every group, not one each */
        s = nl.options_use_global_delivery(opts, true);
    if (s == NL_NATS_OK)
        s = nl.connect(&nc, opts);
    nl.options_destroy(opts);
    if (s != NL_NATS_OK) {
        nl_error(err, errlen, "connect", s);
        return -1;
    }
    link = (rn_nats_link *)calloc(1, sizeof *link);
    if (link == NULL) {
        nl.destroy(nc);
        if (err != NULL && errlen > 0)
            snprintf(err, errlen, "out of memory");
        return -1;
    }
    link->nc = nc;
    *out = link;
    return 0;
}

int rn_nats_connected(rn_nats_link *link)
{
    return link != NULL && nl.status(link->nc) == NL_CONN_STATUS_CONNECTED;
}

void rn_nats_close(rn_nats_link *link)
{
    if (link == NULL)
        return;
    nl.close(link->nc);
    nl.destroy(link->nc);
    free(link);
}

/* g->publish: one batch into the route's subject (the data-port thread or the relay logic,
 * holding the group's lock). While NATS is away the batch is dropped and counted: stale
 * frames are no use later, and local members never wait for NATS. */
static void nl_publish(void *ctx, const unsigned char *batch, size_t len, int32_t count)
{
    rn_nats_route *r = (rn_nats_route *)ctx;
    if (nl.status(r->link->nc) != NL_CONN_STATUS_CONNECTED ||
        nl.publish(r->link->nc, r->subject, batch, (int)len) != NL_NATS_OK) {
        r->counts.dropped_offline += count;
        return;
    }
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
    const unsigned char *body = data + r->magic_len;
    size_t size = len - r->magic_len;
    c->messages_in++;
    c->bytes_in += (int64_t)len;
    if (len < r->magic_len || memcmp(data, r->magic, r->magic_len) != 0) {
        c->bad_batches++;
        return;
    }
    if (g->members > 0 && !g->throttled) {
        int32_t n = 0, entries = 0;
        int j;
        long sent;
        for (j = 0; j < g->members; j++)
            if (j != g->tap)
                g->picks[n++] = j;
        sent = rn_fanout_packed(r->fd, body, size, g->picks, n, g->ip_be, g->port_be,
                                g->members, &entries);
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
        if (len <= 65507 && rn_fanout_send(r->fd, data, len, &ip, &port, NULL, 1) == 1)
            c->handed_over++;
        else
            c->bad_batches++;
    }
}

static void nl_on_msg(natsConnection *nc, natsSubscription *sub, natsMsg *msg, void *closure)
{
    rn_nats_route *r = (rn_nats_route *)closure;
    const unsigned char *data = (const unsigned char *)nl.msg_data(msg);
    int len = nl.msg_len(msg);
    (void)nc;
    (void)sub;
    rn_relay_lock_acquire(r->guard);
    if (r->g != NULL && len >= 0) {
        rn_relay_lock_acquire(r->lock);
        nl_deliver(r, data, (size_t)len);
        rn_relay_lock_release(r->lock);
    }
    rn_relay_lock_release(r->guard);
    nl.msg_destroy(msg);
}

static void nl_route_free(void *closure)
{
    rn_nats_route *r = (rn_nats_route *)closure;
    rn_relay_lock_destroy(r->guard);
    free(r);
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
    if (r == NULL || rn_relay_lock_create(&r->guard) != 0) {
        free(r);
        if (err != NULL && errlen > 0)
            snprintf(err, errlen, "out of memory");
        return -1;
    }
    r->link = link;
    r->g = g;
    r->lock = lock;
    r->fd = fd;
    r->tap_port = tap_port;
    memcpy(r->magic, magic, magic_len);
    r->magic_len = magic_len;
    strcpy(r->subject, subject);
    rn_relay_lock_acquire(lock);
    g->publish_ctx = r;
    g->publish = nl_publish;
    rn_relay_lock_release(lock);
    s = nl.subscribe(&r->sub, link->nc, r->subject, nl_on_msg, r);
    if (s == NL_NATS_OK)
        s = nl.set_on_complete(r->sub, nl_route_free, r);
    if (s == NL_NATS_OK) /* no limit on messages, 64 MB waiting at most */
        s = nl.set_pending_limits(r->sub, -1, 64 << 20);
    if (s != NL_NATS_OK) {
        nl_error(err, errlen, "subscribe", s);
        rn_relay_lock_acquire(lock);
        g->publish = NULL;
        g->publish_ctx = NULL;
        rn_relay_lock_release(lock);
        if (r->sub != NULL) { /* the completion callback frees r when it was set */
            rn_relay_lock_acquire(r->guard);
            r->g = NULL;
            rn_relay_lock_release(r->guard);
            nl.unsubscribe(r->sub);
            nl.sub_destroy(r->sub);
        } else {
            nl_route_free(r);
        }
        return -1;
    }
    *out = r;
    return 0;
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
    rn_relay_group *g;
    natsSubscription *sub = route->sub;
    rn_relay_lock_acquire(route->guard); /* no delivery is using the group after this */
    g = route->g;
    route->g = NULL;
    rn_relay_lock_release(route->guard);
    if (g != NULL) {
        rn_relay_lock_acquire(route->lock);
        rn_relay_tap_flush(g);
        g->publish = NULL;
        g->publish_ctx = NULL;
        rn_relay_lock_release(route->lock);
    }
    nl.unsubscribe(sub);
    nl.sub_destroy(sub); /* the completion callback frees the route */
}
