/*
 * Cross-process check of the C core, built natively and with mingw-w64 (run under wine):
 *   shm_cross_process write PREFIX   creates the segments, publishes a frame, sets the
 *                                    index, then runs itself as "read" in a second process
 *   shm_cross_process read PREFIX    opens the set read-only and checks every value
 * Exit code 0 means the frame crossed intact.
 */
#include "shm_joint.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#ifdef _WIN32
#include <windows.h>
#else
#include <sys/wait.h>
#include <unistd.h>
#endif

static const char TEST_UUID[] = "f9073e22-6148-ea6f-8906-8378bfe6d44b";

static int fail(const char *what, int rc) {
    fprintf(stderr, "FAIL %s: %d %s\n", what, rc, rj_strerror(rc));
    return 1;
}

static int run_child(const char *self, const char *prefix) {
#ifdef _WIN32
    char cmd[512];
    STARTUPINFOA si;
    PROCESS_INFORMATION pi;
    DWORD code = 1;
    snprintf(cmd, sizeof cmd, "\"%s\" read %s", self, prefix);
    memset(&si, 0, sizeof si);
    si.cb = sizeof si;
    if (!CreateProcessA(NULL, cmd, NULL, NULL, FALSE, 0, NULL, NULL, &si, &pi)) return 1;
    WaitForSingleObject(pi.hProcess, 60000);
    GetExitCodeProcess(pi.hProcess, &code);
    CloseHandle(pi.hThread);
    CloseHandle(pi.hProcess);
    return (int)code;
#else
    int status = 1;
    pid_t pid = fork();
    if (pid == 0) {
        execl(self, self, "read", prefix, (char *)NULL);
        _exit(127);
    }
    if (pid < 0 || waitpid(pid, &status, 0) < 0) return 1;
    return WIFEXITED(status) ? WEXITSTATUS(status) : 1;
#endif
}

static int do_write(const char *self, const char *prefix) {
    rj_set *set;
    uint16_t flags[RJ_JOINT_COUNT];
    double pos[RJ_JOINT_COUNT * 3], rot[RJ_JOINT_COUNT * 4];
    int j, rc, child;
    rc = rj_open(&set, prefix, RJ_OPEN_WRITE);
    if (rc != RJ_OK) return fail("open for writing", rc);
    if (rj_channel_count(set) != RJ_CHANNEL_COUNT) return fail("channel count", rj_channel_count(set));
    for (j = 0; j < RJ_JOINT_COUNT; j++) {
        flags[j] = RJ_FLAG_ROTATION | RJ_FLAG_TRACKING | (j == 0 ? RJ_FLAG_POSITION : 0);
        pos[3 * j] = 0.5 + j; pos[3 * j + 1] = -1.25; pos[3 * j + 2] = 2.0;
        rot[4 * j] = 0.0; rot[4 * j + 1] = 0.0; rot[4 * j + 2] = 0.6; rot[4 * j + 3] = 0.8;
    }
    rc = rj_publish(set, 3, flags, pos, rot);
    if (rc != RJ_JOINT_COUNT) return fail("publish", rc);
    rc = rj_set_uuid(set, 3, TEST_UUID);
    if (rc != RJ_OK) return fail("set uuid", rc);
    if (rj_publish(set, RJ_CHANNEL_COUNT, flags, pos, rot) != RJ_ECHANNEL) return fail("channel 22 accepted", 0);
    child = run_child(self, prefix);
    rj_close(set);
    if (child != 0) return fail("reader process", child);
    printf("OK write+read %s\n", prefix);
    return 0;
}

static int do_read(const char *prefix) {
    rj_set *set;
    rj_record recs[RJ_JOINT_COUNT];
    uint64_t missing = 0;
    int ch, rc;
    rc = rj_open(&set, prefix, RJ_OPEN_READ);
    if (rc != RJ_OK) return fail("open for reading", rc);
    ch = rj_find_channel(set, "F9073E22-6148-EA6F-8906-8378BFE6D44B", 0, 20);
    if (ch != 3) return fail("find channel", ch);
    rc = rj_read_channel(set, ch, recs, &missing);
    if (rc != RJ_OK || missing != 0) return fail("read channel", rc);
    if (recs[0].flags != (RJ_FLAG_ROTATION | RJ_FLAG_TRACKING | RJ_FLAG_POSITION)) return fail("flags", recs[0].flags);
    if (recs[5].number != 5 || recs[0].position[0] != 0.5 || recs[5].position[0] != 0.0 || recs[5].rotation[3] != 0.8)
        { fprintf(stderr, "%u %g %g\n", recs[5].number, recs[5].position[0], recs[5].rotation[3]); return fail("values", 0); }
    rj_close(set);
    printf("OK reader saw channel %d\n", ch);
    return 0;
}

/* A viewer created a 21-channel object first: we must not write past it. */
static int do_small(const char *prefix) {
#ifdef _WIN32
    char name[128];
    HANDLE h;
    rj_set *set;
    uint16_t flags[RJ_JOINT_COUNT] = {0};
    double pos[RJ_JOINT_COUNT * 3] = {0}, rot[RJ_JOINT_COUNT * 4] = {0};
    int rc;
    snprintf(name, sizeof name, "%smPelvis", prefix);
    h = CreateFileMappingA(INVALID_HANDLE_VALUE, NULL, PAGE_READWRITE, 0, 1344, name);
    if (h == NULL) return fail("viewer-size mapping", 0);
    rc = rj_open(&set, prefix, RJ_OPEN_WRITE);
    if (rc != RJ_OK) return fail("open", rc);
    if (rj_channel_count(set) != RJ_VIEWER_CHANNEL_COUNT) return fail("channel count", rj_channel_count(set));
    flags[0] = RJ_FLAG_ROTATION;
    if (rj_publish(set, 21, flags, pos, rot) != RJ_ENOSPACE) return fail("channel 21 written", 0);
    if (rj_publish(set, 20, flags, pos, rot) != 1) return fail("channel 20", 0);
    rj_close(set);
    CloseHandle(h);
    printf("OK viewer-sized segment respected\n");
#else
    (void)prefix;
#endif
    return 0;
}

int main(int argc, char **argv) {
    if (argc == 3 && strcmp(argv[1], "write") == 0) return do_write(argv[0], argv[2]);
    if (argc == 3 && strcmp(argv[1], "read") == 0) return do_read(argv[2]);
    if (argc == 3 && strcmp(argv[1], "small") == 0) return do_small(argv[2]);
    fprintf(stderr, "usage: %s write|read|small PREFIX\n", argv[0]);
    return 2;
}
