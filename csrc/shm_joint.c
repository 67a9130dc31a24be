/*
 * shm_joint.c - named per-joint shared memory, byte-compatible with the original Rinions
 * and the patched viewers.  See shm_joint.h for the layout and the seqlock extension.
 */
#include "shm_joint.h"

#include <ctype.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#ifdef _WIN32
#include <windows.h>
#else
#include <errno.h>
#include <fcntl.h>
#include <sys/file.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>
#endif

/* ------------------------------------------------------------------------------------ */
/* memory ordering: a seqlock needs release/acquire fences and untorn 32/64-bit accesses  */
/* ------------------------------------------------------------------------------------ */
#if defined(_MSC_VER) && !defined(__clang__)
static uint32_t load_u32_acquire(const volatile uint32_t *p) { uint32_t v = *p; MemoryBarrier(); return v; }
static uint32_t load_u32_relaxed(const volatile uint32_t *p) { return *p; }
static void store_u32_relaxed(volatile uint32_t *p, uint32_t v) { *p = v; }
static void store_u32_release(volatile uint32_t *p, uint32_t v) { MemoryBarrier(); *p = v; }
static void fence_release(void) { MemoryBarrier(); }
static void fence_acquire(void) { MemoryBarrier(); }
static uint64_t load_u64(const volatile uint64_t *p) { return *p; }
static void store_u64(volatile uint64_t *p, uint64_t v) { *p = v; }
static void cpu_relax(void) { YieldProcessor(); }
#else
static uint32_t load_u32_acquire(const uint32_t *p) { return __atomic_load_n(p, __ATOMIC_ACQUIRE); }
static uint32_t load_u32_relaxed(const uint32_t *p) { return __atomic_load_n(p, __ATOMIC_RELAXED); }
static void store_u32_relaxed(uint32_t *p, uint32_t v) { __atomic_store_n(p, v, __ATOMIC_RELAXED); }
static void store_u32_release(uint32_t *p, uint32_t v) { __atomic_store_n(p, v, __ATOMIC_RELEASE); }
static void fence_release(void) { __atomic_thread_fence(__ATOMIC_RELEASE); }
static void fence_acquire(void) { __atomic_thread_fence(__ATOMIC_ACQUIRE); }
static uint64_t load_u64(const uint64_t *p) { return __atomic_load_n(p, __ATOMIC_RELAXED); }
static void store_u64(uint64_t *p, uint64_t v) { __atomic_store_n(p, v, __ATOMIC_RELAXED); }
#if defined(__x86_64__) || defined(__i386__)
static void cpu_relax(void) { __builtin_ia32_pause(); }
#else
static void cpu_relax(void) { __atomic_signal_fence(__ATOMIC_SEQ_CST); }
#endif
#endif

static const char *const SEGMENT_NAMES[RJ_SEGMENT_COUNT] = {
    "mPelvis", "mTorso", "mChest", "mNeck", "mHead", "mSkull", "mEyeLeft", "mEyeRight",
    "mBustLeft", "mBustRight", "mCollarLeft", "mShoulderLeft", "mElbowLeft", "mWristLeft",
    "mFingertipLeft", "mCollarRight", "mShoulderRight", "mElbowRight", "mWristRight",
    "mFingertipRight", "mHipLeft", "mKneeLeft", "mAnkleLeft", "mFootLeft", "mToeLeft",
    "mHipRight", "mKneeRight", "mAnkleRight", "mFootRight", "mToeRight",
    "L_Hand", "R_Hand", "Expression", "Avatar", "AnimationIndex",
};

typedef struct segment {
    unsigned char *base;
    size_t size;
    int owned; /* POSIX: we created it (or adopted it from a crashed writer): unlink on close */
#ifdef _WIN32
    HANDLE handle;
#else
    int fd;
#endif
} segment;

struct rj_set {
    segment seg[RJ_SEGMENT_COUNT];
    char prefix[RJ_MAX_PREFIX + 1];
    int flags;
    int os_error;
#ifdef _WIN32
    HANDLE writer_lock;
#else
    int writer_lock_held;
#endif
};

const char *rj_segment_name(int segment_number) {
    if (segment_number < 0 || segment_number >= RJ_SEGMENT_COUNT) return NULL;
    return SEGMENT_NAMES[segment_number];
}

const char *rj_strerror(int code) {
    switch (code) {
    case RJ_OK: return "ok";
    case RJ_EINVAL: return "invalid argument";
    case RJ_EJOINT: return "joint number outside 0..33";
    case RJ_ECHANNEL: return "channel outside 0..21";
    case RJ_EUUID: return "UUID must be exactly 36 printable ASCII characters";
    case RJ_ENOSPACE: return "channel lies beyond the size of a segment created by another program";
    case RJ_EBUSY: return "no consistent read possible now (a writer is mid-frame)";
    case RJ_EFULL: return "no free network channel in the index";
    case RJ_ESYS: return "operating-system call failed";
    case RJ_ENOTFOUND: return "UUID not in the index";
    case RJ_EREADONLY: return "segment set is open read-only";
    case RJ_ENOSEGMENT: return "segment does not exist";
    case RJ_ELOCKED: return "another live writer owns this segment set";
    default: return "unknown error";
    }
}

static int full_size(int segment_number) {
    return segment_number == RJ_INDEX_SEGMENT ? RJ_INDEX_SEGMENT_SIZE : RJ_SEGMENT_SIZE;
}

static int record_size(int segment_number) {
    return segment_number == RJ_INDEX_SEGMENT ? RJ_INDEX_RECORD_SIZE : RJ_RECORD_SIZE;
}

static void make_name(const rj_set *set, int segment_number, char *out, size_t cap) {
#ifdef _WIN32
    snprintf(out, cap, "%s%s", set->prefix, SEGMENT_NAMES[segment_number]);
#else
    snprintf(out, cap, "/%s%s", set->prefix, SEGMENT_NAMES[segment_number]);
#endif
}

/* ------------------------------------------------------------------------------------ */
/* platform: map one segment                                                              */
/* ------------------------------------------------------------------------------------ */
#ifdef _WIN32
typedef struct {
    PVOID base;
    ULONG attributes;
    LARGE_INTEGER maximum_size;
} section_basic_information;
typedef LONG(NTAPI *nt_query_section_fn)(HANDLE, int, PVOID, ULONG, PULONG);

/* The exact size of an existing section object: VirtualQuery only gives whole pages. */
static size_t section_size(HANDLE handle, size_t fallback) {
    static nt_query_section_fn query = NULL;
    section_basic_information info;
    if (query == NULL) {
        HMODULE ntdll = GetModuleHandleA("ntdll.dll");
        if (ntdll != NULL) query = (nt_query_section_fn)(void *)GetProcAddress(ntdll, "NtQuerySection");
    }
    if (query != NULL && query(handle, 0, &info, sizeof info, NULL) == 0)
        return (size_t)info.maximum_size.QuadPart;
    return fallback;
}

/* Bytes we may use of an existing object.  Some systems (wine) report whole pages, which
 * cannot tell a viewer's 21-channel object from ours: then assume the viewer's size. */
static size_t existing_size(HANDLE handle, int n) {
    size_t full = (size_t)full_size(n), viewer = (size_t)record_size(n) * RJ_VIEWER_CHANNEL_COUNT;
    size_t have = section_size(handle, 0);
    if (have == 0 || have > full) return viewer;
    return have;
}

static int map_segment(rj_set *set, int n, int writable) {
    char name[RJ_MAX_PREFIX + 32];
    segment *sg = &set->seg[n];
    size_t want = (size_t)full_size(n);
    HANDLE h;
    make_name(set, n, name, sizeof name);
    if (writable) {
        h = CreateFileMappingA(INVALID_HANDLE_VALUE, NULL, PAGE_READWRITE, 0, (DWORD)want, name);
        if (h == NULL) { set->os_error = (int)GetLastError(); return RJ_ESYS; }
        if (GetLastError() == ERROR_ALREADY_EXISTS) {
            /* a viewer may have made a 21-channel object: never write past what exists */
            size_t have = existing_size(h, n);
            if (have < want) want = have;
        }
    } else {
        h = OpenFileMappingA(FILE_MAP_READ, FALSE, name);
        if (h == NULL) return RJ_ENOSEGMENT;
        {
            size_t have = existing_size(h, n);
            if (have < want) want = have;
        }
    }
    sg->base = (unsigned char *)MapViewOfFile(h, writable ? FILE_MAP_ALL_ACCESS : FILE_MAP_READ, 0, 0, want);
    if (sg->base == NULL) {
        set->os_error = (int)GetLastError();
        CloseHandle(h);
        return RJ_ESYS;
    }
    sg->handle = h;
    sg->size = want - want % (size_t)record_size(n);
    sg->owned = 0;
    return RJ_OK;
}

static void unmap_segment(rj_set *set, int n, int unlink_it) {
    segment *sg = &set->seg[n];
    (void)unlink_it;
    if (sg->base != NULL) UnmapViewOfFile(sg->base);
    if (sg->handle != NULL) CloseHandle(sg->handle);
    sg->base = NULL;
    sg->handle = NULL;
    sg->size = 0;
    (void)set;
}

static int segment_is_stale(const rj_set *set, int n) {
    (void)set; (void)n;
    return 0; /* Windows objects vanish with their last handle: never stale */
}

static int take_writer_lock(rj_set *set) {
    char name[RJ_MAX_PREFIX + 40];
    DWORD r;
    snprintf(name, sizeof name, "%sRinionsWriterLock", set->prefix);
    set->writer_lock = CreateMutexA(NULL, FALSE, name);
    if (set->writer_lock == NULL) { set->os_error = (int)GetLastError(); return RJ_ESYS; }
    r = WaitForSingleObject(set->writer_lock, 0);
    if (r == WAIT_OBJECT_0 || r == WAIT_ABANDONED) return RJ_OK; /* abandoned = crashed writer */
    CloseHandle(set->writer_lock);
    set->writer_lock = NULL;
    return RJ_ELOCKED;
}

static void drop_writer_lock(rj_set *set) {
    if (set->writer_lock != NULL) {
        ReleaseMutex(set->writer_lock);
        CloseHandle(set->writer_lock);
        set->writer_lock = NULL;
    }
}
#else /* POSIX */
static int map_segment(rj_set *set, int n, int writable) {
    char name[RJ_MAX_PREFIX + 32];
    segment *sg = &set->seg[n];
    size_t want = (size_t)full_size(n);
    struct stat st;
    int fd, created = 0;
    make_name(set, n, name, sizeof name);
    if (writable) {
        fd = shm_open(name, O_RDWR | O_CREAT | O_EXCL, 0600);
        if (fd >= 0) {
            created = 1;
        } else if (errno == EEXIST) {
            fd = shm_open(name, O_RDWR, 0);
        }
    } else {
        fd = shm_open(name, O_RDONLY, 0);
        if (fd < 0 && (errno == ENOENT)) return RJ_ENOSEGMENT;
    }
    if (fd < 0) { set->os_error = errno; return RJ_ESYS; }
    if (fstat(fd, &st) != 0) { set->os_error = errno; close(fd); return RJ_ESYS; }
    if (writable && (created || st.st_size == 0)) {
        /* new, or left empty by a writer that crashed while creating it */
        if (ftruncate(fd, (off_t)want) != 0) { set->os_error = errno; close(fd); return RJ_ESYS; }
        created = 1;
    } else {
        if ((size_t)st.st_size < want) want = (size_t)st.st_size; /* made smaller by someone else */
        /* an existing full-size segment is ours, left by a crashed writer: adopt it */
        if (writable && (size_t)st.st_size == (size_t)full_size(n)) created = 1;
    }
    want -= want % (size_t)record_size(n);
    if (want == 0) { /* a reader found a segment still being created */
        close(fd);
        return RJ_ENOSEGMENT;
    }
    sg->base = (unsigned char *)mmap(NULL, want, writable ? PROT_READ | PROT_WRITE : PROT_READ,
                                     MAP_SHARED, fd, 0);
    if (sg->base == (unsigned char *)MAP_FAILED) {
        sg->base = NULL;
        set->os_error = errno;
        close(fd);
        return RJ_ESYS;
    }
    sg->fd = fd;
    sg->size = want;
    sg->owned = created;
    return RJ_OK;
}

static void unmap_segment(rj_set *set, int n, int unlink_it) {
    segment *sg = &set->seg[n];
    if (sg->base != NULL) munmap(sg->base, sg->size);
    if (sg->fd >= 0) close(sg->fd);
    if (unlink_it && sg->owned) {
        char name[RJ_MAX_PREFIX + 32];
        make_name(set, n, name, sizeof name);
        shm_unlink(name);
    }
    sg->base = NULL;
    sg->fd = -1;
    sg->size = 0;
    sg->owned = 0;
}

/* A mapping whose name was unlinked (its writer exited) will never see new data. */
static int segment_is_stale(const rj_set *set, int n) {
    struct stat st;
    const segment *sg = &set->seg[n];
    if (sg->fd < 0) return 0;
    return fstat(sg->fd, &st) == 0 && st.st_nlink == 0;
}

static int take_writer_lock(rj_set *set) {
    /* flock on the index segment: released by the kernel if the writer dies */
    int fd = set->seg[RJ_INDEX_SEGMENT].fd;
    if (fd < 0) return RJ_EINVAL;
    if (flock(fd, LOCK_EX | LOCK_NB) != 0) {
        if (errno == EWOULDBLOCK) return RJ_ELOCKED;
        return RJ_OK; /* no flock on this file system (some BSD/macOS shm): run unlocked */
    }
    set->writer_lock_held = 1;
    return RJ_OK;
}

static void drop_writer_lock(rj_set *set) {
    int fd = set->seg[RJ_INDEX_SEGMENT].fd;
    if (set->writer_lock_held && fd >= 0) flock(fd, LOCK_UN);
    set->writer_lock_held = 0;
}
#endif

/* ------------------------------------------------------------------------------------ */
/* open / close                                                                           */
/* ------------------------------------------------------------------------------------ */
static uint32_t *seq_at(const rj_set *set, int channel);

static void init_set(rj_set *set) {
    int n;
    memset(set, 0, sizeof *set);
    for (n = 0; n < RJ_SEGMENT_COUNT; n++) {
#ifdef _WIN32
        set->seg[n].handle = NULL;
#else
        set->seg[n].fd = -1;
#endif
    }
}

static void release_all(rj_set *set, int unlink_them) {
    int n;
    for (n = 0; n < RJ_SEGMENT_COUNT; n++) unmap_segment(set, n, unlink_them);
}

int rj_open(rj_set **out, const char *prefix, int flags) {
    rj_set *set;
    int n, rc, writable = (flags & RJ_OPEN_WRITE) != 0;
    size_t i, len;
    if (out == NULL) return RJ_EINVAL;
    *out = NULL;
    if (flags & ~(RJ_OPEN_WRITE | RJ_OPEN_KEEP | RJ_OPEN_NOCLEAR)) return RJ_EINVAL;
    if (prefix == NULL) prefix = "";
    len = strlen(prefix);
    if (len > RJ_MAX_PREFIX) return RJ_EINVAL;
    for (i = 0; i < len; i++) /* keep names portable: no path separators or blanks */
        if (!isalnum((unsigned char)prefix[i]) && prefix[i] != '_' && prefix[i] != '-' && prefix[i] != '.')
            return RJ_EINVAL;
    set = (rj_set *)calloc(1, sizeof *set);
    if (set == NULL) return RJ_ESYS;
    init_set(set);
    memcpy(set->prefix, prefix, len + 1);
    set->flags = flags;
    /* the index first: the writer lock lives on it */
    for (n = RJ_INDEX_SEGMENT; n >= 0; n--) {
        rc = map_segment(set, n, writable);
        if (rc == RJ_ENOSEGMENT && !writable) continue;
        if (rc != RJ_OK) {
            release_all(set, 0);
            free(set);
            return rc;
        }
        if (n == RJ_INDEX_SEGMENT && writable) {
            rc = take_writer_lock(set);
            if (rc != RJ_OK) {
                release_all(set, 0);
                free(set);
                return rc;
            }
        }
    }
    if (writable && !(flags & RJ_OPEN_NOCLEAR)) rj_clear_all(set);
    *out = set;
    return RJ_OK;
}

void rj_close(rj_set *set) {
    int writable;
    if (set == NULL) return;
    writable = (set->flags & RJ_OPEN_WRITE) != 0;
    if (writable && !(set->flags & RJ_OPEN_NOCLEAR)) {
        int ch;
        rj_clear_all(set);
        /* leave the seqlock bytes 0 too, exactly as the original leaves every byte */
        for (ch = 0; ch < RJ_CHANNEL_COUNT; ch++)
            if (seq_at(set, ch) != NULL) store_u32_release(seq_at(set, ch), 0u);
    }
    if (writable) drop_writer_lock(set);
    release_all(set, writable && !(set->flags & RJ_OPEN_KEEP));
    free(set);
}

int rj_refresh(rj_set *set) {
    int n, mapped = 0;
    if (set == NULL) return RJ_EINVAL;
    if (set->flags & RJ_OPEN_WRITE) {
        for (n = 0; n < RJ_SEGMENT_COUNT; n++) mapped += set->seg[n].base != NULL;
        return mapped;
    }
    for (n = 0; n < RJ_SEGMENT_COUNT; n++) {
        if (set->seg[n].base != NULL && segment_is_stale(set, n)) unmap_segment(set, n, 0);
        if (set->seg[n].base == NULL) map_segment(set, n, 0);
        mapped += set->seg[n].base != NULL;
    }
    return mapped;
}

size_t rj_segment_size(const rj_set *set, int segment_number) {
    if (set == NULL || segment_number < 0 || segment_number >= RJ_SEGMENT_COUNT) return 0;
    return set->seg[segment_number].base != NULL ? set->seg[segment_number].size : 0;
}

int rj_channel_count(const rj_set *set) {
    int n, channels = RJ_CHANNEL_COUNT;
    if (set == NULL) return RJ_EINVAL;
    for (n = 0; n < RJ_SEGMENT_COUNT; n++) {
        const segment *sg = &set->seg[n];
        int fit;
        if (sg->base == NULL) continue;
        fit = (int)(sg->size / (size_t)record_size(n));
        if (fit < channels) channels = fit;
    }
    return channels;
}

int rj_os_error(const rj_set *set) { return set == NULL ? 0 : set->os_error; }

/* ------------------------------------------------------------------------------------ */
/* records                                                                                */
/* ------------------------------------------------------------------------------------ */
static unsigned char *record_at(const rj_set *set, int joint, int channel) {
    const segment *sg = &set->seg[joint];
    size_t offset = (size_t)channel * RJ_RECORD_SIZE;
    if (sg->base == NULL || offset + RJ_RECORD_SIZE > sg->size) return NULL;
    return sg->base + offset;
}

static uint32_t *seq_at(const rj_set *set, int channel) {
    unsigned char *rec = record_at(set, 0, channel);
    return rec == NULL ? NULL : (uint32_t *)(void *)(rec + RJ_REC_OFF_SEQ);
}

static int check_writable(const rj_set *set, int channel) {
    if (set == NULL) return RJ_EINVAL;
    if (!(set->flags & RJ_OPEN_WRITE)) return RJ_EREADONLY;
    if (channel < 0 || channel >= RJ_CHANNEL_COUNT) return RJ_ECHANNEL;
    if (seq_at(set, channel) == NULL) return RJ_ENOSPACE;
    return RJ_OK;
}

static uint32_t write_begin(uint32_t *seq) {
    uint32_t s = load_u32_relaxed(seq);
    if (s & 1u) s++; /* left odd by a crashed writer: start from even */
    store_u32_relaxed(seq, s + 1u);
    fence_release();
    return s + 2u;
}

static void write_end(uint32_t *seq, uint32_t next) { store_u32_release(seq, next); }

/* Copy 8-byte words with untorn stores (records are 8-byte aligned). */
static void store_words(unsigned char *dst, const void *src, size_t words) {
    uint64_t w;
    size_t i;
    for (i = 0; i < words; i++) {
        memcpy(&w, (const unsigned char *)src + 8 * i, 8);
        store_u64((uint64_t *)(void *)(dst + 8 * i), w);
    }
}

static void load_words(void *dst, const unsigned char *src, size_t words) {
    uint64_t w;
    size_t i;
    for (i = 0; i < words; i++) {
        w = load_u64((const uint64_t *)(const void *)(src + 8 * i));
        memcpy((unsigned char *)dst + 8 * i, &w, 8);
    }
}

/* The record head (flags, number, seq) as one word; mPelvis keeps its seq bytes. */
static void store_head(unsigned char *rec, int joint, uint16_t flags, uint16_t number) {
    uint16_t head[4];
    head[0] = flags;
    head[1] = number;
    head[2] = 0;
    head[3] = 0;
    if (joint == 0) { /* only the two u16 words: bytes 4..7 are the seqlock */
        uint32_t w;
        memcpy(&w, head, 4);
        store_u32_relaxed((uint32_t *)(void *)rec, w);
    } else {
        store_words(rec, head, 1);
    }
}

int rj_write_record(rj_set *set, int channel, int joint, const rj_record *record) {
    uint32_t *seq, next;
    unsigned char *rec;
    int rc = check_writable(set, channel);
    if (rc != RJ_OK) return rc;
    if (joint < 0 || joint >= RJ_JOINT_COUNT) return RJ_EJOINT;
    if (record == NULL) return RJ_EINVAL;
    rec = record_at(set, joint, channel);
    if (rec == NULL) return RJ_ENOSPACE;
    seq = seq_at(set, channel);
    next = write_begin(seq);
    store_head(rec, joint, record->flags, record->number);
    store_words(rec + RJ_REC_OFF_POSITION, record->position, 3);
    store_words(rec + RJ_REC_OFF_ROTATION, record->rotation, 4);
    write_end(seq, next);
    return RJ_OK;
}

int rj_publish(rj_set *set, int channel, const uint16_t *flags, const double *positions,
               const double *rotations) {
    uint32_t *seq, next;
    int j, written = 0, rc = check_writable(set, channel);
    if (rc != RJ_OK) return rc;
    if (flags == NULL || positions == NULL || rotations == NULL) return RJ_EINVAL;
    seq = seq_at(set, channel);
    next = write_begin(seq);
    for (j = 0; j < RJ_JOINT_COUNT; j++) {
        unsigned char *rec;
        uint16_t f = flags[j];
        if (!(f & (RJ_FLAG_POSITION | RJ_FLAG_ROTATION))) continue;
        rec = record_at(set, j, channel);
        if (rec == NULL) continue;
        store_head(rec, j, f, (uint16_t)j);
        if (f & RJ_FLAG_POSITION) store_words(rec + RJ_REC_OFF_POSITION, positions + 3 * j, 3);
        if (f & RJ_FLAG_ROTATION) store_words(rec + RJ_REC_OFF_ROTATION, rotations + 4 * j, 4);
        written++;
    }
    write_end(seq, next);
    return written;
}

static void zero_record(unsigned char *rec, int joint) {
    static const double zeros[7] = {0, 0, 0, 0, 0, 0, 0};
    store_head(rec, joint, 0, 0);
    store_words(rec + RJ_REC_OFF_POSITION, zeros, 7);
}

int rj_clear_channel(rj_set *set, int channel) {
    uint32_t *seq, next;
    int j, rc = check_writable(set, channel);
    if (rc != RJ_OK) return rc;
    seq = seq_at(set, channel);
    next = write_begin(seq);
    for (j = 0; j < RJ_JOINT_COUNT; j++) {
        unsigned char *rec = record_at(set, j, channel);
        if (rec != NULL) zero_record(rec, j);
    }
    write_end(seq, next);
    return RJ_OK;
}

static void copy_record(rj_record *out, const unsigned char *rec) {
    load_words(out, rec, RJ_RECORD_SIZE / 8);
    out->seq = 0;
}

/* Run `copy` between two equal even seqlock values, at most RJ_READ_RETRIES times. */
#define SEQLOCK_READ(set, channel, copy)                                   \
    do {                                                                   \
        const uint32_t *seq_ = seq_at((set), (channel));                   \
        int try_;                                                          \
        if (seq_ == NULL) { copy; return RJ_OK; }                          \
        for (try_ = 0; try_ < RJ_READ_RETRIES; try_++) {                   \
            uint32_t s1_ = load_u32_acquire(seq_), s2_;                    \
            if (s1_ & 1u) { cpu_relax(); continue; }                       \
            copy;                                                          \
            fence_acquire();                                               \
            s2_ = load_u32_relaxed(seq_);                                  \
            if (s1_ == s2_) return RJ_OK;                                  \
            cpu_relax();                                                   \
        }                                                                  \
        return RJ_EBUSY;                                                   \
    } while (0)

int rj_read_record(const rj_set *set, int channel, int joint, rj_record *out) {
    const unsigned char *rec;
    if (set == NULL || out == NULL) return RJ_EINVAL;
    if (channel < 0 || channel >= RJ_CHANNEL_COUNT) return RJ_ECHANNEL;
    if (joint < 0 || joint >= RJ_JOINT_COUNT) return RJ_EJOINT;
    if (set->seg[joint].base == NULL) return RJ_ENOSEGMENT;
    rec = record_at(set, joint, channel);
    if (rec == NULL) return RJ_ENOSPACE;
    SEQLOCK_READ(set, channel, copy_record(out, rec));
}

static void copy_channel(const rj_set *set, int channel, rj_record *out, uint64_t *missing) {
    int j;
    uint64_t miss = 0;
    for (j = 0; j < RJ_JOINT_COUNT; j++) {
        const unsigned char *rec = record_at(set, j, channel);
        if (rec == NULL) {
            memset(&out[j], 0, sizeof out[j]);
            miss |= (uint64_t)1 << j;
        } else {
            copy_record(&out[j], rec);
        }
    }
    if (missing != NULL) *missing = miss;
}

int rj_read_channel(const rj_set *set, int channel, rj_record *out, uint64_t *missing) {
    if (set == NULL || out == NULL) return RJ_EINVAL;
    if (channel < 0 || channel >= RJ_CHANNEL_COUNT) return RJ_ECHANNEL;
    SEQLOCK_READ(set, channel, copy_channel(set, channel, out, missing));
}

int rj_read_channel_arrays(const rj_set *set, int channel, uint16_t *flags, uint16_t *numbers,
                           double *positions, double *rotations, uint64_t *missing) {
    rj_record recs[RJ_JOINT_COUNT];
    int j, rc = rj_read_channel(set, channel, recs, missing);
    if (rc != RJ_OK) return rc;
    for (j = 0; j < RJ_JOINT_COUNT; j++) {
        if (flags != NULL) flags[j] = recs[j].flags;
        if (numbers != NULL) numbers[j] = recs[j].number;
        if (positions != NULL) memcpy(positions + 3 * j, recs[j].position, sizeof recs[j].position);
        if (rotations != NULL) memcpy(rotations + 4 * j, recs[j].rotation, sizeof recs[j].rotation);
    }
    return RJ_OK;
}

/* ------------------------------------------------------------------------------------ */
/* index                                                                                  */
/* ------------------------------------------------------------------------------------ */
static unsigned char *slot_at(const rj_set *set, int channel) {
    const segment *sg = &set->seg[RJ_INDEX_SEGMENT];
    size_t offset = (size_t)channel * RJ_INDEX_RECORD_SIZE;
    if (sg->base == NULL || offset + RJ_INDEX_RECORD_SIZE > sg->size) return NULL;
    return sg->base + offset;
}

static int check_uuid(const char *uuid) {
    int i;
    if (uuid == NULL) return RJ_EUUID;
    for (i = 0; i < RJ_UUID_LENGTH; i++)
        if (uuid[i] <= ' ' || (unsigned char)uuid[i] > '~') return RJ_EUUID;
    return uuid[RJ_UUID_LENGTH] == '\0' ? RJ_OK : RJ_EUUID;
}

static int slot_matches(const unsigned char *slot, const char *uuid) {
    int i;
    for (i = 0; i < RJ_UUID_LENGTH; i++)
        if (tolower(slot[i]) != tolower((unsigned char)uuid[i])) return 0;
    return 1;
}

static void write_slot(unsigned char *slot, const char *uuid) {
    /* 36 characters, bytes 36..39 left 0 as the original does */
    unsigned char tmp[RJ_INDEX_RECORD_SIZE];
    memset(tmp, 0, sizeof tmp);
    if (uuid != NULL) memcpy(tmp, uuid, RJ_UUID_LENGTH);
    store_words(slot, tmp, RJ_INDEX_RECORD_SIZE / 8);
}

int rj_set_uuid(rj_set *set, int channel, const char *uuid) {
    unsigned char *slot;
    if (set == NULL) return RJ_EINVAL;
    if (!(set->flags & RJ_OPEN_WRITE)) return RJ_EREADONLY;
    if (channel < 0 || channel >= RJ_CHANNEL_COUNT) return RJ_ECHANNEL;
    if (uuid != NULL && check_uuid(uuid) != RJ_OK) return RJ_EUUID;
    slot = slot_at(set, channel);
    if (slot == NULL) return RJ_ENOSPACE;
    write_slot(slot, uuid);
    return RJ_OK;
}

int rj_get_uuid(const rj_set *set, int channel, char *out) {
    const unsigned char *slot;
    unsigned char tmp[RJ_INDEX_RECORD_SIZE];
    if (set == NULL || out == NULL) return RJ_EINVAL;
    if (channel < 0 || channel >= RJ_CHANNEL_COUNT) return RJ_ECHANNEL;
    out[0] = '\0';
    slot = slot_at(set, channel);
    if (slot == NULL) return set->seg[RJ_INDEX_SEGMENT].base == NULL ? RJ_ENOSEGMENT : RJ_ENOSPACE;
    load_words(tmp, slot, RJ_INDEX_RECORD_SIZE / 8);
    if (tmp[0] == 0) return 0;
    memcpy(out, tmp, RJ_UUID_LENGTH);
    out[RJ_UUID_LENGTH] = '\0';
    return 1;
}

int rj_find_channel(const rj_set *set, const char *uuid, int first, int last) {
    int ch;
    if (set == NULL) return RJ_EINVAL;
    if (check_uuid(uuid) != RJ_OK) return RJ_EUUID;
    if (first < 0 || last >= RJ_CHANNEL_COUNT || first > last) return RJ_ECHANNEL;
    for (ch = first; ch <= last; ch++) {
        unsigned char tmp[RJ_INDEX_RECORD_SIZE];
        const unsigned char *slot = slot_at(set, ch);
        if (slot == NULL) break;
        load_words(tmp, slot, RJ_INDEX_RECORD_SIZE / 8);
        if (tmp[0] != 0 && slot_matches(tmp, uuid)) return ch;
    }
    return RJ_ENOTFOUND;
}

int rj_allocate_channel(rj_set *set, const char *uuid) {
    return rj_allocate_channel_with(set, uuid, NULL, NULL, NULL);
}

int rj_allocate_channel_with(rj_set *set, const char *uuid, const uint16_t *flags,
                             const double *positions, const double *rotations) {
    int ch, found;
    if (set == NULL) return RJ_EINVAL;
    if (!(set->flags & RJ_OPEN_WRITE)) return RJ_EREADONLY;
    found = rj_find_channel(set, uuid, RJ_FIRST_NETWORK_CHANNEL, RJ_LAST_NETWORK_CHANNEL);
    if (found != RJ_ENOTFOUND) return found; /* a channel, or RJ_EUUID */
    /* 1..20 first: the viewer cannot see channel 21, so it is the last resort */
    for (ch = RJ_FIRST_NETWORK_CHANNEL; ch <= RJ_LAST_NETWORK_CHANNEL; ch++) {
        unsigned char *slot = slot_at(set, ch);
        if (slot == NULL || seq_at(set, ch) == NULL) break;
        if (slot[0] == 0) {
            rj_clear_channel(set, ch); /* no stale data from an earlier user */
            if (flags != NULL && positions != NULL && rotations != NULL)
                rj_publish(set, ch, flags, positions, rotations); /* data before the name */
            write_slot(slot, uuid);
            return ch;
        }
    }
    return RJ_EFULL;
}

int rj_release_uuid(rj_set *set, const char *uuid) {
    int ch;
    if (set == NULL) return RJ_EINVAL;
    if (!(set->flags & RJ_OPEN_WRITE)) return RJ_EREADONLY;
    ch = rj_find_channel(set, uuid, RJ_FIRST_NETWORK_CHANNEL, RJ_LAST_NETWORK_CHANNEL);
    if (ch < 0) return ch;
    write_slot(slot_at(set, ch), NULL); /* the viewer stops using it first */
    rj_clear_channel(set, ch);           /* then the same channel's data (no off-by-one) */
    return ch;
}

int rj_clear_network(rj_set *set) {
    int ch;
    if (set == NULL) return RJ_EINVAL;
    if (!(set->flags & RJ_OPEN_WRITE)) return RJ_EREADONLY;
    for (ch = RJ_FIRST_NETWORK_CHANNEL; ch <= RJ_LAST_NETWORK_CHANNEL; ch++) {
        unsigned char *slot = slot_at(set, ch);
        if (slot != NULL) write_slot(slot, NULL);
        if (seq_at(set, ch) != NULL) rj_clear_channel(set, ch);
    }
    return RJ_OK;
}

int rj_clear_all(rj_set *set) {
    int ch;
    if (set == NULL) return RJ_EINVAL;
    if (!(set->flags & RJ_OPEN_WRITE)) return RJ_EREADONLY;
    for (ch = 0; ch < RJ_CHANNEL_COUNT; ch++) {
        unsigned char *slot = slot_at(set, ch);
        if (slot != NULL) write_slot(slot, NULL);
        if (seq_at(set, ch) != NULL) rj_clear_channel(set, ch);
    }
    return RJ_OK;
}
