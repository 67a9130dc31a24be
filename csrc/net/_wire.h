/* The UDP wire, privately, for every C unit that reads datagrams (RINIONS_SPEC.md section 5,
 * Appendix A): header offsets, field lengths, command bytes, the joint-record layout, the one
 * monotonic clock and the one ASCII case fold of keys and UUIDs.
 *
 * Private: not part of any public header (shm_joint.h never includes it) and not given to
 * cffi. Python states the same numbers once, in rinions/formats.py; wire_codec.c reports the
 * values compiled here through rn_wire_constants(), and rinions.net.codec_native's
 * check_constants() compares the two. Every number can be overridden from the command line
 * (-DRN_WIRE_OFF_KEY=5) only so that a test can build a library that disagrees on purpose.
 */
#ifndef RINIONS_PRIVATE_WIRE_H
#define RINIONS_PRIVATE_WIRE_H

#include <stddef.h>
#include <stdint.h>
#include <string.h>

/* -- the 64-byte header (u16 fields network order, except ALIVE's tsz) ------------------- */
#ifndef RN_WIRE_HEADER_SIZE
#define RN_WIRE_HEADER_SIZE 64
#endif
#ifndef RN_WIRE_KEY_LENGTH
#define RN_WIRE_KEY_LENGTH 16 /* relay key / group name, NUL-terminated in a 17-byte field */
#endif
#ifndef RN_WIRE_UUID_LENGTH
#define RN_WIRE_UUID_LENGTH 36 /* animation UUID, NUL-terminated in a 37-byte field */
#endif
#ifndef RN_WIRE_OFF_COM
#define RN_WIRE_OFF_COM 0
#endif
#ifndef RN_WIRE_OFF_REPLY
#define RN_WIRE_OFF_REPLY 1
#endif
#ifndef RN_WIRE_OFF_MSEC
#define RN_WIRE_OFF_MSEC 2
#endif
#ifndef RN_WIRE_OFF_KEY
#define RN_WIRE_OFF_KEY 4
#endif
#ifndef RN_WIRE_OFF_UUID
#define RN_WIRE_OFF_UUID 21
#endif
#ifndef RN_WIRE_OFF_PORT
#define RN_WIRE_OFF_PORT 58
#endif
#ifndef RN_WIRE_OFF_NUM
#define RN_WIRE_OFF_NUM 60
#endif
#ifndef RN_WIRE_OFF_TSZ
#define RN_WIRE_OFF_TSZ 62
#endif

/* -- command bytes (com[0]) ------------------------------------------------------------ */
#ifndef RN_WIRE_CMD_LOGIN
#define RN_WIRE_CMD_LOGIN 0x01
#endif
#ifndef RN_WIRE_CMD_LOGOUT
#define RN_WIRE_CMD_LOGOUT 0x02
#endif
#ifndef RN_WIRE_CMD_REGIST
#define RN_WIRE_CMD_REGIST 0x03
#endif
#ifndef RN_WIRE_CMD_TRANSFER
#define RN_WIRE_CMD_TRANSFER 0x04
#endif
#ifndef RN_WIRE_CMD_DELETE
#define RN_WIRE_CMD_DELETE 0x05
#endif
#ifndef RN_WIRE_CMD_ALIVE
#define RN_WIRE_CMD_ALIVE 0x06
#endif
#ifndef RN_WIRE_CMD_TRANSFER_LOG
#define RN_WIRE_CMD_TRANSFER_LOG 0x07
#endif
#ifndef RN_WIRE_CMD_LOG
#define RN_WIRE_CMD_LOG 0x11
#endif
#ifndef RN_WIRE_CMD_LOG_START
#define RN_WIRE_CMD_LOG_START 0x12
#endif
#ifndef RN_WIRE_CMD_LOG_STOP
#define RN_WIRE_CMD_LOG_STOP 0x13
#endif

/* -- joint records (little-endian): <HH> mode, joint; <3f> if POSITION; <4f> if ROTATION -- */
#ifndef RN_WIRE_JOINT_COUNT
#define RN_WIRE_JOINT_COUNT 34 /* SHM joint numbers 0..33 */
#endif
#ifndef RN_WIRE_POSITION
#define RN_WIRE_POSITION 0x0001
#endif
#ifndef RN_WIRE_ROTATION
#define RN_WIRE_ROTATION 0x0002
#endif
#ifndef RN_WIRE_RECORD_HEAD
#define RN_WIRE_RECORD_HEAD 4 /* <HH> */
#endif
#ifndef RN_WIRE_POS_BYTES
#define RN_WIRE_POS_BYTES 12 /* <3f> */
#endif
#ifndef RN_WIRE_ROT_BYTES
#define RN_WIRE_ROT_BYTES 16 /* <4f> */
#endif
#ifndef RN_WIRE_MAX_RECORD
#define RN_WIRE_MAX_RECORD 32 /* head + position + rotation (also the 4 reserved records) */
#endif
#ifndef RN_WIRE_MINUTE
#define RN_WIRE_MINUTE 60000 /* the minute clock of msec counts 0..59999 */
#endif

/* -- the one monotonic clock: exactly the clock of Python's time.monotonic --------------- */
#if defined(_WIN32)
#ifndef WIN32_LEAN_AND_MEAN
#define WIN32_LEAN_AND_MEAN
#endif
#include <windows.h>
#elif defined(__APPLE__)
#include <mach/mach_time.h>
#else
#include <time.h>
#endif

/* The name time.get_clock_info("monotonic").implementation gives for the same clock. Python
 * 3.13 moved Windows from GetTickCount64 to QueryPerformanceCounter; the build defines
 * RN_WIRE_CLOCK_TICKCOUNT for an older interpreter. */
#if defined(_WIN32) && defined(RN_WIRE_CLOCK_TICKCOUNT)
#define RN_WIRE_CLOCK_NAME "GetTickCount64()"
#elif defined(_WIN32)
#define RN_WIRE_CLOCK_NAME "QueryPerformanceCounter()"
#elif defined(__APPLE__)
#define RN_WIRE_CLOCK_NAME "mach_absolute_time()"
#else
#define RN_WIRE_CLOCK_NAME "clock_gettime(CLOCK_MONOTONIC)"
#endif

/* Nanoseconds of that clock: the same numbers as time.monotonic_ns() in the same process. */
static inline int64_t rn_wire_now_ns(void)
{
#if defined(_WIN32) && defined(RN_WIRE_CLOCK_TICKCOUNT)
    return (int64_t)GetTickCount64() * 1000000;
#elif defined(_WIN32)
    LARGE_INTEGER now, freq;
    QueryPerformanceFrequency(&freq); /* fixed at boot */
    QueryPerformanceCounter(&now);
    /* as CPython: whole seconds, then the rest, so that ticks * 1e9 never overflows */
    return (int64_t)(now.QuadPart / freq.QuadPart) * 1000000000 +
           (int64_t)(now.QuadPart % freq.QuadPart) * 1000000000 / (int64_t)freq.QuadPart;
#elif defined(__APPLE__)
    static mach_timebase_info_data_t base;
    if (base.denom == 0)
        mach_timebase_info(&base);
    return (int64_t)(mach_absolute_time() * base.numer / base.denom);
#else
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
#endif
}

/* Milliseconds within the wall-clock minute (rinions/net/minute_clock.py: minute_clock). */
static inline int rn_wire_minute_clock(void)
{
#ifdef _WIN32
    FILETIME ft;
    ULARGE_INTEGER t;
    GetSystemTimeAsFileTime(&ft);
    t.LowPart = ft.dwLowDateTime;
    t.HighPart = ft.dwHighDateTime;
    return (int)((t.QuadPart / 10000) % RN_WIRE_MINUTE); /* 1601 and 1970: whole minutes apart */
#else
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    return (int)(((int64_t)ts.tv_sec * 1000 + ts.tv_nsec / 1000000) % RN_WIRE_MINUTE);
#endif
}

/* Signed shortest distance later - earlier on the minute circle (minute_clock.minute_delta). */
static inline int rn_wire_minute_delta(int later, int earlier)
{
    int d = (later - earlier + RN_WIRE_MINUTE / 2) % RN_WIRE_MINUTE;
    if (d < 0)
        d += RN_WIRE_MINUTE;
    return d - RN_WIRE_MINUTE / 2;
}

/* -- the one case fold: keys and UUIDs compare without ASCII case, bytes >= 0x80 as they are */
static inline unsigned char rn_wire_fold(unsigned char ch)
{
    return (ch >= 'A' && ch <= 'Z') ? (unsigned char)(ch - 'A' + 'a') : ch;
}

/* A UUID field (at most len bytes, cut at its first NUL and at 36) folded into key[36],
 * NUL padded: the form in which two UUIDs are compared. Returns the UUID's length. */
static inline int rn_wire_uuid_key(const void *field, size_t len, void *key)
{
    const unsigned char *in = (const unsigned char *)field;
    unsigned char *out = (unsigned char *)key;
    int n = 0;
    while ((size_t)n < len && n < RN_WIRE_UUID_LENGTH && in[n] != 0) {
        out[n] = rn_wire_fold(in[n]);
        n++;
    }
    memset(out + n, 0, (size_t)(RN_WIRE_UUID_LENGTH - n));
    return n;
}

/* A u16 in network order (the header's msec, port, num, tsz). */
static inline unsigned rn_wire_rd16be(const unsigned char *p)
{
    return ((unsigned)p[0] << 8) | (unsigned)p[1];
}

#endif
