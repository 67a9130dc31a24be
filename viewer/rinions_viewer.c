/*
 * rinions_viewer.c - the Rinions reader for viewer code; see rinions_viewer.h.
 * Read-only mappings of the 19 viewer joint segments and AnimationIndex (spec 1.1),
 * Windows named file mappings or POSIX shm_open names, each opened once and kept.
 */
#include "rinions_viewer.h"

#include <stdlib.h>
#include <string.h>

#ifdef _WIN32
#include <windows.h>
#else
#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>
#endif

/* ---- memory ordering: the same seqlock discipline as the writer (csrc/shm_joint.c) ---- */
#if defined(_MSC_VER) && !defined(__clang__)
static uint32_t rv_load_u32_acquire(const volatile uint32_t *p) { uint32_t v = *p; MemoryBarrier(); return v; }
static uint32_t rv_load_u32_relaxed(const volatile uint32_t *p) { return *p; }
static uint64_t rv_load_u64(const volatile uint64_t *p) { return *p; }
static void rv_fence_acquire(void) { MemoryBarrier(); }
static void rv_cpu_relax(void) { YieldProcessor(); }
#else
static uint32_t rv_load_u32_acquire(const uint32_t *p) { return __atomic_load_n(p, __ATOMIC_ACQUIRE); }
static uint32_t rv_load_u32_relaxed(const uint32_t *p) { return __atomic_load_n(p, __ATOMIC_RELAXED); }
static uint64_t rv_load_u64(const uint64_t *p) { return __atomic_load_n(p, __ATOMIC_RELAXED); }
static void rv_fence_acquire(void) { __atomic_thread_fence(__ATOMIC_ACQUIRE); }
#if defined(__x86_64__) || defined(__i386__)
static void rv_cpu_relax(void) { __builtin_ia32_pause(); }
#else
static void rv_cpu_relax(void) { __atomic_signal_fence(__ATOMIC_SEQ_CST); }
#endif
#endif

/* The 19 joints of spec 1.7 with their SHM joint (segment) numbers (spec 1.1). */
static const struct {
    const char *name;
    int segment;
} RV_JOINTS[RV_JOINT_COUNT] = {
    {"mPelvis", 0},        {"mTorso", 1},         {"mChest", 2},        {"mNeck", 3},
    {"mHead", 4},          {"mCollarLeft", 10},   {"mShoulderLeft", 11}, {"mElbowLeft", 12},
    {"mWristLeft", 13},    {"mCollarRight", 15},  {"mShoulderRight", 16}, {"mElbowRight", 17},
    {"mWristRight", 18},   {"mHipLeft", 20},      {"mKneeLeft", 21},    {"mAnkleLeft", 22},
    {"mHipRight", 25},     {"mKneeRight", 26},    {"mAnkleRight", 27},
};
#define RV_INDEX_NAME "AnimationIndex"
#define RV_MAPS (RV_JOINT_COUNT + 1) /* map RV_JOINT_COUNT is the index */
#define RV_WORDS (RJ_RECORD_SIZE / 8)

typedef struct rv_map {
    const unsigned char *base;
    size_t size;
#ifdef _WIN32
    HANDLE handle;
#else
    int fd;
#endif
} rv_map;

struct rv_source {
    rv_map map[RV_MAPS];
    char prefix[RJ_MAX_PREFIX + 1];
    double stale_seconds;
    double next_refresh;
    int refreshed; /* 0 until the first refresh */
    uint32_t seq_last[RJ_CHANNEL_COUNT];
    double seq_since[RJ_CHANNEL_COUNT];
    unsigned char seq_seen[RJ_CHANNEL_COUNT];
};

/* ---- names ---------------------------------------------------------------------------- */
static const char *map_name(int m) { return m == RV_JOINT_COUNT ? RV_INDEX_NAME : RV_JOINTS[m].name; }

static void make_name(const rv_source *s, int m, char *out, size_t cap) {
    size_t at = 0, i;
    const char *name = map_name(m);
#ifndef _WIN32
    out[at++] = '/';
#endif
    for (i = 0; s->prefix[i] != '\0' && at + 1 < cap; i++) out[at++] = s->prefix[i];
    for (i = 0; name[i] != '\0' && at + 1 < cap; i++) out[at++] = name[i];
    out[at] = '\0';
}

static int prefix_ok(const char *p) {
    size_t i;
    for (i = 0; p[i] != '\0'; i++) {
        char c = p[i];
        int ok = (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9') ||
                 c == '_' || c == '-' || c == '.';
        if (!ok || i >= RJ_MAX_PREFIX) return 0;
    }
    return 1;
}

/* ---- platform: open / close one read-only mapping -------------------------------------- */
#ifdef _WIN32
static void unmap(rv_map *mp) {
    if (mp->base != NULL) UnmapViewOfFile((LPCVOID)mp->base);
    if (mp->handle != NULL) CloseHandle(mp->handle);
    mp->base = NULL;
    mp->handle = NULL;
    mp->size = 0;
}

static void try_map(const rv_source *s, rv_map *mp, int m) {
    char name[RJ_MAX_PREFIX + 32];
    MEMORY_BASIC_INFORMATION info;
    HANDLE h;
    void *view;
    make_name(s, m, name, sizeof name);
    h = OpenFileMappingA(FILE_MAP_READ, FALSE, name);
    if (h == NULL) return; /* not there (yet): retried at the next refresh */
    view = MapViewOfFile(h, FILE_MAP_READ, 0, 0, 0);
    if (view == NULL) { CloseHandle(h); return; }
    /* whole pages: a 21-channel object of an old viewer reads as zeros past its end */
    if (VirtualQuery(view, &info, sizeof info) == 0) info.RegionSize = 0;
    mp->base = (const unsigned char *)view;
    mp->handle = h;
    mp->size = (size_t)info.RegionSize;
}

/* Windows objects live while anyone holds them: a restarted writer opens ours again. */
static int replaced(const rv_map *mp) { (void)mp; return 0; }
#else
static void unmap(rv_map *mp) {
    if (mp->base != NULL) munmap((void *)mp->base, mp->size);
    if (mp->fd >= 0) close(mp->fd);
    mp->base = NULL;
    mp->fd = -1;
    mp->size = 0;
}

static void try_map(const rv_source *s, rv_map *mp, int m) {
    char name[RJ_MAX_PREFIX + 32];
    struct stat st;
    void *view;
    int fd;
    make_name(s, m, name, sizeof name);
    fd = shm_open(name, O_RDONLY, 0);
    if (fd < 0) return; /* not there (yet): retried at the next refresh */
    if (fstat(fd, &st) != 0 || st.st_size < RJ_RECORD_SIZE) { close(fd); return; } /* being created */
    view = mmap(NULL, (size_t)st.st_size, PROT_READ, MAP_SHARED, fd, 0);
    if (view == MAP_FAILED) { close(fd); return; }
    mp->base = (const unsigned char *)view;
    mp->fd = fd;
    mp->size = (size_t)st.st_size;
}

/* Unlinked by a writer that exited cleanly: a new writer will create new segments. */
static int replaced(const rv_map *mp) {
    struct stat st;
    return mp->fd >= 0 && fstat(mp->fd, &st) == 0 && st.st_nlink == 0;
}
#endif

/* One system call when all is mapped: a writer that exits cleanly unlinks every segment,
 * so a replaced index means a new set; then map whatever is missing. */
static void refresh(rv_source *s, double now) {
    int m;
    if (s->map[RV_JOINT_COUNT].base != NULL && replaced(&s->map[RV_JOINT_COUNT]))
        for (m = 0; m < RV_MAPS; m++) unmap(&s->map[m]);
    for (m = 0; m < RV_MAPS; m++)
        if (s->map[m].base == NULL) try_map(s, &s->map[m], m);
    s->next_refresh = now + RV_REFRESH_SECONDS;
    s->refreshed = 1;
}

/* ---- source ----------------------------------------------------------------------------- */
int rv_source_open(rv_source **out, const char *prefix) {
    rv_source *s;
    int m;
    if (out == NULL) return RJ_EINVAL;
    *out = NULL;
    if (prefix == NULL) {
        prefix = getenv("RINIONS_SHM_PREFIX");
        if (prefix == NULL) prefix = "";
    }
    if (!prefix_ok(prefix)) return RJ_EINVAL;
    s = (rv_source *)calloc(1, sizeof *s);
    if (s == NULL) return RJ_ESYS;
    for (m = 0; m < RV_MAPS; m++) {
#ifdef _WIN32
        s->map[m].handle = NULL;
#else
        s->map[m].fd = -1;
#endif
    }
    memcpy(s->prefix, prefix, strlen(prefix) + 1);
    s->stale_seconds = RV_DEFAULT_STALE_SECONDS;
    *out = s;
    return RJ_OK;
}

void rv_source_close(rv_source *source) {
    int m;
    if (source == NULL) return;
    for (m = 0; m < RV_MAPS; m++) unmap(&source->map[m]);
    free(source);
}

void rv_source_set_stale_seconds(rv_source *source, double seconds) {
    if (source != NULL) source->stale_seconds = seconds;
}

int rv_source_mapped(const rv_source *source) {
    int m, n = 0;
    if (source == NULL) return 0;
    for (m = 0; m < RV_MAPS; m++) n += source->map[m].base != NULL;
    return n;
}

/* ---- joints ----------------------------------------------------------------------------- */
int rv_joint_slot(const char *joint_name) {
    int s;
    if (joint_name == NULL) return RV_NO_JOINT;
    for (s = 0; s < RV_JOINT_COUNT; s++)
        if (strcmp(joint_name, RV_JOINTS[s].name) == 0) return s;
    return RV_NO_JOINT;
}

const char *rv_slot_name(int slot) {
    return slot >= 0 && slot < RV_JOINT_COUNT ? RV_JOINTS[slot].name : NULL;
}

int rv_slot_segment(int slot) {
    return slot >= 0 && slot < RV_JOINT_COUNT ? RV_JOINTS[slot].segment : -1;
}

/* ---- motion ----------------------------------------------------------------------------- */
static char lower(char c) { return (c >= 'A' && c <= 'Z') ? (char)(c - 'A' + 'a') : c; }

int rv_motion_init(rv_motion *motion, const char *uuid) {
    int i;
    if (motion == NULL) return RJ_EINVAL;
    memset(motion, 0, sizeof *motion);
    motion->channel = -1;
    motion->state = RV_STATE_OFF;
    if (uuid == NULL) return RJ_EUUID;
    for (i = 0; i < RJ_UUID_LENGTH; i++) {
        if (uuid[i] <= ' ' || (unsigned char)uuid[i] > '~') {
            motion->uuid[0] = '\0';
            return RJ_EUUID;
        }
        motion->uuid[i] = lower(uuid[i]);
    }
    if (uuid[RJ_UUID_LENGTH] != '\0') {
        motion->uuid[0] = '\0';
        return RJ_EUUID;
    }
    motion->uuid[RJ_UUID_LENGTH] = '\0';
    return RJ_OK;
}

static void load_words(uint64_t *dst, const unsigned char *src, int words) {
    int i;
    for (i = 0; i < words; i++) dst[i] = rv_load_u64((const uint64_t *)(const void *)(src + 8 * i));
}

/* Channels usable in a mapping of this record size (all 22 when Rinions made it). */
static int channels_in(const rv_map *mp, size_t record) {
    size_t n = mp->base == NULL ? 0 : mp->size / record;
    return n > RJ_CHANNEL_COUNT ? RJ_CHANNEL_COUNT : (int)n;
}

/* First index slot naming the UUID: slot 0 (local) wins over a network echo (spec 1.7). */
static int find_channel(const rv_source *s, const rv_motion *motion) {
    const rv_map *idx = &s->map[RV_JOINT_COUNT];
    int ch, i, channels = channels_in(idx, RJ_INDEX_RECORD_SIZE);
    if (motion->uuid[0] == '\0') return -1;
    for (ch = 0; ch < channels; ch++) {
        uint64_t w[RJ_INDEX_RECORD_SIZE / 8];
        const char *text = (const char *)w;
        const unsigned char *slot = idx->base + (size_t)ch * RJ_INDEX_RECORD_SIZE;
        load_words(w, slot, 1); /* most slots are empty or differ in the first 8 characters */
        if (text[0] == '\0') continue;
        for (i = 0; i < 8; i++)
            if (lower(text[i]) != motion->uuid[i]) break;
        if (i < 8) continue;
        load_words(w + 1, slot + 8, RJ_INDEX_RECORD_SIZE / 8 - 1);
        for (i = 8; i < RJ_UUID_LENGTH; i++)
            if (lower(text[i]) != motion->uuid[i]) break;
        if (i == RJ_UUID_LENGTH) return ch;
    }
    return -1;
}

static int finite_word(uint64_t w) { return ((w >> 52) & 0x7ffu) != 0x7ffu; }

static double word_double(uint64_t w) {
    double d;
    memcpy(&d, &w, sizeof d);
    return d;
}

/* Take one consistently read frame; unusable records keep the keyframes (spec 9.1.9). */
static void commit(rv_motion *motion, const uint64_t rec[RV_JOINT_COUNT][RV_WORDS], uint32_t present) {
    int s, k;
    uint32_t rot_ok = 0, pos_ok = 0;
    for (s = 0; s < RV_JOINT_COUNT; s++) {
        const uint64_t *r = rec[s];
        uint16_t flags = (uint16_t)(r[0] & 0xffffu); /* little-endian: bytes 0-1 */
        int finite = 1;
        double norm = 0.0;
        if (!(present & (1u << s))) continue;
        for (k = 1; k < RV_WORDS; k++) finite &= finite_word(r[k]);
        if (!finite) continue;
        if (flags & RJ_FLAG_ROTATION) {
            for (k = 0; k < 4; k++) {
                motion->rotation[s][k] = word_double(r[4 + k]);
                norm += motion->rotation[s][k] * motion->rotation[s][k];
            }
            if (norm > 1e-12) rot_ok |= 1u << s; /* an all-zero quaternion is no rotation */
        }
        /* The original writer's channel 0 shows only ROTATION for the pelvis although its
         * position is valid (spec 9.1.3): accept the pelvis position on either bit. */
        if ((flags & RJ_FLAG_POSITION) || (RV_JOINTS[s].segment == 0 && (flags & RJ_FLAG_ROTATION))) {
            for (k = 0; k < 3; k++) motion->position[s][k] = word_double(r[1 + k]);
            pos_ok |= 1u << s;
        }
    }
    motion->rotation_ok = rot_ok;
    motion->position_ok = pos_ok;
}

static void go_off(rv_motion *motion, int state) {
    motion->state = state;
    motion->rotation_ok = 0;
    motion->position_ok = 0;
}

int rv_update(rv_source *source, rv_motion *motion, double now) {
    uint64_t rec[RV_JOINT_COUNT][RV_WORDS];
    const uint32_t *seq = NULL;
    uint32_t present = 0;
    size_t offset;
    int ch, s, attempt;
    if (motion == NULL) return RV_STATE_OFF;
    if (source == NULL) {
        go_off(motion, RV_STATE_OFF);
        return motion->state;
    }
    if (!source->refreshed || now >= source->next_refresh || now < source->next_refresh - 2 * RV_REFRESH_SECONDS)
        refresh(source, now);

    /* 1. the index, every frame (a cleared slot turns the motion back to its keyframes) */
    ch = find_channel(source, motion);
    if (ch != motion->channel) go_off(motion, RV_STATE_OFF); /* no values of another channel */
    motion->channel = ch;
    if (ch < 0) {
        go_off(motion, RV_STATE_OFF);
        return motion->state;
    }
    offset = (size_t)ch * RJ_RECORD_SIZE;
    if (channels_in(&source->map[0], RJ_RECORD_SIZE) > ch)
        seq = (const uint32_t *)(const void *)(source->map[0].base + offset + RJ_REC_OFF_SEQ);

    /* 2. the writer is alive while its seqlock counter moves (0: a writer without it) */
    if (seq != NULL && source->stale_seconds > 0) {
        uint32_t now_seq = rv_load_u32_relaxed(seq);
        if (!source->seq_seen[ch] || now_seq != source->seq_last[ch]) {
            source->seq_seen[ch] = 1;
            source->seq_last[ch] = now_seq;
            source->seq_since[ch] = now;
        } else if (now_seq != 0 && now - source->seq_since[ch] > source->stale_seconds) {
            go_off(motion, RV_STATE_STALE);
            return motion->state;
        }
    }

    /* 3. one consistent copy of the 19 records, a bounded number of tries */
    for (s = 0; s < RV_JOINT_COUNT; s++)
        if (channels_in(&source->map[s], RJ_RECORD_SIZE) > ch) present |= 1u << s;
    for (attempt = 0; attempt < RV_READ_ATTEMPTS; attempt++) {
        uint32_t s1 = 0, s2 = 0;
        int spin;
        if (seq != NULL) {
            s1 = rv_load_u32_acquire(seq);
            for (spin = 0; (s1 & 1u) && spin < RV_SPIN_LIMIT; spin++) {
                rv_cpu_relax();
                s1 = rv_load_u32_acquire(seq);
            }
            if (s1 & 1u) continue;
        }
        for (s = 0; s < RV_JOINT_COUNT; s++) {
            if (present & (1u << s)) load_words(rec[s], source->map[s].base + offset, RV_WORDS);
            else memset(rec[s], 0, sizeof rec[s]);
        }
        if (seq != NULL) {
            rv_fence_acquire();
            s2 = rv_load_u32_relaxed(seq);
            if (s1 != s2) continue;
        }
        commit(motion, (const uint64_t(*)[RV_WORDS])rec, present);
        motion->state = RV_STATE_LIVE;
        motion->frames_live++;
        return motion->state;
    }
    motion->state = RV_STATE_BUSY; /* keep the previous frame's values */
    motion->frames_busy++;
    return motion->state;
}

int rv_rotation(const rv_motion *motion, int slot, double out[4]) {
    if (motion == NULL || out == NULL || slot < 0 || slot >= RV_JOINT_COUNT) return 0;
    if (motion->state != RV_STATE_LIVE && motion->state != RV_STATE_BUSY) return 0;
    if (!(motion->rotation_ok & (1u << slot))) return 0;
    memcpy(out, motion->rotation[slot], sizeof motion->rotation[slot]);
    return 1;
}

int rv_position(const rv_motion *motion, int slot, double out[3]) {
    if (motion == NULL || out == NULL || slot < 0 || slot >= RV_JOINT_COUNT) return 0;
    if (motion->state != RV_STATE_LIVE && motion->state != RV_STATE_BUSY) return 0;
    if (!(motion->position_ok & (1u << slot))) return 0;
    memcpy(out, motion->position[slot], sizeof motion->position[slot]);
    return 1;
}

int rv_scale(const rv_motion *motion, int slot, double out[3]) {
    (void)motion;
    (void)slot;
    (void)out;
    return 0;
}
