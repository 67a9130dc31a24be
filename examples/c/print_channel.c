/*
 * print_channel - read Rinions shared memory the way the patched viewer does.
 *
 *   cc -Icsrc examples/c/print_channel.c csrc/shm_joint.c -o print_channel   (add -lrt on old glibc)
 *   ./print_channel [UUID] [PREFIX]
 *
 * Looks the animation UUID (default: the Rinions default UUID) up in index slots 0..20,
 * first match wins, then prints rotation (x y z w) and position of the 19 joints the
 * viewer overrides; a missing segment reads as identity rotation and zero position.
 */
#include "shm_joint.h"

#include <stdio.h>
#include <stdlib.h>

static const int VIEWER_JOINTS[19] = {0, 1, 2, 3, 4, 10, 11, 12, 13, 15, 16, 17, 18, 20, 21, 22, 25, 26, 27};

int main(int argc, char **argv) {
    const char *uuid = argc > 1 ? argv[1] : "f9073e22-6148-ea6f-8906-8378bfe6d44b";
    const char *prefix = argc > 2 ? argv[2] : "";
    rj_set *set;
    rj_record recs[RJ_JOINT_COUNT];
    uint64_t missing = 0;
    int i, channel, rc;

    rc = rj_open(&set, prefix, RJ_OPEN_READ);
    if (rc != RJ_OK) {
        fprintf(stderr, "cannot open shared memory: %s\n", rj_strerror(rc));
        return 1;
    }
    channel = rj_find_channel(set, uuid, 0, RJ_VIEWER_CHANNEL_COUNT - 1);
    if (channel < 0) {
        printf("%s: not in the index (the viewer plays the keyframes)\n", uuid);
        rj_close(set);
        return 2;
    }
    rc = rj_read_channel(set, channel, recs, &missing);
    if (rc != RJ_OK) {
        fprintf(stderr, "read failed: %s\n", rj_strerror(rc));
        rj_close(set);
        return 1;
    }
    printf("channel %d\n", channel);
    for (i = 0; i < 19; i++) {
        int j = VIEWER_JOINTS[i];
        const rj_record *r = &recs[j];
        if (missing & ((uint64_t)1 << j)) {
            printf("%-16s flags=0x0000 rot=(0 0 0 1) pos=(0 0 0) [no segment]\n", rj_segment_name(j));
            continue;
        }
        printf("%-16s flags=0x%04x rot=(%.6f %.6f %.6f %.6f) pos=(%.6f %.6f %.6f)\n", rj_segment_name(j),
               r->flags, r->rotation[0], r->rotation[1], r->rotation[2], r->rotation[3], r->position[0],
               r->position[1], r->position[2]);
    }
    rj_close(set);
    return 0;
}
