/* The playout buffer of one remote channel, without Python.
 *
 * Plain C99. The rules are those of rinions/net/client/playout.py (ChannelPlayout), which
 * stays the reference: each channel keeps its last frames on the sender's own time line (the
 * minute clock of msec) and shows, at a steady clock, the sender's motion a little in the
 * past: interpolated (positions lerp, rotations slerp), extrapolated for a bounded time over
 * a lost frame, then held. The delay adapts to the measured jitter (mode auto), is fixed
 * (mode fixed), or is not applied (mode off: figures only). Times are seconds of one
 * monotonic clock; frames are the receive path's arrays: flags[34], positions[34*3],
 * rotations[34*4] (x y z w), flags 0 on joints a datagram did not carry.
 *
 * Sans-I/O: nothing here reads a clock, a socket or shared memory. One thread uses a
 * playout at a time.
 */
#ifndef RINIONS_PLAYOUT_H
#define RINIONS_PLAYOUT_H

#include <stdint.h>

#define RN_PO_JOINTS 34
#define RN_PO_BUFFER 64  /* frames kept for interpolation */
#define RN_PO_WINDOW 128 /* frames the jitter and loss figures are measured over */
#define RN_PO_BINS 13    /* latency histogram bins: 12 upper edges, then everything above */

#define RN_PO_OFF 0
#define RN_PO_AUTO 1
#define RN_PO_FIXED 2

typedef struct rn_playout rn_playout;

/* The tuning of the rule, for the check against playout.py through the compiled library. */
typedef struct rn_playout_constants {
    int buffer, window, bins;
    double max_extrapolate, slew, hold_absorb, enter, leave, reset_ms, default_period_ms;
    double tick_s;
    double edges_ms[RN_PO_BINS - 1];
} rn_playout_constants;

/* What the status channel shows of one channel (milliseconds). */
typedef struct rn_playout_figures {
    int has_delay;    /* 0: no minute-clock delay known */
    double delay_ms;  /* minute-clock difference of the newest frame */
    double jitter_ms; /* p95 of transit above its minimum over the window */
    double loss;      /* fraction of the sender's frames missing over the window */
    double playout_ms;
    double period_ms;
    int64_t frames;
    int buffering;
    int64_t histogram[RN_PO_BINS];
} rn_playout_figures;

void rn_playout_get_constants(rn_playout_constants *out);

/* kind: RN_PO_OFF | RN_PO_AUTO | RN_PO_FIXED (fixed_ms above the fastest transit). NULL when
 * memory ran out. */
rn_playout *rn_playout_new(int kind, double fixed_ms);
void rn_playout_free(rn_playout *p);
void rn_playout_set_mode(rn_playout *p, int kind, double fixed_ms);
void rn_playout_reset(rn_playout *p);

/* A frame accepted by the channel rules at arrival (s), stamped msec; merged into the
 * channel's pose. has_delay / delay_ms: the minute-clock delay for the figures. */
void rn_playout_push(rn_playout *p, double arrival, int msec, const uint16_t *flags,
                     const double *positions, const double *rotations, int has_delay,
                     double delay_ms);
/* Move the delay towards its target at t; 1: show from the buffer now, 0: straight through. */
int rn_playout_update(rn_playout *p, double t);
/* What to show at t (call rn_playout_update first); 0 when there is nothing yet. */
int rn_playout_frame_at(rn_playout *p, double t, uint16_t *flags, double *positions,
                        double *rotations);
int rn_playout_buffering(const rn_playout *p);
/* 1 once a frame was pushed since the last reset. */
int rn_playout_has_frames(const rn_playout *p);
void rn_playout_get_figures(const rn_playout *p, rn_playout_figures *out);

#endif
