/* The network client's receive path; see net_rx.h. */
#if defined(__linux__) && !defined(_GNU_SOURCE)
#define _GNU_SOURCE
#endif
#if !defined(_WIN32) && !defined(_GNU_SOURCE) && !defined(_POSIX_C_SOURCE)
#define _POSIX_C_SOURCE 200809L /* clock_gettime under -std=c99 */
#endif

#include "net_rx.h"

#include <errno.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "_wire.h"
#include "fanout.h"
#include "wire_codec.h"

#ifdef _WIN32
#include <winsock2.h>
#define RX_ECONNRESET WSAECONNRESET /* Windows reports a UDP port unreachable so */
#else
#define RX_ECONNRESET ECONNRESET
#endif

#define RX_BATCH 32
#define RX_ROT_MIN 0.5     /* a rotation record's quaternion length, at least ... */
#define RX_ROT_MAX 2.0     /* ... and at most (then normalised); else the record is dropped */
#define RX_POS_LIMIT 1000.0 /* m: a position coordinate beyond this drops the record */
#define RX_TICK_NS 8000000 /* the playout clock's period (playout.h PO_TICK_S) */
#define RX_MAX_RECORDS ((RN_RX_SLOT - RN_WIRE_HEADER_SIZE) / (RN_WIRE_RECORD_HEAD + RN_WIRE_POS_BYTES))

typedef struct rx_remote {
    char key[RN_WIRE_UUID_LENGTH];  /* the UUID field in lower case */
    char text[RN_WIRE_UUID_LENGTH + 1]; /* as first seen, for the index */
    int key_len;
    int channel; /* 0: slot unused */
    int last_msec;
    int64_t last_accepted_ns;
    rn_playout *playout;
} rx_remote;

typedef struct rx_refused {
    char key[RN_WIRE_UUID_LENGTH];
    int key_len; /* 0: slot unused */
    int64_t at_ns;
} rx_refused;

struct rn_rx {
    rj_set *shm;
    int resync_ms;
    int64_t resync_after_ns, retry_full_after_ns;
    uint32_t relay_ip;
    uint16_t relay_port;
    unsigned char key[RN_WIRE_KEY_LENGTH]; /* lower case, NUL padded */
    char own[RN_WIRE_UUID_LENGTH];
    int own_len;
    int observe;
    int hand_over; /* 1: TRANSFERs go to the caller too (authenticated sessions) */
    int64_t release_after_ns;  /* 0: channels are never freed for silence */
    int any_buffering;         /* a channel is shown from its buffer: the clock ticks */
    int64_t next_tick_ns;      /* 0: not scheduled */
    uint16_t tick_flags[RN_WIRE_JOINT_COUNT];
    double tick_positions[RN_WIRE_JOINT_COUNT * 3];
    double tick_rotations[RN_WIRE_JOINT_COUNT * 4];
    rx_remote remotes[RN_RX_REMOTES];
    rx_refused refused[RN_RX_REFUSED];
    /* the last frame published */
    uint16_t flags[RN_WIRE_JOINT_COUNT];
    double positions[RN_WIRE_JOINT_COUNT * 3];
    double rotations[RN_WIRE_JOINT_COUNT * 4];
    int last_channel, last_msec;
    char last_uuid[RN_WIRE_UUID_LENGTH + 1];
    /* decoded records of one datagram */
    uint16_t numbers[RX_MAX_RECORDS], modes[RX_MAX_RECORDS];
    double rec_pos[RX_MAX_RECORDS * 3], rec_rot[RX_MAX_RECORDS * 4];
    /* one receive batch, kept across calls */
    unsigned char *buf;
    int32_t lens[RX_BATCH];
    uint32_t ips[RX_BATCH];
    uint16_t ports[RX_BATCH];
    int count, next;
    rn_rx_counters c;
};

/* The UUID field cut at its first NUL and at len, folded into key (NUL padded); its length. */
static int rx_key(const char *uuid, size_t len, char *key)
{
    return rn_wire_uuid_key(uuid, len, key);
}

static rx_remote *rx_find(const rn_rx *rx, const char *key, int len)
{
    int i;
    for (i = 0; i < RN_RX_REMOTES; i++) {
        const rx_remote *r = &rx->remotes[i];
        if (r->channel != 0 && r->key_len == len && memcmp(r->key, key, (size_t)len) == 0)
            return (rx_remote *)r;
    }
    return NULL;
}

static rx_refused *rx_find_refused(const rn_rx *rx, const char *key, int len)
{
    int i;
    for (i = 0; i < RN_RX_REFUSED; i++) {
        const rx_refused *r = &rx->refused[i];
        if (r->key_len == len && memcmp(r->key, key, (size_t)len) == 0)
            return (rx_refused *)r;
    }
    return NULL;
}

static void rx_remember_refused(rn_rx *rx, const char *key, int len, int64_t now)
{
    rx_refused *slot = rx_find_refused(rx, key, len);
    int i;
    if (slot == NULL) { /* a free slot, else the oldest */
        slot = &rx->refused[0];
        for (i = 0; i < RN_RX_REFUSED && slot->key_len != 0; i++) {
            rx_refused *r = &rx->refused[i];
            if (r->key_len == 0 || r->at_ns < slot->at_ns)
                slot = r;
        }
    }
    memcpy(slot->key, key, (size_t)len);
    slot->key_len = len;
    slot->at_ns = now;
}

/* Printable ASCII of the UUID length (client_channels._text). */
static int rx_valid_text(const char *uuid, int len)
{
    int i;
    if (len != RN_WIRE_UUID_LENGTH)
        return 0;
    for (i = 0; i < len; i++)
        if ((unsigned char)uuid[i] < 0x20 || (unsigned char)uuid[i] > 0x7e)
            return 0;
    return 1;
}

static int rx_is_newer(const rn_rx *rx, const rx_remote *r, int msec, int64_t now)
{
    int step = rn_wire_minute_delta(msec, r->last_msec);
    if (step > 0)
        return 1;
    return step < -rx->resync_ms || now - r->last_accepted_ns > rx->resync_after_ns;
}

/* A new remote's channel; the scratch frame is its first frame. NULL with *code set. */
static rx_remote *rx_allocate(rn_rx *rx, const char *key, int len, const char *uuid, int msec,
                              int64_t now, int *code)
{
    rx_refused *refused = rx_find_refused(rx, key, len);
    char text[RN_WIRE_UUID_LENGTH + 1];
    rx_remote *slot = NULL;
    int i, ch;

    if (refused != NULL && now - refused->at_ns < rx->retry_full_after_ns) {
        *code = RN_RX_CHANNELS_FULL;
        return NULL;
    }
    if (!rx_valid_text(uuid, len)) {
        *code = RN_RX_BAD_UUID;
        return NULL;
    }
    memcpy(text, uuid, (size_t)len);
    text[len] = '\0';
    ch = rj_allocate_channel_with(rx->shm, text, rx->flags, rx->positions, rx->rotations);
    if (ch == RJ_EFULL) {
        rx_remember_refused(rx, key, len, now);
        *code = RN_RX_CHANNELS_FULL;
        return NULL;
    }
    if (ch == RJ_EUUID) {
        *code = RN_RX_BAD_UUID;
        return NULL;
    }
    if (ch < 0) {
        *code = RN_RX_SHM_ERROR;
        return NULL;
    }
    for (i = 0; i < RN_RX_REMOTES; i++) {
        rx_remote *r = &rx->remotes[i];
        if (r->channel == ch) { /* an entry whose slot someone else cleared */
            slot = r;
            break;
        }
        if (r->channel == 0 && slot == NULL)
            slot = r;
    }
    if (slot == NULL) { /* cannot happen: at most 21 network channels */
        *code = RN_RX_SHM_ERROR;
        return NULL;
    }
    if (refused != NULL)
        refused->key_len = 0;
    memcpy(slot->key, key, (size_t)len);
    slot->key_len = len;
    memcpy(slot->text, text, sizeof text);
    slot->channel = ch;
    slot->last_msec = msec;
    slot->last_accepted_ns = now;
    return slot;
}

/* A record may reach shared memory: a rotation of sane length (into *length), positions
 * within the limit. Only the slots its mode writes are looked at; a drop is counted. */
static int rx_record_sane(rn_rx *rx, uint16_t mode, const double *pos, const double *rot,
                          double *length)
{
    *length = 1.0;
    if (mode & RN_WIRE_ROTATION) {
        double n = sqrt(rot[0] * rot[0] + rot[1] * rot[1] + rot[2] * rot[2] + rot[3] * rot[3]);
        *length = n;
        if (!(n >= RX_ROT_MIN && n <= RX_ROT_MAX)) {
            rx->c.absurd_rotation++;
            return 0;
        }
    }
    if (mode & RN_WIRE_POSITION) {
        int k;
        for (k = 0; k < 3; k++)
            if (!(fabs(pos[k]) <= RX_POS_LIMIT)) {
                rx->c.absurd_position++;
                return 0;
            }
    }
    return 1;
}

/* The record's quaternion divided by its length (1 when the mode writes no rotation). */
static void rx_normalised(const double *rot, double length, double *out)
{
    int k;
    for (k = 0; k < 4; k++)
        out[k] = rot[k] / length;
}

void rn_rx_get_limits(rn_rx_limits *out)
{
    if (out == NULL)
        return;
    out->rot_min = RX_ROT_MIN;
    out->rot_max = RX_ROT_MAX;
    out->pos_limit = RX_POS_LIMIT;
}

/* The shared rule of rn_rx_write and TRANSFER: records k < count are in rx's arrays. */
static int rx_write_records(rn_rx *rx, const char *uuid, size_t uuid_len, int msec,
                            const uint16_t *numbers, const uint16_t *modes,
                            const double *positions, const double *rotations, int count,
                            int64_t now, int minute_now)
{
    char key[RN_WIRE_UUID_LENGTH];
    int len = rx_key(uuid, uuid_len, key);
    rx_remote *remote = rx_find(rx, key, len);
    int k, code = 0, kept = 0, fresh = 0, delay;
    double length;

    if (count <= 0)
        return RN_RX_EMPTY;
    if (remote != NULL && !rx_is_newer(rx, remote, msec, now))
        return RN_RX_STALE;
    memset(rx->flags, 0, sizeof rx->flags);
    for (k = 0; k < count; k++) { /* a repeated joint ends as its last record says */
        int j = numbers[k];
        if (j >= RN_WIRE_JOINT_COUNT) /* rn_wire_decode_joints never yields one */
            continue;
        if (!rx_record_sane(rx, modes[k], &positions[3 * k], &rotations[4 * k], &length))
            continue;
        kept++;
        rx->flags[j] = modes[k];
        memcpy(&rx->positions[3 * j], &positions[3 * k], 3 * sizeof(double));
        rx_normalised(&rotations[4 * k], length, &rx->rotations[4 * j]);
    }
    if (kept == 0)
        return RN_RX_EMPTY;
    if (remote == NULL) {
        remote = rx_allocate(rx, key, len, uuid, msec, now, &code);
        if (remote == NULL)
            return code;
        fresh = 1;
    }
    remote->last_msec = msec;
    remote->last_accepted_ns = now;
    if (fresh)
        rn_playout_reset(remote->playout);
    if (minute_now < 0)
        minute_now = rn_wire_minute_clock();
    delay = ((minute_now - msec) % RN_WIRE_MINUTE + RN_WIRE_MINUTE) % RN_WIRE_MINUTE;
    rn_playout_push(remote->playout, (double)now / 1e9, msec, rx->flags, rx->positions,
                    rx->rotations, 1, (double)delay);
    if (rn_playout_update(remote->playout, (double)now / 1e9))
        rx->any_buffering = 1; /* the playout clock writes it (rn_rx_tick) */
    else if (rj_publish(rx->shm, remote->channel, rx->flags, rx->positions, rx->rotations) < 0)
        return RN_RX_SHM_ERROR;
    rx->last_channel = remote->channel;
    rx->last_msec = msec;
    memcpy(rx->last_uuid, remote->text, sizeof rx->last_uuid);
    return remote->channel;
}

int rn_rx_create(rn_rx **out, rj_set *shm, int resync_ms, int64_t resync_after_ns,
                 int64_t retry_full_after_ns)
{
    rn_rx *rx;
    int i;
    if (out == NULL || shm == NULL)
        return RJ_EINVAL;
    *out = NULL;
    rx = (rn_rx *)calloc(1, sizeof *rx);
    if (rx == NULL)
        return RJ_ESYS;
    rx->buf = (unsigned char *)malloc((size_t)RX_BATCH * RN_RX_SLOT);
    if (rx->buf == NULL) {
        free(rx);
        return RJ_ESYS;
    }
    for (i = 0; i < RN_RX_REMOTES; i++) {
        rx->remotes[i].playout = rn_playout_new(RN_PO_AUTO, 0.0);
        if (rx->remotes[i].playout == NULL) {
            rn_rx_destroy(rx);
            return RJ_ESYS;
        }
    }
    rx->shm = shm;
    rx->resync_ms = resync_ms;
    rx->resync_after_ns = resync_after_ns;
    rx->retry_full_after_ns = retry_full_after_ns;
    rx->c.rtt_ms = -1;
    *out = rx;
    return RJ_OK;
}

void rn_rx_destroy(rn_rx *rx)
{
    int i;
    if (rx == NULL)
        return;
    for (i = 0; i < RN_RX_REMOTES; i++)
        rn_playout_free(rx->remotes[i].playout);
    free(rx->buf);
    free(rx);
}

int rn_rx_set_session(rn_rx *rx, uint32_t relay_ip_be, uint16_t relay_port_be,
                      const char *key, size_t key_len, const char *own_uuid, size_t uuid_len)
{
    size_t i;
    if (rx == NULL || key == NULL || own_uuid == NULL || key_len > RN_WIRE_KEY_LENGTH)
        return RJ_EINVAL;
    rx->relay_ip = relay_ip_be;
    rx->relay_port = relay_port_be;
    memset(rx->key, 0, sizeof rx->key);
    for (i = 0; i < key_len; i++)
        rx->key[i] = rn_wire_fold((unsigned char)key[i]);
    rx->own_len = rx_key(own_uuid, uuid_len, rx->own);
    rx->count = rx->next = 0; /* datagrams of an earlier session are not ours */
    return RJ_OK;
}

void rn_rx_observe(rn_rx *rx, int on)
{
    if (rx != NULL)
        rx->observe = on != 0;
}

void rn_rx_hand_over(rn_rx *rx, int on)
{
    if (rx != NULL)
        rx->hand_over = on != 0;
}

void rn_rx_configure(rn_rx *rx, int playout_kind, double fixed_ms, int64_t release_after_ns)
{
    int i;
    if (rx == NULL)
        return;
    for (i = 0; i < RN_RX_REMOTES; i++)
        rn_playout_set_mode(rx->remotes[i].playout, playout_kind, fixed_ms);
    rx->release_after_ns = release_after_ns > 0 ? release_after_ns : 0;
}

int rn_rx_tick(rn_rx *rx, int64_t now_ns)
{
    double t = (double)now_ns / 1e9;
    int i, written = 0, any = 0;
    if (rx == NULL)
        return RN_RX_SHM_ERROR;
    for (i = 0; i < RN_RX_REMOTES; i++) {
        rx_remote *r = &rx->remotes[i];
        if (r->channel == 0 || !rn_playout_update(r->playout, t))
            continue;
        any = 1;
        if (!rn_playout_frame_at(r->playout, t, rx->tick_flags, rx->tick_positions,
                                 rx->tick_rotations))
            continue;
        if (rj_publish(rx->shm, r->channel, rx->tick_flags, rx->tick_positions,
                       rx->tick_rotations) < 0)
            return RN_RX_SHM_ERROR;
        written++;
    }
    rx->any_buffering = any;
    rx->c.played += written;
    return written;
}

/* Forget remote r and clear its index slot and channel; the channel, or RJ_*. */
static int rx_release(rn_rx *rx, rx_remote *r)
{
    char text[RN_WIRE_UUID_LENGTH + 1];
    int ch;
    memcpy(text, r->text, sizeof text);
    r->channel = 0;
    rn_playout_reset(r->playout);
    ch = rj_release_uuid(rx->shm, text);
    return ch == RJ_ENOTFOUND ? 0 : ch;
}

int rn_rx_expire(rn_rx *rx, int64_t now_ns)
{
    int i, n = 0;
    if (rx == NULL || rx->release_after_ns <= 0)
        return 0;
    for (i = 0; i < RN_RX_REMOTES; i++) {
        rx_remote *r = &rx->remotes[i];
        if (r->channel != 0 && now_ns - r->last_accepted_ns > rx->release_after_ns) {
            rx_release(rx, r);
            rx->c.idle_released++;
            n++;
        }
    }
    return n;
}

int rn_rx_remote_figures(const rn_rx *rx, int i, char *uuid_out, rn_playout_figures *out)
{
    const rx_remote *r;
    if (rx == NULL || i < 0 || i >= RN_RX_REMOTES)
        return 0;
    r = &rx->remotes[i];
    if (r->channel == 0 || !rn_playout_has_frames(r->playout))
        return 0;
    if (uuid_out != NULL)
        memcpy(uuid_out, r->text, sizeof r->text);
    rn_playout_get_figures(r->playout, out);
    return r->channel;
}

static int rx_key_matches(const rn_rx *rx, const unsigned char *field)
{
    int i;
    for (i = 0; i < RN_WIRE_KEY_LENGTH; i++)
        if (rn_wire_fold(field[i]) != rx->key[i])
            return 0;
    return 1;
}

static void rx_count_decode_error(rn_rx_counters *c, int code)
{
    switch (code) {
    case RN_WIRE_E_NUM_TOO_LARGE: c->num_too_large++; break;
    case RN_WIRE_E_RECORD_PAST_END: c->record_past_end++; break;
    case RN_WIRE_E_BAD_MODE: c->bad_mode++; break;
    case RN_WIRE_E_BAD_JOINT: c->bad_joint++; break;
    case RN_WIRE_E_NON_FINITE: c->non_finite++; break;
    default: c->runt++; break;
    }
}

/* One received datagram: RN_RX_IDLE when handled here, else what rn_rx_poll returns. */
static int rx_handle(rn_rx *rx, int i, unsigned char *out, size_t cap, int32_t *out_len)
{
    const unsigned char *d = rx->buf + (size_t)i * RN_RX_SLOT;
    int32_t len = rx->lens[i];
    rn_rx_counters *c = &rx->c;
    int64_t now;
    const char *uuid;
    int msec, num, count, own, r;
    char key[RN_WIRE_UUID_LENGTH];

    if (rx->ips[i] != rx->relay_ip || rx->ports[i] != rx->relay_port) {
        c->foreign_address++;
        return RN_RX_IDLE;
    }
    if (len < 0) {
        c->too_long++;
        return RN_RX_IDLE;
    }
    if (len < RN_WIRE_HEADER_SIZE) {
        c->runt++;
        return RN_RX_IDLE;
    }
    if (!rx_key_matches(rx, d + RN_WIRE_OFF_KEY)) {
        c->wrong_key++;
        return RN_RX_IDLE;
    }
    now = rn_wire_now_ns();
    c->datagrams++;
    c->bytes += len;
    c->last_rx_ns = now;
    if (d[RN_WIRE_OFF_COM] != RN_WIRE_CMD_TRANSFER || rx->hand_over) {
        if (out == NULL || cap < (size_t)len)
            return RN_RX_IDLE;
        memcpy(out, d, (size_t)len);
        *out_len = len;
        return RN_RX_OTHER;
    }
    msec = (int)rn_wire_rd16be(d + RN_WIRE_OFF_MSEC);
    num = (int)rn_wire_rd16be(d + RN_WIRE_OFF_NUM);
    count = rn_wire_decode_joints(d, (size_t)len, num, RX_MAX_RECORDS, rx->numbers, rx->modes,
                                  rx->rec_pos, rx->rec_rot);
    if (count < 0) {
        rx_count_decode_error(c, count);
        return RN_RX_IDLE;
    }
    if (count == 0) {
        c->empty++;
        return RN_RX_IDLE;
    }
    uuid = (const char *)d + RN_WIRE_OFF_UUID;
    own = rx_key(uuid, RN_WIRE_UUID_LENGTH, key);
    if (own == rx->own_len && memcmp(key, rx->own, (size_t)own) == 0) {
        c->rtt_ms = ((rn_wire_minute_clock() - msec) % RN_WIRE_MINUTE + RN_WIRE_MINUTE) % RN_WIRE_MINUTE;
        c->own_echoes++;
    }
    r = rx_write_records(rx, uuid, RN_WIRE_UUID_LENGTH, msec, rx->numbers, rx->modes,
                         rx->rec_pos, rx->rec_rot, count, now, -1);
    switch (r) {
    case RN_RX_EMPTY: c->empty++; return RN_RX_IDLE;
    case RN_RX_STALE: c->stale++; return RN_RX_IDLE;
    case RN_RX_CHANNELS_FULL: c->channels_full++; return RN_RX_IDLE;
    case RN_RX_BAD_UUID: c->bad_uuid++; return RN_RX_IDLE;
    case RN_RX_SHM_ERROR: c->shm_error++; return RN_RX_IDLE;
    default: break;
    }
    c->published++;
    return rx->observe ? RN_RX_PUBLISHED : RN_RX_IDLE;
}

int rn_rx_poll(rn_rx *rx, intptr_t fd, int timeout_ms, unsigned char *out, size_t cap,
               int32_t *out_len)
{
    int64_t deadline;
    if (rx == NULL)
        return -EINVAL;
    deadline = rn_wire_now_ns() + (int64_t)(timeout_ms > 0 ? timeout_ms : 0) * 1000000;
    for (;;) {
        int64_t left, wait, now;
        int r;
        while (rx->next < rx->count) {
            r = rx_handle(rx, rx->next++, out, cap, out_len);
            if (r != RN_RX_IDLE)
                return r;
        }
        rx->count = rx->next = 0;
        now = rn_wire_now_ns();
        wait = left = deadline - now;
        if (rx->any_buffering) { /* the playout clock: buffered channels every tick */
            if (rx->next_tick_ns == 0)
                rx->next_tick_ns = now;
            if (now >= rx->next_tick_ns) {
                if (rn_rx_tick(rx, now) == RN_RX_SHM_ERROR)
                    rx->c.shm_error++;
                rx->next_tick_ns += RX_TICK_NS;
                if (rx->next_tick_ns < now) /* fell behind (a loaded machine): no burst */
                    rx->next_tick_ns = now + RX_TICK_NS;
            }
            if (rx->next_tick_ns - now < wait)
                wait = rx->next_tick_ns - now;
        } else {
            rx->next_tick_ns = 0;
        }
        if (left <= 0)
            return RN_RX_IDLE;
        r = rn_recv_wait(fd, rx->buf, RN_RX_SLOT, RX_BATCH, rx->lens, rx->ips, rx->ports, 0,
                         (int)((wait + 999999) / 1000000));
        if (r == -ECONNREFUSED || r == -EINTR || r == -RX_ECONNRESET)
            continue; /* ICMP after an ALIVE to a closed port: nothing lost */
        if (r < 0)
            return r;
        rx->count = r;
    }
}

int rn_rx_write(rn_rx *rx, const char *uuid, size_t uuid_len, int msec,
                const uint16_t *numbers, const uint16_t *modes, const double *positions,
                const double *rotations, int count, int64_t now_ns, int minute_now)
{
    if (rx == NULL || uuid == NULL || (count > 0 && (numbers == NULL || modes == NULL ||
                                                     positions == NULL || rotations == NULL)))
        return RN_RX_SHM_ERROR;
    return rx_write_records(rx, uuid, uuid_len, msec, numbers, modes, positions, rotations,
                            count, now_ns, minute_now);
}

int rn_rx_delete(rn_rx *rx, const char *uuid, size_t uuid_len)
{
    char key[RN_WIRE_UUID_LENGTH], text[RN_WIRE_UUID_LENGTH + 1];
    int len, ch, n;
    rx_remote *remote;
    rx_refused *refused;

    if (rx == NULL || uuid == NULL)
        return RJ_EINVAL;
    len = rx_key(uuid, uuid_len, key);
    refused = rx_find_refused(rx, key, len);
    if (refused != NULL)
        refused->key_len = 0;
    remote = rx_find(rx, key, len);
    if (remote != NULL)
        return rx_release(rx, remote);
    n = rx_key(uuid, uuid_len, text); /* lower case: the index compares without case */
    if (!rx_valid_text(uuid, n))
        return 0;
    memcpy(text, uuid, (size_t)n);
    text[n] = '\0';
    ch = rj_release_uuid(rx->shm, text);
    return ch == RJ_ENOTFOUND ? 0 : ch;
}

int rn_rx_clear(rn_rx *rx)
{
    int i;
    if (rx == NULL)
        return RJ_EINVAL;
    for (i = 0; i < RN_RX_REMOTES; i++) {
        rx_remote *r = &rx->remotes[i];
        rn_playout *p = r->playout;
        memset(r, 0, sizeof *r);
        r->playout = p;
        rn_playout_reset(p);
    }
    rx->any_buffering = 0;
    memset(rx->refused, 0, sizeof rx->refused);
    rx->last_channel = 0;
    return rj_clear_network(rx->shm);
}

int rn_rx_channel_of(const rn_rx *rx, const char *uuid, size_t uuid_len)
{
    char key[RN_WIRE_UUID_LENGTH];
    const rx_remote *remote;
    if (rx == NULL || uuid == NULL)
        return 0;
    remote = rx_find(rx, key, rx_key(uuid, uuid_len, key));
    return remote == NULL ? 0 : remote->channel;
}

int rn_rx_channels_in_use(const rn_rx *rx)
{
    int i, n = 0;
    if (rx == NULL)
        return 0;
    for (i = 0; i < RN_RX_REMOTES; i++)
        n += rx->remotes[i].channel != 0;
    return n;
}

void rn_rx_get_counters(const rn_rx *rx, rn_rx_counters *out)
{
    if (rx != NULL && out != NULL)
        *out = rx->c;
}

int rn_rx_last(const rn_rx *rx, char *uuid_out, int *msec)
{
    if (rx == NULL)
        return 0;
    if (uuid_out != NULL)
        memcpy(uuid_out, rx->last_uuid, sizeof rx->last_uuid);
    if (msec != NULL)
        *msec = rx->last_msec;
    return rx->last_channel;
}

uint16_t *rn_rx_scratch_flags(rn_rx *rx) { return rx == NULL ? NULL : rx->flags; }
double *rn_rx_scratch_positions(rn_rx *rx) { return rx == NULL ? NULL : rx->positions; }
double *rn_rx_scratch_rotations(rn_rx *rx) { return rx == NULL ? NULL : rx->rotations; }
