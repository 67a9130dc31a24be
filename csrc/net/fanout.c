/* Batched UDP fan-out for the animation relay; see fanout.h. */
#if defined(__linux__) && !defined(_GNU_SOURCE)
#define _GNU_SOURCE /* sendmmsg, recvmmsg */
#endif
#if defined(__APPLE__) && !defined(_DARWIN_C_SOURCE)
#define _DARWIN_C_SOURCE /* MSG_DONTWAIT next to clock_gettime */
#endif
#if !defined(_WIN32) && !defined(_GNU_SOURCE) && !defined(_POSIX_C_SOURCE)
#define _POSIX_C_SOURCE 200809L /* clock_gettime, poll under -std=c99 */
#endif

#include "fanout.h"

#include "_wire.h"

#include <errno.h>
#include <stdlib.h>
#include <string.h>

#ifdef _WIN32
#include <winsock2.h>
#include <ws2tcpip.h>
typedef SOCKET rn_socket;
typedef int rn_socklen;
#define RN_LAST_ERROR() WSAGetLastError()
#define RN_WOULD_BLOCK(e) ((e) == WSAEWOULDBLOCK)
#else
#include <arpa/inet.h>
#include <netinet/in.h>
#include <poll.h>
#include <sys/socket.h>
#include <sys/types.h>
typedef int rn_socket;
typedef socklen_t rn_socklen;
#define RN_LAST_ERROR() errno
#define RN_WOULD_BLOCK(e) ((e) == EAGAIN || (e) == EWOULDBLOCK)
#endif

#define RN_SEND_CHUNK 64   /* messages per sendmmsg call */
#define RN_BATCH_CHUNK 256 /* messages per sendmmsg call of rn_fanout_batch */

static void rn_fill_addr(struct sockaddr_in *sa, uint32_t ip_be, uint16_t port_be)
{
    memset(sa, 0, sizeof *sa);
    sa->sin_family = AF_INET;
    sa->sin_addr.s_addr = ip_be;
    sa->sin_port = port_be;
}

#ifdef __linux__

int rn_fanout_send(intptr_t fd, const unsigned char *data, size_t len,
                   const uint32_t *ip_be, const uint16_t *port_be,
                   const int32_t *idx, int n)
{
    struct sockaddr_in addrs[RN_SEND_CHUNK];
    struct mmsghdr msgs[RN_SEND_CHUNK];
    struct iovec iov;
    int done = 0;

    iov.iov_base = (void *)data;
    iov.iov_len = len;
    while (done < n) {
        int chunk = n - done < RN_SEND_CHUNK ? n - done : RN_SEND_CHUNK;
        int i, sent = 0;
        memset(msgs, 0, sizeof(struct mmsghdr) * (size_t)chunk);
        for (i = 0; i < chunk; i++) {
            int k = idx ? idx[done + i] : done + i;
            rn_fill_addr(&addrs[i], ip_be[k], port_be[k]);
            msgs[i].msg_hdr.msg_name = &addrs[i];
            msgs[i].msg_hdr.msg_namelen = sizeof addrs[i];
            msgs[i].msg_hdr.msg_iov = &iov;
            msgs[i].msg_hdr.msg_iovlen = 1;
        }
        while (sent < chunk) {
            int r = sendmmsg((int)fd, msgs + sent, (unsigned int)(chunk - sent), MSG_DONTWAIT);
            if (r < 0) {
                if (errno == EINTR)
                    continue;
                if (done + sent > 0)
                    return done + sent;
                return -errno;
            }
            if (r == 0)
                return done + sent;
            sent += r;
        }
        done += chunk;
    }
    return done;
}

static long rn_batch_flush(intptr_t fd, struct mmsghdr *msgs, const int *owner, int n,
                           int32_t *failed)
{
    long sent = 0;
    int at = 0;

    while (at < n) {
        int r = sendmmsg((int)fd, msgs + at, (unsigned int)(n - at), MSG_DONTWAIT);
        if (r < 0 && errno == EINTR)
            continue;
        if (r <= 0) { /* this message failed: skip it, keep the others */
            if (failed)
                failed[owner[at]]++;
            at++;
            continue;
        }
        sent += r;
        at += r;
    }
    return sent;
}

long rn_fanout_batch(intptr_t fd, void **data, const size_t *len, int32_t **idx,
                     const int32_t *count, int items, const uint32_t *ip_be,
                     const uint16_t *port_be, int lo, int hi, int32_t *failed)
{
    struct sockaddr_in addrs[RN_BATCH_CHUNK];
    struct mmsghdr msgs[RN_BATCH_CHUNK];
    struct iovec iovs[RN_BATCH_CHUNK];
    int owner[RN_BATCH_CHUNK];
    long sent = 0;
    int j, m = 0;

    for (j = 0; j < items; j++) {
        int i;
        if (failed)
            failed[j] = 0;
        for (i = 0; i < count[j]; i++) {
            int k = idx[j] ? idx[j][i] : i;
            if (k < lo || k >= hi)
                continue;
            if (m == RN_BATCH_CHUNK) {
                sent += rn_batch_flush(fd, msgs, owner, m, failed);
                m = 0;
            }
            rn_fill_addr(&addrs[m], ip_be[k], port_be[k]);
            iovs[m].iov_base = data[j];
            iovs[m].iov_len = len[j];
            memset(&msgs[m], 0, sizeof msgs[m]);
            msgs[m].msg_hdr.msg_name = &addrs[m];
            msgs[m].msg_hdr.msg_namelen = sizeof addrs[m];
            msgs[m].msg_hdr.msg_iov = &iovs[m];
            msgs[m].msg_hdr.msg_iovlen = 1;
            owner[m] = j;
            m++;
        }
    }
    if (m > 0)
        sent += rn_batch_flush(fd, msgs, owner, m, failed);
    return sent;
}

int rn_recv_batch(intptr_t fd, unsigned char *buf, size_t slot, int max,
                  int32_t *lens, uint32_t *ip_be, uint16_t *port_be)
{
    struct sockaddr_in addrs[RN_FANOUT_BATCH];
    struct mmsghdr msgs[RN_FANOUT_BATCH];
    struct iovec iovs[RN_FANOUT_BATCH];
    int i, r;

    if (max > RN_FANOUT_BATCH)
        max = RN_FANOUT_BATCH;
    if (max <= 0)
        return 0;
    memset(msgs, 0, sizeof(struct mmsghdr) * (size_t)max);
    for (i = 0; i < max; i++) {
        iovs[i].iov_base = buf + (size_t)i * slot;
        iovs[i].iov_len = slot;
        msgs[i].msg_hdr.msg_name = &addrs[i];
        msgs[i].msg_hdr.msg_namelen = sizeof addrs[i];
        msgs[i].msg_hdr.msg_iov = &iovs[i];
        msgs[i].msg_hdr.msg_iovlen = 1;
    }
    do {
        r = recvmmsg((int)fd, msgs, (unsigned int)max, MSG_DONTWAIT, NULL);
    } while (r < 0 && errno == EINTR);
    if (r < 0)
        return (errno == EAGAIN || errno == EWOULDBLOCK) ? 0 : -errno;
    for (i = 0; i < r; i++) {
        lens[i] = (msgs[i].msg_hdr.msg_flags & MSG_TRUNC) ? -1 : (int32_t)msgs[i].msg_len;
        ip_be[i] = addrs[i].sin_addr.s_addr;
        port_be[i] = addrs[i].sin_port;
    }
    return r;
}

#else /* plain loop: macOS, BSD, Windows */

int rn_fanout_send(intptr_t fd, const unsigned char *data, size_t len,
                   const uint32_t *ip_be, const uint16_t *port_be,
                   const int32_t *idx, int n)
{
    struct sockaddr_in sa;
    int i, done = 0;

    for (i = 0; i < n; i++) {
        int k = idx ? idx[i] : i;
        rn_fill_addr(&sa, ip_be[k], port_be[k]);
        if (sendto((rn_socket)fd, (const char *)data, (int)len, 0, (struct sockaddr *)&sa,
                   (rn_socklen)sizeof sa) < 0) {
            int e = RN_LAST_ERROR();
            if (done == 0 && !RN_WOULD_BLOCK(e))
                return -e;
            continue;
        }
        done++;
    }
    return done;
}

long rn_fanout_batch(intptr_t fd, void **data, const size_t *len, int32_t **idx,
                     const int32_t *count, int items, const uint32_t *ip_be,
                     const uint16_t *port_be, int lo, int hi, int32_t *failed)
{
    struct sockaddr_in sa;
    long sent = 0;
    int i, j;

    for (j = 0; j < items; j++) {
        if (failed)
            failed[j] = 0;
        for (i = 0; i < count[j]; i++) {
            int k = idx[j] ? idx[j][i] : i;
            if (k < lo || k >= hi)
                continue;
            rn_fill_addr(&sa, ip_be[k], port_be[k]);
            if (sendto((rn_socket)fd, (const char *)data[j], (int)len[j], 0,
                       (struct sockaddr *)&sa, (rn_socklen)sizeof sa) < 0) {
                if (failed)
                    failed[j]++;
                continue;
            }
            sent++;
        }
    }
    return sent;
}

int rn_recv_batch(intptr_t fd, unsigned char *buf, size_t slot, int max,
                  int32_t *lens, uint32_t *ip_be, uint16_t *port_be)
{
    int i;

    if (max > RN_FANOUT_BATCH)
        max = RN_FANOUT_BATCH;
    for (i = 0; i < max; i++) {
        struct sockaddr_in sa;
        char *at = (char *)buf + (size_t)i * slot;
        int r;
#ifdef _WIN32
        rn_socklen salen = (rn_socklen)sizeof sa;
        r = recvfrom((rn_socket)fd, at, (int)slot, 0, (struct sockaddr *)&sa, &salen);
        if (r < 0 && RN_LAST_ERROR() == WSAEMSGSIZE)
            r = -2; /* truncated */
#else
        struct msghdr msg;
        struct iovec iov;
        iov.iov_base = at;
        iov.iov_len = slot;
        memset(&msg, 0, sizeof msg);
        msg.msg_name = &sa;
        msg.msg_namelen = sizeof sa;
        msg.msg_iov = &iov;
        msg.msg_iovlen = 1;
        r = (int)recvmsg((rn_socket)fd, &msg, MSG_DONTWAIT);
        if (r >= 0 && (msg.msg_flags & MSG_TRUNC))
            r = -2;
#endif
        if (r == -2) {
            lens[i] = -1;
        } else if (r < 0) {
            int e = RN_LAST_ERROR();
            if (RN_WOULD_BLOCK(e) || i > 0)
                break;
            return -e;
        } else {
            lens[i] = r;
        }
        ip_be[i] = sa.sin_addr.s_addr;
        port_be[i] = sa.sin_port;
    }
    return i;
}

#endif

long rn_fanout_packed(intptr_t fd, const unsigned char *body, size_t len, int32_t *idx,
                      int32_t count, const uint32_t *ip_be, const uint16_t *port_be,
                      int table_n, const unsigned char *key, int32_t *entries)
{
    void *data[RN_FANOUT_BATCH];
    size_t lens[RN_FANOUT_BATCH];
    int32_t *idxs[RN_FANOUT_BATCH];
    int32_t counts[RN_FANOUT_BATCH];
    size_t at = 0;
    int32_t k = 0;
    long sent = 0;
    int m = 0;

    while (at < len) { /* the whole body first: a bad one sends nothing */
        size_t n;
        if (at + 2 > len)
            return -1;
        n = ((size_t)body[at] << 8) | body[at + 1];
        if (at + 2 + n > len || n < RN_WIRE_HEADER_SIZE || n > RN_FANOUT_SLOT)
            return -1;
        if (key != NULL &&
            memcmp(body + at + 2 + RN_WIRE_OFF_KEY, key, RN_WIRE_KEY_LENGTH) != 0)
            return -1;
        at += 2 + n;
        k++;
    }
    *entries = k;
    for (at = 0; at < len;) {
        size_t n = ((size_t)body[at] << 8) | body[at + 1];
        data[m] = (void *)(body + at + 2);
        lens[m] = n;
        idxs[m] = idx;
        counts[m] = count;
        at += 2 + n;
        if (++m == RN_FANOUT_BATCH || at >= len) {
            sent += rn_fanout_batch(fd, data, lens, idxs, counts, m, ip_be, port_be, 0, table_n,
                                    NULL);
            m = 0;
        }
    }
    return sent;
}

/* Wait up to timeout_us for fd to be readable: >0 readable, 0 not, <0 error. Microseconds
 * on Linux and Windows; elsewhere rounded up to milliseconds. */
static int rn_wait_readable(intptr_t fd, long timeout_us)
{
#ifdef _WIN32
    fd_set set;
    struct timeval tv;
    FD_ZERO(&set);
    FD_SET((rn_socket)fd, &set);
    tv.tv_sec = timeout_us / 1000000;
    tv.tv_usec = timeout_us % 1000000;
    return select(0, &set, NULL, NULL, &tv);
#else
    struct pollfd p;
    int r;
    p.fd = (int)fd;
    p.events = POLLIN;
    p.revents = 0;
    do {
#ifdef __linux__
        struct timespec ts;
        ts.tv_sec = timeout_us / 1000000;
        ts.tv_nsec = (timeout_us % 1000000) * 1000;
        r = ppoll(&p, 1, &ts, NULL);
#else
        r = poll(&p, 1, (int)((timeout_us + 999) / 1000));
#endif
    } while (r < 0 && errno == EINTR);
    return r;
#endif
}

static double rn_now_us(void)
{
    return (double)rn_wire_now_ns() / 1e3; /* the wire's one clock */
}

int rn_recv_wait(intptr_t fd, unsigned char *buf, size_t slot, int max, int32_t *lens,
                 uint32_t *ip_be, uint16_t *port_be, int spin_us, int timeout_ms)
{
    return rn_recv_wait_us(fd, buf, slot, max, lens, ip_be, port_be, spin_us,
                           (long)timeout_ms * 1000);
}

int rn_recv_wait_us(intptr_t fd, unsigned char *buf, size_t slot, int max, int32_t *lens,
                    uint32_t *ip_be, uint16_t *port_be, int spin_us, long timeout_us)
{
    int r = rn_recv_batch(fd, buf, slot, max, lens, ip_be, port_be);
    if (r != 0)
        return r;
    if (spin_us > 0) {
        double until = rn_now_us() + spin_us;
        do {
            r = rn_recv_batch(fd, buf, slot, max, lens, ip_be, port_be);
            if (r != 0)
                return r;
        } while (rn_now_us() < until);
    }
    r = rn_wait_readable(fd, timeout_us);
    if (r <= 0)
        return r < 0 ? -RN_LAST_ERROR() : 0;
    return rn_recv_batch(fd, buf, slot, max, lens, ip_be, port_be);
}

long rn_forward_loop(intptr_t fd, const uint32_t *ip_be, const uint16_t *port_be, int n,
                     long limit, int idle_ms, long *sent)
{
    unsigned char *buf = (unsigned char *)malloc((size_t)RN_FANOUT_BATCH * RN_FANOUT_SLOT);
    int32_t lens[RN_FANOUT_BATCH];
    uint32_t ips[RN_FANOUT_BATCH];
    uint16_t ports[RN_FANOUT_BATCH];
    long received = 0, out = 0;

    if (buf == NULL)
        return -ENOMEM;

    while (received < limit) {
        int i, r = rn_recv_batch(fd, buf, RN_FANOUT_SLOT, RN_FANOUT_BATCH, lens, ips, ports);
        if (r < 0)
            break;
        if (r == 0) {
            if (rn_wait_readable(fd, (long)idle_ms * 1000) <= 0)
                break;
            continue;
        }
        for (i = 0; i < r; i++) {
            int s;
            if (lens[i] < 0)
                continue;
            s = rn_fanout_send(fd, buf + (size_t)i * RN_FANOUT_SLOT, (size_t)lens[i], ip_be,
                               port_be, NULL, n);
            if (s > 0)
                out += s;
        }
        received += r;
    }
    free(buf);
    *sent = out;
    return received;
}
