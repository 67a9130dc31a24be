/*
 * frame_writer.c - a test writer over the C core (csrc/shm_joint.c), driven line by line
 * from stdin, so the viewer harness can be checked where Python cannot reach the shared
 * memory (wine's mappings).  Frame k holds, for every joint j of all 34:
 *   rotation (k, j, -k, 1), position (k, j, 0.5), flags ROTATION|POSITION|TRACKING,
 * so a reader can tell the frame number of every record and spot a torn frame.
 *
 *   frame_writer PREFIX UUID      prints "ready" once frame 0 is out and slot 0 names UUID
 *   commands: publish | flat SECONDS | unindex | index | crash | quit
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "shm_joint.h"

#ifdef _WIN32
#include <windows.h>
static double seconds_now(void) {
    LARGE_INTEGER f, c;
    QueryPerformanceFrequency(&f);
    QueryPerformanceCounter(&c);
    return (double)c.QuadPart / (double)f.QuadPart;
}
static void die_now(void) { TerminateProcess(GetCurrentProcess(), 9); }
#else
#include <unistd.h>
static double seconds_now(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + ts.tv_nsec * 1e-9;
}
static void die_now(void) { _exit(9); } /* like kill -9: no rj_close, the index keeps the UUID */
#endif

static uint16_t flags[RJ_JOINT_COUNT];
static double positions[RJ_JOINT_COUNT * 3];
static double rotations[RJ_JOINT_COUNT * 4];

static int publish(rj_set *set, long k) {
    int j;
    for (j = 0; j < RJ_JOINT_COUNT; j++) {
        flags[j] = RJ_FLAG_ROTATION | RJ_FLAG_POSITION | RJ_FLAG_TRACKING;
        positions[3 * j] = (double)k;
        positions[3 * j + 1] = (double)j;
        positions[3 * j + 2] = 0.5;
        rotations[4 * j] = (double)k;
        rotations[4 * j + 1] = (double)j;
        rotations[4 * j + 2] = -(double)k;
        rotations[4 * j + 3] = 1.0;
    }
    return rj_publish(set, 0, flags, positions, rotations);
}

int main(int argc, char **argv) {
    rj_set *set = NULL;
    char line[128];
    long k = 0;
    int rc;
    if (argc != 3) {
        fprintf(stderr, "usage: frame_writer PREFIX UUID\n");
        return 2;
    }
    rc = rj_open(&set, argv[1], RJ_OPEN_WRITE);
    if (rc != RJ_OK) {
        printf("error open: %s\n", rj_strerror(rc));
        return 1;
    }
    publish(set, k);
    rc = rj_set_uuid(set, 0, argv[2]);
    if (rc != RJ_OK) {
        printf("error uuid: %s\n", rj_strerror(rc));
        return 1;
    }
    printf("ready\n");
    fflush(stdout);
    while (fgets(line, sizeof line, stdin) != NULL) {
        double seconds;
        if (strncmp(line, "publish", 7) == 0) {
            publish(set, ++k);
            printf("%ld\n", k);
        } else if (sscanf(line, "flat %lf", &seconds) == 1) {
            double end = seconds_now() + seconds;
            long frames = 0;
            while (seconds_now() < end) { /* as fast as it can: one clock read per 64 frames */
                int i;
                for (i = 0; i < 64; i++) publish(set, ++k);
                frames += 64;
            }
            printf("%ld %ld\n", frames, k);
        } else if (strncmp(line, "unindex", 7) == 0) {
            rj_set_uuid(set, 0, NULL);
            printf("ok\n");
        } else if (strncmp(line, "index", 5) == 0) {
            rj_set_uuid(set, 0, argv[2]);
            printf("ok\n");
        } else if (strncmp(line, "crash", 5) == 0) {
            fflush(stdout);
            die_now();
        } else if (strncmp(line, "quit", 4) == 0) {
            break;
        } else {
            printf("error unknown command\n");
        }
        fflush(stdout);
    }
    rj_close(set); /* clean: zero-fill, index cleared */
    printf("closed\n");
    fflush(stdout);
    return 0;
}
