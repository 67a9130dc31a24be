/* The relay's TRANSFER fast path; see relay_path.h. */
#include "relay_path.h"

#include <string.h>

#include "fanout.h"

/* Header offsets (RINIONS_SPEC.md Appendix A; rinions/formats.py HDR_OFF_*). */
#define RP_OFF_COM 0
#define RP_OFF_KEY 4
#define RP_OFF_UUID 21
#define RP_OFF_PORT 58
#define RP_HEADER_SIZE 64
#define RP_TRANSFER 0x04

/* The UUID field up to its NUL, lower case, NUL padded (relay_state._uuid_key). */
static void rp_uuid_key(const unsigned char *field, unsigned char *key)
{
    int i, end = 0;
    memset(key, 0, RN_RELAY_UUID_LENGTH);
    for (i = 0; i < RN_RELAY_UUID_LENGTH && !end; i++) {
        unsigned char ch = field[i];
        if (ch == 0)
            end = 1;
        else
            key[i] = (ch >= 'A' && ch <= 'Z') ? (unsigned char)(ch - 'A' + 'a') : ch;
    }
}

/* The registrant that sent d from ip_be, or -1 (not registered, or its UUID differs). */
static int rp_sender(const rn_relay_group *g, const unsigned char *d, uint32_t ip_be)
{
    uint16_t port_be;
    int k;
    memcpy(&port_be, d + RP_OFF_PORT, 2); /* network order, as port_be[] holds it */
    for (k = 0; k < g->members; k++) {
        const unsigned char *uuid = d + RP_OFF_UUID;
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
        if (len < RP_HEADER_SIZE || d[RP_OFF_COM] != RP_TRANSFER ||
            memcmp(d + RP_OFF_KEY, g->key, RN_RELAY_KEY_LENGTH) != 0)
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
