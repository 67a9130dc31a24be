/* The benchmarks' load generator in C (Linux): a paced feeder and a timed receiver whose own
 * cost stays small beside the relays they measure. Built by batched_load.py with cffi on
 * first use; not part of the package.
 *
 * The feeder wakes at fixed ticks (absolute, so its rate does not drift) and sends every
 * datagram then due, stamped (CLOCK_REALTIME) just before it leaves: runs of one size as one
 * UDP_SEGMENT send (the kernel cuts them into the same datagrams), else one sendmmsg.
 * The receiver drains its socket with recvmmsg and takes each datagram's arrival time from
 * the kernel (SO_TIMESTAMPNS: when it reached the socket, also CLOCK_REALTIME), so it may
 * wake seldom: its own wake-up is neither in the figures nor competing with the relays for
 * a core at the moment they forward. */
#ifndef _GNU_SOURCE
#define _GNU_SOURCE
#endif
#include <errno.h>
#include <netinet/in.h>
#include <netinet/udp.h>
#include <poll.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>

#ifndef UDP_SEGMENT
#define UDP_SEGMENT 103
#endif

#define LD_CHUNK 64 /* datagrams per send (the kernel's UDP_SEGMENT limit) */
#define LD_BATCH 256 /* datagrams per recvmmsg */
#define LD_SLOT 2048

static int64_t ld_now_ns(clockid_t clock)
{
    struct timespec t;
    clock_gettime(clock, &t);
    return (int64_t)t.tv_sec * 1000000000 + t.tv_nsec;
}

/* One send of data[0..n), all to to[0] or (spread) datagram i to to[i]: to one address as
 * segments when all but the last have the first's size and the kernel takes them (*gso
 * cleared when it does not), else sendmmsg. The datagrams sent (the first ones), or -1 when
 * the socket had room for none. */
static int ld_send(int fd, const struct sockaddr_in *to, int spread, unsigned char *const *data,
                   const int32_t *len, int n, int *gso)
{
    int i, same = 1;
    for (i = 1; i < n - 1; i++)
        same &= len[i] == len[0];
    if (*gso && !spread && n > 1 && same && len[n - 1] <= len[0]) {
        struct iovec iov[LD_CHUNK];
        char control[CMSG_SPACE(sizeof(uint16_t))];
        struct msghdr m;
        struct cmsghdr *c;
        uint16_t size = (uint16_t)len[0];
        memset(&m, 0, sizeof m);
        memset(control, 0, sizeof control);
        for (i = 0; i < n; i++) {
            iov[i].iov_base = data[i];
            iov[i].iov_len = (size_t)len[i];
        }
        m.msg_name = (void *)to;
        m.msg_namelen = sizeof *to;
        m.msg_iov = iov;
        m.msg_iovlen = (size_t)n;
        m.msg_control = control;
        m.msg_controllen = sizeof control;
        c = CMSG_FIRSTHDR(&m);
        c->cmsg_level = SOL_UDP;
        c->cmsg_type = UDP_SEGMENT;
        c->cmsg_len = CMSG_LEN(sizeof size);
        memcpy(CMSG_DATA(c), &size, sizeof size);
        if (sendmsg(fd, &m, 0) >= 0)
            return n;
        if (errno == EAGAIN || errno == ENOBUFS)
            return -1;
        *gso = 0; /* no UDP_SEGMENT here: sendmmsg from now on */
    }
    {
        struct mmsghdr mm[LD_CHUNK];
        struct iovec iov[LD_CHUNK];
        int r;
        memset(mm, 0, sizeof mm);
        for (i = 0; i < n; i++) {
            iov[i].iov_base = data[i];
            iov[i].iov_len = (size_t)len[i];
            mm[i].msg_hdr.msg_name = (void *)&to[spread ? i : 0];
            mm[i].msg_hdr.msg_namelen = sizeof *to;
            mm[i].msg_hdr.msg_iov = &iov[i];
            mm[i].msg_hdr.msg_iovlen = 1;
        }
        r = sendmmsg(fd, mm, (unsigned)n, 0);
        return r > 0 ? r : -1; /* part of them: the rest go in the next send */
    }
}

/* Send count datagrams, data[i % n_data] to address i % n_dest of ip_be/port_be (as many
 * groups' members send at once), at rate/s, waking every tick_ns; stamps (may be NULL) gets
 * datagram i's send time. A full send buffer is waited out. The seconds it took. */
double ld_feed(int fd, const uint32_t *ip_be, const uint16_t *port_be, int n_dest,
               unsigned char *const *data, const int32_t *len, int n_data, long count,
               double rate, long tick_ns, int64_t *stamps)
{
    struct sockaddr_in to[LD_CHUNK];
    unsigned char *chunk[LD_CHUNK];
    int32_t sizes[LD_CHUNK];
    int gso = 1, spread = n_dest > 1;
    long i = 0;
    int64_t start = ld_now_ns(CLOCK_MONOTONIC), tick = start;
    memset(to, 0, sizeof to);
    to[0].sin_family = AF_INET;
    to[0].sin_addr.s_addr = ip_be[0];
    to[0].sin_port = port_be[0];
    while (i < count) {
        long due = (long)((double)(ld_now_ns(CLOCK_MONOTONIC) - start) * 1e-9 * rate) + 1;
        if (due > count)
            due = count;
        while (i < due) {
            int k = due - i < LD_CHUNK ? (int)(due - i) : LD_CHUNK, j, sent;
            int64_t at;
            for (j = 0; j < k; j++) {
                chunk[j] = data[(i + j) % n_data];
                sizes[j] = len[(i + j) % n_data];
                if (spread) {
                    to[j].sin_family = AF_INET;
                    to[j].sin_addr.s_addr = ip_be[(i + j) % n_dest];
                    to[j].sin_port = port_be[(i + j) % n_dest];
                }
            }
            at = ld_now_ns(CLOCK_REALTIME);
            sent = ld_send(fd, to, spread, chunk, sizes, k, &gso);
            if (sent < 0) { /* no room: wait for some, send the whole chunk again */
                struct pollfd p;
                p.fd = fd;
                p.events = POLLOUT;
                poll(&p, 1, 1);
                continue;
            }
            if (stamps != NULL)
                for (j = 0; j < sent; j++)
                    stamps[i + j] = at;
            i += sent;
        }
        if (i < count) {
            struct timespec t;
            tick += tick_ns;
            t.tv_sec = (time_t)(tick / 1000000000);
            t.tv_nsec = (long)(tick % 1000000000);
            while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &t, NULL) == EINTR)
                ;
        }
    }
    return (double)(ld_now_ns(CLOCK_MONOTONIC) - start) * 1e-9;
}

/* mm[0..LD_BATCH) cleared, each receiving into its slot of buf. */
static void ld_slots(struct mmsghdr *mm, struct iovec *iov, unsigned char (*buf)[LD_SLOT])
{
    int i;
    memset(mm, 0, sizeof(struct mmsghdr) * LD_BATCH);
    for (i = 0; i < LD_BATCH; i++) {
        iov[i].iov_base = buf[i];
        iov[i].iov_len = LD_SLOT;
        mm[i].msg_hdr.msg_iov = &iov[i];
        mm[i].msg_hdr.msg_iovlen = 1;
    }
}

/* Receive until count datagrams or quiet_ms of silence, draining the socket every lazy_us.
 * With arrivals (65536 entries, may be NULL), arrivals[seq] = the kernel's arrival time of
 * the datagram whose bytes 2-3 (the msec field) carry seq. Datagrams received; *last = the
 * newest arrival time (CLOCK_REALTIME ns), -errno when the socket failed. */
long ld_receive(int fd, long count, int quiet_ms, long lazy_us, int64_t *arrivals,
                int64_t *last)
{
    unsigned char (*buf)[LD_SLOT] = malloc(sizeof(unsigned char[LD_BATCH][LD_SLOT]));
    char (*control)[CMSG_SPACE(sizeof(struct timespec))] =
        malloc(sizeof(char[LD_BATCH][CMSG_SPACE(sizeof(struct timespec))]));
    struct mmsghdr mm[LD_BATCH];
    struct iovec iov[LD_BATCH];
    long got = 0;
    int on = 1, i;
    *last = 0;
    if (buf == NULL || control == NULL) {
        free(buf);
        free(control);
        return -ENOMEM;
    }
    if (setsockopt(fd, SOL_SOCKET, SO_TIMESTAMPNS, &on, sizeof on) != 0)
        got = -errno;
    while (got >= 0 && got < count) {
        struct pollfd p;
        int r;
        p.fd = fd;
        p.events = POLLIN;
        r = poll(&p, 1, quiet_ms);
        if (r == 0)
            break;
        if (r < 0) {
            if (errno == EINTR)
                continue;
            got = -errno;
            break;
        }
        for (;;) {
            ld_slots(mm, iov, buf);
            for (i = 0; i < LD_BATCH; i++) {
                mm[i].msg_hdr.msg_control = control[i];
                mm[i].msg_hdr.msg_controllen = sizeof control[i];
            }
            r = recvmmsg(fd, mm, LD_BATCH, MSG_DONTWAIT, NULL);
            if (r <= 0)
                break;
            for (i = 0; i < r; i++) {
                struct cmsghdr *c;
                int64_t at = 0;
                for (c = CMSG_FIRSTHDR(&mm[i].msg_hdr); c != NULL;
                     c = CMSG_NXTHDR(&mm[i].msg_hdr, c))
                    if (c->cmsg_level == SOL_SOCKET && c->cmsg_type == SCM_TIMESTAMPNS) {
                        struct timespec t;
                        memcpy(&t, CMSG_DATA(c), sizeof t);
                        at = (int64_t)t.tv_sec * 1000000000 + t.tv_nsec;
                    }
                if (at == 0)
                    at = ld_now_ns(CLOCK_REALTIME);
                if (at > *last)
                    *last = at;
                if (arrivals != NULL && mm[i].msg_len >= 4)
                    arrivals[(buf[i][2] << 8) | buf[i][3]] = at;
            }
            got += r;
            if (r < LD_BATCH)
                break;
        }
        if (lazy_us > 0 && got < count) {
            struct timespec t;
            t.tv_sec = lazy_us / 1000000;
            t.tv_nsec = (lazy_us % 1000000) * 1000;
            nanosleep(&t, NULL);
        }
    }
    free(buf);
    free(control);
    return got;
}

/* The least a path through NATS costs (bench_cluster.py's NATS floor): two minimal NATS
 * clients in C, each one thread on blocking calls, speaking the protocol's text frames
 * (PUB, MSG, PING/PONG) on a connection the caller opened and subscribed. ld_nats_in packs
 * each receive batch into one message as a relay node does: `magic`, then a 2-byte
 * big-endian length before each datagram; with `echo` it then sends each datagram back to
 * its source, as a relay forwards a TRANSFER to its sender too. ld_nats_out sends every
 * datagram of each message (after its first magic_len bytes) to one address, so it may
 * also listen to a node pair's group. Both run until their connection closes: the
 * datagrams forwarded, or -errno. */
#define LD_LINE 160 /* room for one PUB line */

static int ld_write_all(int fd, const char *data, size_t len)
{
    while (len > 0) {
        ssize_t n = send(fd, data, len, MSG_NOSIGNAL);
        if (n < 0) {
            if (errno == EINTR)
                continue;
            return -errno;
        }
        data += n;
        len -= (size_t)n;
    }
    return 0;
}

/* Answer each whole PING line in data[0..len) (the server's keep-alive). */
static int ld_pong(int tcp, const char *data, size_t len)
{
    const char *at = data, *end = data + len;
    while ((at = memmem(at, (size_t)(end - at), "PING\r\n", 6)) != NULL) {
        int r = ld_write_all(tcp, "PONG\r\n", 6);
        if (r < 0)
            return r;
        at += 6;
    }
    return 0;
}

long ld_nats_in(int udp, int tcp, const char *subject, const char *magic, int echo)
{
    struct sockaddr_in from[LD_BATCH];
    size_t room = LD_LINE + (size_t)LD_BATCH * (LD_SLOT + 2) + 2;
    unsigned char (*buf)[LD_SLOT] = malloc(sizeof(unsigned char[LD_BATCH][LD_SLOT]));
    char *out = malloc(room), in[4096];
    struct mmsghdr mm[LD_BATCH];
    struct iovec iov[LD_BATCH];
    long forwarded = 0;
    int i;
    size_t magic_len = strlen(magic);
    if (buf == NULL || out == NULL || strlen(subject) > LD_LINE - 32 || magic_len > 16) {
        free(buf);
        free(out);
        return -EINVAL;
    }
    for (;;) {
        struct pollfd p[2];
        int r;
        p[0].fd = udp;
        p[0].events = POLLIN;
        p[1].fd = tcp;
        p[1].events = POLLIN;
        p[0].revents = p[1].revents = 0;
        if (poll(p, 2, -1) < 0) {
            if (errno == EINTR)
                continue;
            forwarded = -errno;
            break;
        }
        if (p[1].revents) {
            ssize_t n = recv(tcp, in, sizeof in, MSG_DONTWAIT);
            if (n == 0 || (n < 0 && errno != EAGAIN && errno != EINTR))
                break;
            if (n > 0 && (r = ld_pong(tcp, in, (size_t)n)) < 0) {
                forwarded = r;
                break;
            }
        }
        if (!(p[0].revents & POLLIN))
            continue;
        ld_slots(mm, iov, buf);
        for (i = 0; i < LD_BATCH; i++) {
            mm[i].msg_hdr.msg_name = &from[i];
            mm[i].msg_hdr.msg_namelen = sizeof from[i];
        }
        r = recvmmsg(udp, mm, LD_BATCH, MSG_DONTWAIT, NULL);
        if (r > 0) {
            size_t body = magic_len, at;
            int got = r;
            for (i = 0; i < got; i++)
                body += 2 + mm[i].msg_len;
            at = (size_t)snprintf(out, LD_LINE, "PUB %s %zu\r\n", subject, body);
            memcpy(out + at, magic, magic_len);
            at += magic_len;
            for (i = 0; i < got; i++) {
                out[at++] = (char)(mm[i].msg_len >> 8);
                out[at++] = (char)(mm[i].msg_len & 0xFF);
                memcpy(out + at, buf[i], mm[i].msg_len);
                at += mm[i].msg_len;
            }
            out[at++] = '\r';
            out[at++] = '\n';
            if ((r = ld_write_all(tcp, out, at)) < 0) {
                forwarded = r;
                break;
            }
            forwarded += got;
            if (echo) { /* then each back to its sender, as the relay's rule has it */
                for (i = 0; i < got; i++)
                    iov[i].iov_len = mm[i].msg_len;
                (void)sendmmsg(udp, mm, (unsigned)got, 0);
            }
        }
    }
    free(buf);
    free(out);
    return forwarded;
}

/* Send the datagrams packed in one message body to `to`: how many; -1 when malformed. */
static int ld_unpack_send(int udp, const struct sockaddr_in *to, const unsigned char *body,
                          size_t len)
{
    struct mmsghdr mm[LD_BATCH];
    struct iovec iov[LD_BATCH];
    size_t at = 0;
    int n = 0, sent = 0;
    memset(mm, 0, sizeof mm);
    while (at < len) {
        size_t size;
        if (len - at < 2)
            return -1;
        size = ((size_t)body[at] << 8) | body[at + 1];
        if (len - at - 2 < size)
            return -1;
        iov[n].iov_base = (void *)(body + at + 2);
        iov[n].iov_len = size;
        mm[n].msg_hdr.msg_name = (void *)to;
        mm[n].msg_hdr.msg_namelen = sizeof *to;
        mm[n].msg_hdr.msg_iov = &iov[n];
        mm[n].msg_hdr.msg_iovlen = 1;
        at += 2 + size;
        if (++n == LD_BATCH || at == len) {
            int r = sendmmsg(udp, mm, (unsigned)n, 0);
            sent += r > 0 ? r : 0;
            n = 0;
        }
    }
    return sent;
}

long ld_nats_out(int tcp, int udp, uint32_t ip_be, uint16_t port_be, size_t magic_len)
{
    size_t cap = 1 << 20, have = 0;
    char *buf = malloc(cap);
    struct sockaddr_in to;
    long forwarded = 0;
    if (buf == NULL)
        return -ENOMEM;
    memset(&to, 0, sizeof to);
    to.sin_family = AF_INET;
    to.sin_addr.s_addr = ip_be;
    to.sin_port = port_be;
    for (;;) {
        size_t at = 0;
        ssize_t n = recv(tcp, buf + have, cap - have, 0);
        if (n < 0 && errno == EINTR)
            continue;
        if (n <= 0) {
            if (n < 0)
                forwarded = -errno;
            break;
        }
        have += (size_t)n;
        for (;;) { /* each whole frame: MSG <subject> <sid> [reply] <size>\r\n<body>\r\n */
            char *line = buf + at, *eol = memmem(line, have - at, "\r\n", 2), *size_at;
            size_t line_len, size, whole;
            int r;
            if (eol == NULL)
                break;
            line_len = (size_t)(eol - line);
            if (line_len < 4 || memcmp(line, "MSG ", 4) != 0) {
                if (line_len == 4 && memcmp(line, "PING", 4) == 0 &&
                    (r = ld_write_all(tcp, "PONG\r\n", 6)) < 0) {
                    free(buf);
                    return r;
                }
                at += line_len + 2; /* INFO, +OK, PONG */
                continue;
            }
            for (size_at = eol; size_at > line && size_at[-1] != ' '; size_at--)
                ;
            size = (size_t)strtoul(size_at, NULL, 10);
            whole = line_len + 2 + size + 2;
            if (whole > cap) {
                free(buf);
                return -EMSGSIZE;
            }
            if (have - at < whole)
                break;
            r = size < magic_len ? 0 : ld_unpack_send(udp, &to, (const unsigned char *)eol + 2 +
                                                      magic_len, size - magic_len);
            forwarded += r > 0 ? r : 0;
            at += whole;
        }
        memmove(buf, buf + at, have - at);
        have -= at;
    }
    free(buf);
    return forwarded;
}
