/* Strict codec of the UDP joint records (RINIONS_SPEC.md 5.4, Appendix A).
 *
 * Plain C99, no Python; called from Python only by rinions/net/codec_native.py, with the
 * same acceptance rules and error reasons as the pure-Python reference rinions/net/codec.py.
 * The wire's numbers (header size, joint count, record layout) are in the private _wire.h;
 * rn_wire_constants() reports them so that Python can check its own against them. A joint record is
 * <HH> mode, SHM joint number, then <3f> position if mode & 0x01 and <4f> rotation if
 * mode & 0x02, all little-endian; the payload is read and written byte by byte, so the
 * host's byte order and alignment do not matter. Nothing is read or written outside
 * data[0..len) and the caller's arrays.
 */
#ifndef RINIONS_WIRE_CODEC_H
#define RINIONS_WIRE_CODEC_H

#include <stddef.h>
#include <stdint.h>

/* Negative results, one per rinions.net.codec ProtocolError reason (and two caller faults).
 * When several faults are present the reason is chosen in this order of precedence:
 * NUM_TOO_LARGE, RECORD_PAST_END, BAD_MODE, BAD_JOINT, NON_FINITE. */
#define RN_WIRE_E_NUM_TOO_LARGE (-1)   /* num records cannot fit in the bytes present */
#define RN_WIRE_E_RECORD_PAST_END (-2) /* a record runs past the end / the joint part */
#define RN_WIRE_E_BAD_MODE (-3)        /* mode word without presence or with log bits */
#define RN_WIRE_E_BAD_JOINT (-4)       /* joint number outside 0..33 */
#define RN_WIRE_E_NON_FINITE (-5)      /* NaN or infinity in a position or rotation */
#define RN_WIRE_E_RUNT (-6)            /* len < RN_WIRE_HEADER_SIZE */
#define RN_WIRE_E_CAPACITY (-7)        /* caller fault: output arrays too small */
#define RN_WIRE_E_ARGUMENT (-8)        /* caller fault: bad count or NULL pointer */

/* Decode the joint records after the 64-byte header of data[0..len).
 *
 * num >= 0 (TRANSFER): exactly num records; num * 16 must not exceed len - 64, every
 *   record must end within data[64..len); trailing bytes after them are allowed.
 * num < 0 (TRANSFER_LOG / LOG joint part, len = tsz): the records fill data[64..len)
 *   exactly, as many as there are.
 * Record k goes to numbers[k], modes[k], positions[3k..3k+2], rotations[4k..4k+3] (f64;
 * absent parts are 0), for at most cap records. len - 64 >= 16 * records always, so
 * cap = (len - 64) / 16 is enough. Returns the record count or an RN_WIRE_E_* code;
 * on error the arrays may hold partial results. */
int rn_wire_decode_joints(const unsigned char *data, size_t len, long num, size_t cap,
                          uint16_t *numbers, uint16_t *modes, double *positions,
                          double *rotations);

/* Encode the joint records of one frame of n joints (n <= 65536) into out[0..cap).
 * Joint j is sent when mode = (flags[j] & keep) | (j >= forced_from ? 0x0003 : 0) has
 * POSITION or ROTATION: <HH> mode, j, then positions[3j..3j+2] and/or
 * rotations[4j..4j+3] as f32 (IEEE rounding of the f64). *count (if not NULL) gets the
 * number of records. Returns the byte count, RN_WIRE_E_CAPACITY when out is too small
 * (cap >= 32 * n is always enough) or RN_WIRE_E_ARGUMENT. */
long rn_wire_encode_joints(const uint16_t *flags, const double *positions,
                           const double *rotations, int n, unsigned int keep, int forced_from,
                           unsigned char *out, size_t cap, int *count);

/* One wire constant as compiled: its _wire.h name and value. */
typedef struct rn_wire_constant {
    const char *name;
    long value;
} rn_wire_constant;

/* Every constant of _wire.h, ended by an entry whose name is NULL. */
const rn_wire_constant *rn_wire_constants(void);

/* The monotonic clock of every C unit (_wire.h), in nanoseconds: time.monotonic_ns()'s. */
int64_t rn_wire_clock_ns(void);
/* Its name as time.get_clock_info("monotonic").implementation spells it. */
const char *rn_wire_clock_name(void);

#endif
