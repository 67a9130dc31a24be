/* Strict codec of the UDP joint records; see wire_codec.h. */
#if !defined(_WIN32) && !defined(_GNU_SOURCE) && !defined(_POSIX_C_SOURCE)
#define _POSIX_C_SOURCE 200809L /* clock_gettime (_wire.h) under -std=c99 */
#endif

#include "wire_codec.h"

#include <limits.h>
#include <string.h>

#include "_wire.h"

#define RN_WIRE_HEAD ((size_t)RN_WIRE_RECORD_HEAD)
#define RN_WIRE_MIN_RECORD (RN_WIRE_HEAD + RN_WIRE_POS_BYTES) /* smallest record with data */
#define RN_WIRE_PRESENCE (RN_WIRE_POSITION | RN_WIRE_ROTATION)
#define RN_WIRE_NON_JOINT_BITS (0xFFu & ~(unsigned)RN_WIRE_PRESENCE) /* log-record bits */
#define RN_F32_EXPONENT 0x7F800000u

static unsigned rn_rd16(const unsigned char *p)
{
    return (unsigned)p[0] | ((unsigned)p[1] << 8);
}

static uint32_t rn_rd32(const unsigned char *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) |
           ((uint32_t)p[3] << 24);
}

static void rn_wr16(unsigned char *p, unsigned v)
{
    p[0] = (unsigned char)(v & 0xFFu);
    p[1] = (unsigned char)((v >> 8) & 0xFFu);
}

static void rn_wr32(unsigned char *p, uint32_t v)
{
    p[0] = (unsigned char)(v & 0xFFu);
    p[1] = (unsigned char)((v >> 8) & 0xFFu);
    p[2] = (unsigned char)((v >> 16) & 0xFFu);
    p[3] = (unsigned char)((v >> 24) & 0xFFu);
}

/* Read k little-endian f32 into out (as f64); returns 1 when all are finite. The finite
 * test looks at the exponent bits, so it holds under any floating-point options. */
static int rn_read_floats(const unsigned char *p, int k, double *out)
{
    int finite = 1;
    int i;
    for (i = 0; i < k; i++) {
        uint32_t bits = rn_rd32(p + 4 * i);
        float f;
        if ((bits & RN_F32_EXPONENT) == RN_F32_EXPONENT)
            finite = 0;
        memcpy(&f, &bits, sizeof f);
        out[i] = (double)f;
    }
    return finite;
}

static int rn_floats_finite(const unsigned char *p, int k)
{
    int i;
    for (i = 0; i < k; i++)
        if ((rn_rd32(p + 4 * i) & RN_F32_EXPONENT) == RN_F32_EXPONENT)
            return 0;
    return 1;
}

static void rn_write_floats(unsigned char *p, const double *v, int k)
{
    int i;
    for (i = 0; i < k; i++) {
        float f = (float)v[i]; /* IEEE 754 rounding (Annex F); out of range gives inf */
        uint32_t bits;
        memcpy(&bits, &f, sizeof bits);
        rn_wr32(p + 4 * i, bits);
    }
}

int rn_wire_decode_joints(const unsigned char *data, size_t len, long num, size_t cap,
                          uint16_t *numbers, uint16_t *modes, double *positions,
                          double *rotations)
{
    const int exact = num < 0;
    size_t off = RN_WIRE_HEADER_SIZE;
    size_t count = 0;
    long k = 0;
    int bad_mode = 0, bad_joint = 0, non_finite = 0, full = 0;

    if (data == NULL)
        return RN_WIRE_E_ARGUMENT;
    if (cap && (numbers == NULL || modes == NULL || positions == NULL || rotations == NULL))
        return RN_WIRE_E_ARGUMENT;
    if (len < RN_WIRE_HEADER_SIZE)
        return RN_WIRE_E_RUNT;
    if (cap > (size_t)INT_MAX)
        cap = (size_t)INT_MAX;
    if (exact) {
        if ((len - RN_WIRE_HEADER_SIZE) % RN_WIRE_HEAD)
            return RN_WIRE_E_RECORD_PAST_END; /* not a whole number of 4-byte slots */
    } else if ((unsigned long)num > (len - RN_WIRE_HEADER_SIZE) / RN_WIRE_MIN_RECORD) {
        return RN_WIRE_E_NUM_TOO_LARGE;
    }

    while (exact ? off < len : k < num) {
        const unsigned char *p = data + off;
        unsigned mode, number;
        size_t size;
        int has_pos, has_rot;

        if (len - off < RN_WIRE_HEAD)
            return RN_WIRE_E_RECORD_PAST_END;
        mode = rn_rd16(p);
        has_pos = (mode & RN_WIRE_POSITION) != 0;
        has_rot = (mode & RN_WIRE_ROTATION) != 0;
        size = RN_WIRE_HEAD + (has_pos ? (size_t)RN_WIRE_POS_BYTES : 0) +
               (has_rot ? (size_t)RN_WIRE_ROT_BYTES : 0);
        if (size > len - off)
            return RN_WIRE_E_RECORD_PAST_END; /* the highest-precedence record fault */
        off += size;
        k++;
        /* Keep walking after a fault: a later record may still run past the end. */
        if (bad_mode)
            continue;
        if ((mode & RN_WIRE_NON_JOINT_BITS) || !(mode & RN_WIRE_PRESENCE)) {
            bad_mode = 1;
            continue;
        }
        number = rn_rd16(p + 2);
        if (number >= RN_WIRE_JOINT_COUNT)
            bad_joint = 1;
        if (bad_joint || non_finite || full) {
            if (!bad_joint && !rn_floats_finite(p + RN_WIRE_HEAD, 3 * has_pos + 4 * has_rot))
                non_finite = 1;
            continue;
        }
        if (count >= cap) {
            full = 1;
            if (!rn_floats_finite(p + RN_WIRE_HEAD, 3 * has_pos + 4 * has_rot))
                non_finite = 1;
            continue;
        }
        numbers[count] = (uint16_t)number;
        modes[count] = (uint16_t)mode;
        {
            double *pos = positions + 3 * count;
            double *rot = rotations + 4 * count;
            const unsigned char *f = p + RN_WIRE_HEAD;
            if (has_pos) {
                if (!rn_read_floats(f, 3, pos))
                    non_finite = 1;
                f += RN_WIRE_POS_BYTES;
            } else {
                pos[0] = pos[1] = pos[2] = 0.0;
            }
            if (has_rot) {
                if (!rn_read_floats(f, 4, rot))
                    non_finite = 1;
            } else {
                rot[0] = rot[1] = rot[2] = rot[3] = 0.0;
            }
        }
        count++;
    }
    if (bad_mode)
        return RN_WIRE_E_BAD_MODE;
    if (bad_joint)
        return RN_WIRE_E_BAD_JOINT;
    if (non_finite)
        return RN_WIRE_E_NON_FINITE;
    if (full)
        return RN_WIRE_E_CAPACITY;
    return (int)count;
}

long rn_wire_encode_joints(const uint16_t *flags, const double *positions,
                           const double *rotations, int n, unsigned int keep, int forced_from,
                           unsigned char *out, size_t cap, int *count)
{
    size_t used = 0;
    int records = 0;
    int j;

    if (count != NULL)
        *count = 0;
    if (n < 0 || n > 0x10000)
        return RN_WIRE_E_ARGUMENT;
    if (n > 0 && (flags == NULL || positions == NULL || rotations == NULL || out == NULL))
        return RN_WIRE_E_ARGUMENT;
    for (j = 0; j < n; j++) {
        unsigned mode = ((unsigned)flags[j] & keep & 0xFFFFu) |
                        (j >= forced_from ? (unsigned)RN_WIRE_PRESENCE : 0u);
        int has_pos = (mode & RN_WIRE_POSITION) != 0;
        int has_rot = (mode & RN_WIRE_ROTATION) != 0;
        size_t size;
        unsigned char *p;
        if (!has_pos && !has_rot)
            continue;
        size = RN_WIRE_HEAD + (has_pos ? (size_t)RN_WIRE_POS_BYTES : 0) +
               (has_rot ? (size_t)RN_WIRE_ROT_BYTES : 0);
        if (size > cap - used)
            return RN_WIRE_E_CAPACITY;
        p = out + used;
        rn_wr16(p, mode);
        rn_wr16(p + 2, (unsigned)j);
        p += RN_WIRE_HEAD;
        if (has_pos) {
            rn_write_floats(p, positions + 3 * (size_t)j, 3);
            p += RN_WIRE_POS_BYTES;
        }
        if (has_rot)
            rn_write_floats(p, rotations + 4 * (size_t)j, 4);
        used += size;
        records++;
    }
    if (count != NULL)
        *count = records;
    return (long)used;
}

#define RN_WIRE_ENTRY(name) {#name, (long)(name)}
static const rn_wire_constant rn_wire_table[] = {
    RN_WIRE_ENTRY(RN_WIRE_HEADER_SIZE), RN_WIRE_ENTRY(RN_WIRE_KEY_LENGTH),
    RN_WIRE_ENTRY(RN_WIRE_UUID_LENGTH), RN_WIRE_ENTRY(RN_WIRE_OFF_COM),
    RN_WIRE_ENTRY(RN_WIRE_OFF_REPLY), RN_WIRE_ENTRY(RN_WIRE_OFF_MSEC),
    RN_WIRE_ENTRY(RN_WIRE_OFF_KEY), RN_WIRE_ENTRY(RN_WIRE_OFF_UUID),
    RN_WIRE_ENTRY(RN_WIRE_OFF_PORT), RN_WIRE_ENTRY(RN_WIRE_OFF_NUM),
    RN_WIRE_ENTRY(RN_WIRE_OFF_TSZ), RN_WIRE_ENTRY(RN_WIRE_CMD_LOGIN),
    RN_WIRE_ENTRY(RN_WIRE_CMD_LOGOUT), RN_WIRE_ENTRY(RN_WIRE_CMD_REGIST),
    RN_WIRE_ENTRY(RN_WIRE_CMD_TRANSFER), RN_WIRE_ENTRY(RN_WIRE_CMD_DELETE),
    RN_WIRE_ENTRY(RN_WIRE_CMD_ALIVE), RN_WIRE_ENTRY(RN_WIRE_CMD_TRANSFER_LOG),
    RN_WIRE_ENTRY(RN_WIRE_CMD_LOG), RN_WIRE_ENTRY(RN_WIRE_CMD_LOG_START),
    RN_WIRE_ENTRY(RN_WIRE_CMD_LOG_STOP), RN_WIRE_ENTRY(RN_WIRE_JOINT_COUNT),
    RN_WIRE_ENTRY(RN_WIRE_POSITION), RN_WIRE_ENTRY(RN_WIRE_ROTATION),
    RN_WIRE_ENTRY(RN_WIRE_RECORD_HEAD), RN_WIRE_ENTRY(RN_WIRE_POS_BYTES),
    RN_WIRE_ENTRY(RN_WIRE_ROT_BYTES), RN_WIRE_ENTRY(RN_WIRE_MAX_RECORD),
    RN_WIRE_ENTRY(RN_WIRE_MINUTE), {NULL, 0},
};

const rn_wire_constant *rn_wire_constants(void)
{
    return rn_wire_table;
}

int64_t rn_wire_clock_ns(void)
{
    return rn_wire_now_ns();
}

const char *rn_wire_clock_name(void)
{
    return RN_WIRE_CLOCK_NAME;
}
