/* One remote channel's playout buffer; see playout.h and rinions/net/client/playout.py. */
#include "playout.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "_wire.h"

#define PO_MAX_EXTRAPOLATE 1.5 /* frame periods shown past the newest frame before holding */
#define PO_SLEW 0.1            /* s of delay change per s of wall time */
#define PO_HOLD_ABSORB 0.25    /* s a hold may add to the delay before the motion snaps */
#define PO_ENTER 1.0           /* auto buffers once jitter p95 exceeds this many periods ... */
#define PO_LEAVE 0.6           /* ... and goes straight through again below this many */
#define PO_RESET_MS 5000       /* a sender-time step this large restarts the channel */
#define PO_DEFAULT_PERIOD_MS (1000.0 / 30)
#define PO_TICK_S 0.008        /* s between writes of a buffered channel (125 Hz) */
#define PO_EPS 1e-8            /* quat.EPS: a shorter quaternion becomes identity */

static const double po_edges_ms[RN_PO_BINS - 1] = {1, 2, 5, 10, 20, 50, 100, 150, 200, 300, 500, 1000};

typedef struct po_pose {
    uint16_t flags[RN_PO_JOINTS];
    double positions[RN_PO_JOINTS * 3];
    double rotations[RN_PO_JOINTS * 4];
} po_pose;

/* A ring of doubles (collections.deque with maxlen), with its values also kept sorted so a
 * percentile costs no sort per frame. */
typedef struct po_ring {
    double v[RN_PO_WINDOW];
    double sorted[RN_PO_WINDOW];
    int start, count, cap;
} po_ring;

struct rn_playout {
    int kind;
    double fixed_ms;
    double times[RN_PO_BUFFER]; /* sender time, s (unwrapped); ring with the frames */
    po_pose frames[RN_PO_BUFFER];
    int f_start, f_count;
    po_ring transits, steps;
    int has_last_msec, last_msec;
    double sender_s;
    int has_latency;
    double latency; /* effective base + delay, s */
    int has_last_t;
    double last_t;
    int buffering;
    po_pose state; /* the merged pose: slots absent from a datagram kept */
    int has_delay;
    double delay_ms;
    int64_t histogram[RN_PO_BINS];
    int64_t frames_total;
    double period, jitter, base;
    double scratch[RN_PO_WINDOW];
};

void rn_playout_get_constants(rn_playout_constants *out)
{
    if (out == NULL)
        return;
    out->buffer = RN_PO_BUFFER;
    out->window = RN_PO_WINDOW;
    out->bins = RN_PO_BINS;
    out->max_extrapolate = PO_MAX_EXTRAPOLATE;
    out->slew = PO_SLEW;
    out->hold_absorb = PO_HOLD_ABSORB;
    out->enter = PO_ENTER;
    out->leave = PO_LEAVE;
    out->reset_ms = PO_RESET_MS;
    out->default_period_ms = PO_DEFAULT_PERIOD_MS;
    out->tick_s = PO_TICK_S;
    memcpy(out->edges_ms, po_edges_ms, sizeof po_edges_ms);
}

/* The first index of sorted[0..n) whose value is not below x. */
static int sorted_lower(const double *sorted, int n, double x)
{
    int lo = 0, hi = n;
    while (lo < hi) {
        int mid = (lo + hi) / 2;
        if (sorted[mid] < x)
            lo = mid + 1;
        else
            hi = mid;
    }
    return lo;
}

static void ring_push(po_ring *r, double x)
{
    int n = r->count, i;
    if (n < r->cap) {
        r->v[(r->start + n) % r->cap] = x;
        r->count++;
    } else { /* the oldest value leaves the sorted copy too */
        i = sorted_lower(r->sorted, n, r->v[r->start]);
        memmove(&r->sorted[i], &r->sorted[i + 1], (size_t)(n - 1 - i) * sizeof(double));
        n--;
        r->v[r->start] = x;
        r->start = (r->start + 1) % r->cap;
    }
    i = sorted_lower(r->sorted, n, x);
    memmove(&r->sorted[i + 1], &r->sorted[i], (size_t)(n - i) * sizeof(double));
    r->sorted[i] = x;
}

static double ring_at(const po_ring *r, int i) { return r->v[(r->start + i) % r->cap]; }

/* numpy.percentile(values, q) with its default ("linear") method, values sorted in place. */
static double percentile_sorted(const double *v, int n, double q)
{
    double quantile = q / 100.0;
    double index = (n - 1) * quantile;
    int lo;
    double t, a, b;
    if (index <= 0)
        return v[0];
    if (index >= n - 1)
        return v[n - 1];
    lo = (int)floor(index);
    t = index - lo;
    a = v[lo];
    b = v[lo + 1];
    return t >= 0.5 ? b - (b - a) * (1.0 - t) : a + (b - a) * t;
}

static void pose_identity(po_pose *p)
{
    int j;
    memset(p, 0, sizeof *p);
    for (j = 0; j < RN_PO_JOINTS; j++)
        p->rotations[4 * j + 3] = 1.0;
}

void rn_playout_reset(rn_playout *p)
{
    int kind;
    double fixed_ms;
    if (p == NULL)
        return;
    kind = p->kind;
    fixed_ms = p->fixed_ms;
    memset(p, 0, sizeof *p);
    p->kind = kind;
    p->fixed_ms = fixed_ms;
    p->transits.cap = RN_PO_WINDOW;
    p->steps.cap = RN_PO_WINDOW;
    pose_identity(&p->state);
    p->period = PO_DEFAULT_PERIOD_MS / 1000.0;
}

rn_playout *rn_playout_new(int kind, double fixed_ms)
{
    rn_playout *p = (rn_playout *)calloc(1, sizeof *p);
    if (p == NULL)
        return NULL;
    p->kind = kind;
    p->fixed_ms = fixed_ms;
    rn_playout_reset(p);
    return p;
}

void rn_playout_free(rn_playout *p) { free(p); }

void rn_playout_set_mode(rn_playout *p, int kind, double fixed_ms)
{
    if (p == NULL)
        return;
    p->kind = kind;
    p->fixed_ms = fixed_ms;
}

static double po_target_delay(const rn_playout *p)
{
    if (p->kind == RN_PO_OFF)
        return 0.0;
    if (p->kind == RN_PO_FIXED)
        return p->fixed_ms / 1000.0;
    if (p->jitter > PO_ENTER * p->period || (p->buffering && p->jitter > PO_LEAVE * p->period))
        return p->jitter + 0.5 * p->period;
    return 0.0;
}

static double po_playout_ms(const rn_playout *p)
{
    double ms;
    if (!p->buffering || !p->has_latency || p->transits.count == 0)
        return 0.0;
    ms = (p->latency - p->base) * 1000.0;
    return ms > 0.0 ? ms : 0.0;
}

/* The window's figures, once per frame (not per tick). */
static void po_refresh(rn_playout *p)
{
    int i, n;
    double *s = p->scratch;
    n = p->steps.count;
    if (n > 0) {
        p->period = percentile_sorted(p->steps.sorted, n, 10.0);
    } else {
        p->period = PO_DEFAULT_PERIOD_MS / 1000.0;
    }
    n = p->transits.count;
    if (n < 2) {
        p->jitter = 0.0;
        p->base = ring_at(&p->transits, n - 1);
        return;
    }
    p->base = p->transits.sorted[0];
    for (i = 0; i < n; i++) /* as numpy: the percentile of the differences */
        s[i] = p->transits.sorted[i] - p->base;
    p->jitter = percentile_sorted(s, n, 95.0);
}

void rn_playout_push(rn_playout *p, double arrival, int msec, const uint16_t *flags,
                     const double *positions, const double *rotations, int has_delay,
                     double delay_ms)
{
    int j, slot, bin;
    if (p == NULL)
        return;
    if (p->has_last_msec) {
        int step = rn_wire_minute_delta(msec, p->last_msec);
        if (step <= 0 || step > PO_RESET_MS) {
            rn_playout_reset(p);
        } else {
            p->sender_s += step / 1000.0;
            ring_push(&p->steps, step / 1000.0);
        }
    }
    p->has_last_msec = 1;
    p->last_msec = msec;
    for (j = 0; j < RN_PO_JOINTS; j++) {
        if (flags[j] == 0)
            continue;
        p->state.flags[j] = flags[j];
        memcpy(&p->state.positions[3 * j], &positions[3 * j], 3 * sizeof(double));
        memcpy(&p->state.rotations[4 * j], &rotations[4 * j], 4 * sizeof(double));
    }
    if (p->f_count < RN_PO_BUFFER) {
        slot = (p->f_start + p->f_count) % RN_PO_BUFFER;
        p->f_count++;
    } else {
        slot = p->f_start;
        p->f_start = (p->f_start + 1) % RN_PO_BUFFER;
    }
    p->times[slot] = p->sender_s;
    p->frames[slot] = p->state;
    ring_push(&p->transits, arrival - p->sender_s);
    p->frames_total++;
    p->has_delay = has_delay;
    p->delay_ms = delay_ms;
    po_refresh(p);
    if (has_delay) {
        double shown = delay_ms + po_playout_ms(p);
        for (bin = 0; bin < RN_PO_BINS - 1 && po_edges_ms[bin] <= shown; bin++)
            ;
        p->histogram[bin]++;
    }
}

static void po_slew(rn_playout *p, double t, double target)
{
    double dt = t - (p->has_last_t ? p->last_t : t), step, d;
    if (dt < 0)
        dt = 0;
    p->has_last_t = 1;
    p->last_t = t;
    step = PO_SLEW * dt;
    d = target - p->latency;
    p->latency += d < -step ? -step : (d > step ? step : d);
}

int rn_playout_update(rn_playout *p, double t)
{
    double base, target;
    if (p == NULL || p->transits.count == 0)
        return 0;
    base = p->base;
    target = po_target_delay(p);
    if (target <= 0 && (p->kind == RN_PO_AUTO || p->kind == RN_PO_OFF)) {
        if (p->buffering && p->has_latency) {
            /* leave only once the slewed delay is (almost) down to the fastest transit */
            po_slew(p, t, base);
            if (p->latency - base > 0.002)
                return 1;
        }
        p->buffering = 0;
        p->has_latency = 0;
        p->has_last_t = 1;
        p->last_t = t;
        return 0;
    }
    if (!p->buffering) {
        p->buffering = 1;
        p->has_latency = 1;
        p->latency = ring_at(&p->transits, p->transits.count - 1); /* continue from now */
        p->has_last_t = 1;
        p->last_t = t;
    }
    po_slew(p, t, base + target);
    return 1;
}

static const po_pose *po_frame(const rn_playout *p, int i)
{
    return &p->frames[(p->f_start + i) % RN_PO_BUFFER];
}

static double po_time(const rn_playout *p, int i) { return p->times[(p->f_start + i) % RN_PO_BUFFER]; }

/* quat.slerp of one joint, then quat.normalize. */
static void po_slerp(const double *a, const double *b_in, double u, double *out)
{
    double b[4], dot = 0, theta, s, wa, wb, n = 0;
    int k;
    for (k = 0; k < 4; k++)
        dot += b_in[k] * a[k];
    for (k = 0; k < 4; k++)
        b[k] = dot < 0 ? -b_in[k] : b_in[k];
    dot = 0;
    for (k = 0; k < 4; k++)
        dot += a[k] * b[k];
    if (dot > 1.0)
        dot = 1.0;
    if (dot < -1.0)
        dot = -1.0;
    theta = acos(dot);
    s = sin(theta);
    if (s < 1e-6) {
        wa = 1.0 - u;
        wb = u;
    } else {
        wa = sin((1.0 - u) * theta) / s;
        wb = sin(u * theta) / s;
    }
    for (k = 0; k < 4; k++) {
        out[k] = wa * a[k] + wb * b[k];
        n += out[k] * out[k];
    }
    n = sqrt(n);
    if (n > PO_EPS) {
        for (k = 0; k < 4; k++)
            out[k] /= n;
    } else {
        out[0] = out[1] = out[2] = 0.0;
        out[3] = 1.0;
    }
}

/* Positions lerp, rotations slerp at u (past 1: extrapolated along a -> b). */
static void po_blend(const po_pose *a, const po_pose *b, double u, double *positions,
                     double *rotations)
{
    int j, k;
    memcpy(positions, b->positions, sizeof b->positions);
    memcpy(rotations, b->rotations, sizeof b->rotations);
    for (j = 0; j < RN_PO_JOINTS; j++) {
        if (a->flags[j] == 0 || b->flags[j] == 0)
            continue;
        for (k = 0; k < 3; k++) {
            double pa = a->positions[3 * j + k];
            positions[3 * j + k] = pa + (b->positions[3 * j + k] - pa) * u;
        }
        po_slerp(&a->rotations[4 * j], &b->rotations[4 * j], u, &rotations[4 * j]);
    }
}

int rn_playout_frame_at(rn_playout *p, double t, uint16_t *flags, double *positions,
                        double *rotations)
{
    double latency, show, limit, first, last;
    const po_pose *newest;
    int n, i;
    if (p == NULL || p->f_count == 0)
        return 0;
    n = p->f_count;
    latency = p->has_latency ? p->latency : ring_at(&p->transits, p->transits.count - 1);
    show = t - latency;
    first = po_time(p, 0);
    last = po_time(p, n - 1);
    limit = last + PO_MAX_EXTRAPOLATE * p->period;
    if (show > limit && p->has_latency) {
        /* a hold: the show clock waits with it, up to PO_HOLD_ABSORB beyond the target */
        double room = p->base + po_target_delay(p) + PO_HOLD_ABSORB - p->latency;
        double extra = show - limit;
        if (room < 0)
            room = 0;
        if (extra > room)
            extra = room;
        p->latency += extra;
        show -= extra;
    }
    newest = po_frame(p, n - 1);
    memcpy(flags, newest->flags, sizeof newest->flags);
    if (show <= first || n == 1) {
        const po_pose *src = show <= first ? po_frame(p, 0) : newest;
        memcpy(positions, src->positions, sizeof src->positions);
        memcpy(rotations, src->rotations, sizeof src->rotations);
        return 1;
    }
    if (show >= last) {
        double span = last - po_time(p, n - 2);
        double ahead = show - last;
        if (ahead > PO_MAX_EXTRAPOLATE * p->period)
            ahead = PO_MAX_EXTRAPOLATE * p->period;
        po_blend(po_frame(p, n - 2), newest, span > 0 ? 1.0 + ahead / span : 1.0, positions,
                 rotations);
        return 1;
    }
    i = n - 1;
    while (i > 1 && po_time(p, i - 1) > show) /* from the newest: show is near the end */
        i--;
    {
        double t0 = po_time(p, i - 1), span = po_time(p, i) - t0;
        po_blend(po_frame(p, i - 1), po_frame(p, i), span > 0 ? (show - t0) / span : 1.0,
                 positions, rotations);
    }
    return 1;
}

int rn_playout_buffering(const rn_playout *p) { return p != NULL && p->buffering; }

int rn_playout_has_frames(const rn_playout *p) { return p != NULL && p->f_count > 0; }

static double po_loss(const rn_playout *p)
{
    int i, n = p->steps.count;
    double missing = 0;
    if (n < 2 || p->period <= 0)
        return 0.0;
    for (i = 0; i < n; i++) {
        double m = nearbyint(ring_at(&p->steps, i) / p->period) - 1;
        if (m > 0)
            missing += m;
    }
    return missing / (n + missing);
}

void rn_playout_get_figures(const rn_playout *p, rn_playout_figures *out)
{
    if (p == NULL || out == NULL)
        return;
    out->has_delay = p->has_delay;
    out->delay_ms = p->delay_ms;
    out->jitter_ms = p->jitter * 1000.0;
    out->loss = po_loss(p);
    out->playout_ms = po_playout_ms(p);
    out->period_ms = p->period * 1000.0;
    out->frames = p->frames_total;
    out->buffering = p->buffering;
    memcpy(out->histogram, p->histogram, sizeof p->histogram);
}
