/* Motion-solver kernels: see solver_core.h. Mirrors rinions/motion/geometry.py and
 * frame_steps.py step by step. */
#include "solver_core.h"

#include <math.h>
#include <string.h>

#define EPS 1e-8
#define NJ RN_SOLVER_JOINTS
#define IDENTITY_ROW NJ
#define PI 3.14159265358979323846

enum { K_NONE = 0, K_LATERAL = 1, K_HINGE = 2, K_HINGE_CHILD = 3 };

static const double Q_IDENTITY[4] = {0.0, 0.0, 0.0, 1.0};

static double dot3(const double *a, const double *b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }

static void cross3(const double *a, const double *b, double *out) {
    double x = a[1] * b[2] - a[2] * b[1];
    double y = a[2] * b[0] - a[0] * b[2];
    double z = a[0] * b[1] - a[1] * b[0];
    out[0] = x; out[1] = y; out[2] = z;
}

static void unit3(const double *v, double *out) {
    double n = sqrt(dot3(v, v));
    if (n < EPS) n = EPS;
    out[0] = v[0] / n; out[1] = v[1] / n; out[2] = v[2] / n;
}

static void qset(double *q, const double *src) { memcpy(q, src, 4 * sizeof(double)); }

static void qmul(const double *a, const double *b, double *out) {
    double x = a[3] * b[0] + a[0] * b[3] + a[1] * b[2] - a[2] * b[1];
    double y = a[3] * b[1] - a[0] * b[2] + a[1] * b[3] + a[2] * b[0];
    double z = a[3] * b[2] + a[0] * b[1] - a[1] * b[0] + a[2] * b[3];
    double w = a[3] * b[3] - a[0] * b[0] - a[1] * b[1] - a[2] * b[2];
    out[0] = x; out[1] = y; out[2] = z; out[3] = w;
}

static void qconj(const double *q, double *out) {
    out[0] = -q[0]; out[1] = -q[1]; out[2] = -q[2]; out[3] = q[3];
}

static void qrotate(const double *q, const double *v, double *out) {
    double t[3], u2[3];
    cross3(q, v, t);
    t[0] *= 2.0; t[1] *= 2.0; t[2] *= 2.0;
    cross3(q, t, u2);
    out[0] = v[0] + q[3] * t[0] + u2[0];
    out[1] = v[1] + q[3] * t[1] + u2[1];
    out[2] = v[2] + q[3] * t[2] + u2[2];
}

static void qnormalize(const double *q, double *out) {
    double n = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    if (n > EPS) {
        out[0] = q[0] / n; out[1] = q[1] / n; out[2] = q[2] / n; out[3] = q[3] / n;
    } else {
        qset(out, Q_IDENTITY);
    }
}

static void axis_angle(const double *axis, double angle, double *out) {
    double n = sqrt(dot3(axis, axis));
    if (n <= EPS) { qset(out, Q_IDENTITY); return; }
    double s = sin(0.5 * angle) / n;
    out[0] = axis[0] * s; out[1] = axis[1] * s; out[2] = axis[2] * s; out[3] = cos(0.5 * angle);
}

static void perpendicular(const double *v, double *out) {
    int pick = 0;
    double best = fabs(v[0]);
    for (int i = 1; i < 3; i++) if (fabs(v[i]) < best) { best = fabs(v[i]); pick = i; }
    double basis[3] = {0.0, 0.0, 0.0};
    basis[pick] = 1.0;
    cross3(v, basis, out);
    double n = sqrt(dot3(out, out));
    if (n < EPS) n = EPS;
    out[0] /= n; out[1] /= n; out[2] /= n;
}

static void two_vectors(const double *a, const double *b, double *out) {
    double na = sqrt(dot3(a, a)), nb = sqrt(dot3(b, b));
    if (na <= EPS || nb <= EPS) { qset(out, Q_IDENTITY); return; }
    double au[3] = {a[0] / na, a[1] / na, a[2] / na};
    double bu[3] = {b[0] / nb, b[1] / nb, b[2] / nb};
    double c = dot3(au, bu), w;
    double q[4];
    cross3(au, bu, q);
    /* 1 + cos cancels when nearly opposite: sin^2 / (1 - cos) there (quat.from_two_vectors) */
    w = c >= 0.0 ? 1.0 + c : dot3(q, q) / (1.0 - c);
    q[3] = w;
    /* only truly opposite vectors take the half turn (quat.OPPOSITE_CROSS, the same rule) */
    if (w <= 1e-10 && sqrt(dot3(q, q)) <= 1e-9) {
        perpendicular(au, q);
        q[3] = 0.0;
    }
    double n = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    if (n < 1e-300) n = 1e-300; /* |q| >= |a x b| > 1e-9 here: no floor at EPS */
    out[0] = q[0] / n; out[1] = q[1] / n; out[2] = q[2] / n; out[3] = q[3] / n;
}

/* Columns e1 (along p), e2 (towards s), e3 = e1 x e2; m[r*3 + c]. */
static void frame_from_vectors(const double *p, const double *s, double *m) {
    double e1[3], e2[3], e3[3], t[3];
    unit3(p, e1);
    double k = dot3(s, e1);
    t[0] = s[0] - k * e1[0]; t[1] = s[1] - k * e1[1]; t[2] = s[2] - k * e1[2];
    double ns = sqrt(dot3(t, t));
    if (ns > EPS) { e2[0] = t[0] / ns; e2[1] = t[1] / ns; e2[2] = t[2] / ns; }
    else perpendicular(e1, e2);
    cross3(e1, e2, e3);
    for (int r = 0; r < 3; r++) { m[r * 3 + 0] = e1[r]; m[r * 3 + 1] = e2[r]; m[r * 3 + 2] = e3[r]; }
}

static void from_matrix(const double *m, double *out) {
    double m00 = m[0], m11 = m[4], m22 = m[8], tr = m00 + m11 + m22;
    double c[4][4] = {
        {1 + m00 - m11 - m22, m[1] + m[3], m[2] + m[6], m[7] - m[5]},
        {m[1] + m[3], 1 - m00 + m11 - m22, m[5] + m[7], m[2] - m[6]},
        {m[2] + m[6], m[5] + m[7], 1 - m00 - m11 + m22, m[3] - m[1]},
        {m[7] - m[5], m[2] - m[6], m[3] - m[1], 1 + tr},
    };
    double piv[4] = {m00, m11, m22, tr};
    int best = 0;
    for (int i = 1; i < 4; i++) if (piv[i] > piv[best]) best = i;
    qnormalize(c[best], out);
    if (out[3] < 0) { out[0] = -out[0]; out[1] = -out[1]; out[2] = -out[2]; out[3] = -out[3]; }
}

static void to_matrix(const double *q, double *m) {
    double x = q[0], y = q[1], z = q[2], w = q[3];
    m[0] = 1 - 2 * (y * y + z * z); m[1] = 2 * (x * y - w * z); m[2] = 2 * (x * z + w * y);
    m[3] = 2 * (x * y + w * z); m[4] = 1 - 2 * (x * x + z * z); m[5] = 2 * (y * z - w * x);
    m[6] = 2 * (x * z - w * y); m[7] = 2 * (y * z + w * x); m[8] = 1 - 2 * (x * x + y * y);
}

static double wrap(double a) {
    double m = fmod(PI - a, 2.0 * PI);
    if (m < 0) m += 2.0 * PI;
    return PI - m;
}

static double clampd(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }

static double smoothstep(double x, double lo, double hi) {
    double s = clampd((x - lo) / (hi - lo), 0.0, 1.0);
    return s * s * (3.0 - 2.0 * s);
}

/* Rest frame (u, R_h(theta) v) matching the measured bend; returns theta. */
static double hinge_rest_frame(const double *rest_aim, const double *hinge_v, const double *h,
                               const double *d1, const double *d2, double *frame) {
    double u[3], v[3], hxv[3], a1[3], a2[3], q[4], bent[3];
    unit3(rest_aim, u);
    unit3(hinge_v, v);
    double hu = dot3(u, h), hv = dot3(v, h);
    cross3(h, v, hxv);
    double a = dot3(u, v) - hu * hv, b = dot3(u, hxv), c = hu * hv;
    unit3(d1, a1);
    unit3(d2, a2);
    double k = dot3(a1, a2);
    double r = hypot(a, b);
    if (r < EPS) r = EPS;
    double theta = atan2(b, a) + acos(clampd((k - c) / r, -1.0, 1.0));
    theta = clampd(wrap(theta), 0.0, PI);
    axis_angle(h, theta, q);
    qrotate(q, v, bent);
    frame_from_vectors(u, bent, frame);
    return theta;
}

static void matmul_bt(const double *a, const double *b, double *out) { /* a @ b.T */
    for (int r = 0; r < 3; r++)
        for (int c = 0; c < 3; c++)
            out[r * 3 + c] = a[r * 3] * b[c * 3] + a[r * 3 + 1] * b[c * 3 + 1] + a[r * 3 + 2] * b[c * 3 + 2];
}

static void pelvis_point(const double *p, const double *w0, const double *mid_rest, double *out) {
    double off[3];
    qrotate(w0, mid_rest, off);
    for (int i = 0; i < 3; i++) out[i] = 0.5 * (p[20 * 3 + i] + p[25 * 3 + i]) - off[i];
}

int rn_solve_poses(int frames, const double *positions, const uint8_t *valid,
                   const double *orientations, const uint8_t *orientation_ok,
                   int n_rows, const int32_t *rows, const double *row_data,
                   int n_ends, const int32_t *ends,
                   int n_virtual, const int32_t *virtual_pairs, const double *virtual_offsets,
                   int n_all, const int32_t *all_pairs,
                   const int32_t *config, const double *mid_rest,
                   double *rotations, uint8_t *ok_out, double *pelvis) {
    const int hip_up = config[0], upper = config[1], pelvis_measured = config[2];
    for (int f = 0; f < frames; f++) {
        double p[NJ * 3];
        uint8_t v[NJ];
        double world[(NJ + 1) * 4];
        uint8_t ok[NJ + 1];
        double theta_of[NJ + 1], bend_weight[NJ + 1];
        const double *orient = orientations ? orientations + (size_t)f * NJ * 4 : NULL;
        const uint8_t *orient_ok = orientation_ok ? orientation_ok + (size_t)f * NJ : NULL;
        memcpy(p, positions + (size_t)f * NJ * 3, sizeof p);
        memcpy(v, valid + (size_t)f * NJ, sizeof v);
        for (int j = 0; j <= NJ; j++) {
            qset(world + j * 4, Q_IDENTITY);
            ok[j] = 0;
            theta_of[j] = 0.0;
            bend_weight[j] = 0.0;
        }
        ok[IDENTITY_ROW] = 1;
        int completed = 0;
        for (int r = 0; r < n_rows; r++) {
            const int32_t *ri = rows + r * RN_SOLVER_ROW_INTS;
            const double *rd = row_data + r * RN_SOLVER_ROW_DOUBLES;
            int j = ri[0], anc = ri[1], origin = ri[2], aim = ri[3], kind = ri[4];
            int sa = ri[5], sb = ri[6], level = ri[7];
            const double share = rd[0], *rest_aim = rd + 1, *rest_frame = rd + 4;
            const double *hinge_v = rd + 13, *hinge_h = rd + 16;
            if (level >= 1 && !completed) {
                completed = 1;
                if (n_virtual > 0) {
                    if (!upper && hip_up != 0) {
                        pelvis_point(p, world, mid_rest, p);
                        v[0] = ok[0];
                    }
                    for (int k = 0; k < n_virtual; k++) {
                        int vj = virtual_pairs[2 * k], va = virtual_pairs[2 * k + 1];
                        double off[3];
                        qrotate(world + va * 4, virtual_offsets + 3 * k, off);
                        for (int i = 0; i < 3; i++) p[vj * 3 + i] = p[va * 3 + i] + off[i];
                        v[vj] = v[va] && ok[va];
                    }
                }
            }
            const double *parent = world + anc * 4;
            double d[3], sec[3], carried[3], sw[4], swing[4], measured[4];
            for (int i = 0; i < 3; i++) {
                d[i] = p[aim * 3 + i] - p[origin * 3 + i];
                sec[i] = p[sb * 3 + i] - p[sa * 3 + i];
            }
            qrotate(parent, rest_aim, carried);
            two_vectors(carried, d, sw);
            qmul(sw, parent, swing);
            double weight = 0.0, frame_rest[9], theta = 0.0;
            memcpy(frame_rest, rest_frame, sizeof frame_rest);
            if (kind == K_LATERAL) {
                double ud[3], us[3], cr[3];
                unit3(d, ud);
                unit3(sec, us);
                cross3(ud, us, cr);
                weight = smoothstep(sqrt(dot3(cr, cr)), 0.1, 0.3) * share;
            } else if (kind == K_HINGE) {
                double ud[3], us[3];
                theta = hinge_rest_frame(rest_aim, hinge_v, hinge_h, d, sec, frame_rest);
                unit3(d, ud);
                unit3(sec, us);
                double bend = acos(clampd(dot3(ud, us), -1.0, 1.0));
                weight = smoothstep(bend, 5.0 * PI / 180.0, 12.0 * PI / 180.0);
            }
            if (!(v[sa] && v[sb])) weight = 0.0;
            if (kind == K_LATERAL || kind == K_HINGE) {
                double fm[9], rot[9];
                frame_from_vectors(d, sec, fm);
                matmul_bt(fm, frame_rest, rot);
                from_matrix(rot, measured);
            } else {
                qset(measured, swing);
            }
            if (kind == K_HINGE) {
                theta_of[j] = theta;
                bend_weight[j] = weight;
            } else if (kind == K_HINGE_CHILD) {
                double hq[4];
                axis_angle(hinge_h, theta_of[anc], hq);
                qmul(parent, hq, measured);
                weight = bend_weight[anc];
            }
            if (orient && orient_ok[j]) {
                qset(measured, orient + j * 4);
                weight = 1.0;
            }
            double q[4];
            if (weight != 0.0) {
                double axis[3], cs[4], delta[4], tq[4];
                unit3(rest_aim, axis);
                qconj(swing, cs);
                qmul(cs, measured, delta);
                double twist = 2.0 * atan2(dot3(delta, axis), delta[3]);
                axis_angle(axis, wrap(twist) * weight, tq);
                qmul(swing, tq, q);
            } else {
                qset(q, swing);
            }
            int good = v[origin] && v[aim] && ok[anc];
            qset(world + j * 4, good ? q : parent);
            ok[j] = (uint8_t)good;
        }
        for (int e = 0; e < n_ends; e++) {
            int j = ends[2 * e], anc = ends[2 * e + 1];
            int good = v[j] && ok[anc];
            const double *q = world + anc * 4;
            if (orient) {
                good = good && orient_ok[j];
                if (good) q = orient + j * 4;
            }
            qset(world + j * 4, q);
            ok[j] = (uint8_t)good;
        }
        double *out = rotations + (size_t)f * NJ * 4;
        for (int j = 0; j < NJ; j++) qset(out + j * 4, Q_IDENTITY);
        for (int a = 0; a < n_all; a++) {
            int j = all_pairs[2 * a], anc = all_pairs[2 * a + 1];
            double c[4];
            qconj(world + anc * 4, c);
            qmul(c, world + j * 4, out + j * 4);
        }
        double *pel = pelvis + (size_t)f * 3;
        const double *raw = positions + (size_t)f * NJ * 3;
        if (upper) {
            double heading[4] = {0.0, 0.0, world[2], world[3]}, hn[4], c[4], hips[4];
            qnormalize(heading, hn);
            qconj(world, c);
            qmul(c, hn, hips);
            qset(out + config[3] * 4, hips);
            qset(out + config[4] * 4, hips);
            pel[0] = pel[1] = pel[2] = 0.0;
        } else if (pelvis_measured && valid[(size_t)f * NJ]) {
            pel[0] = raw[0]; pel[1] = raw[1]; pel[2] = raw[2];
        } else {
            pelvis_point(raw, world, mid_rest, pel);
        }
        memcpy(ok_out + (size_t)f * NJ, ok, NJ);
    }
    return 0;
}

/* ------------------------------------------------------------------------ limits */

static void euler_pair(const double *q, const int32_t *order, double *first, double *second) {
    double qn[4], m[9];
    qnormalize(q, qn);
    to_matrix(qn, m);
    int i = order[0], j = order[1], k = order[2];
    double e = ((j - i + 3) % 3 == 1) ? 1.0 : -1.0;
    double sin_b = clampd(-e * m[k * 3 + i], -1.0, 1.0);
    double b = asin(sin_b);
    double cos_b = sqrt(fmax(1.0 - sin_b * sin_b, 0.0));
    int lock = cos_b < 1e-7;
    double a = lock ? 0.0 : atan2(e * m[k * 3 + j], m[k * 3 + k]);
    double c = lock ? atan2(-e * m[i * 3 + j], m[j * 3 + j]) : atan2(e * m[j * 3 + i], m[i * 3 + i]);
    first[0] = a; first[1] = b; first[2] = c;
    if (lock) { second[0] = a; second[1] = b; second[2] = c; }
    else { second[0] = wrap(a + PI); second[1] = wrap(PI - b); second[2] = wrap(c + PI); }
}

static void from_euler(const double *angles, const int32_t *order, double *out) {
    double acc[4] = {0.0, 0.0, 0.0, 1.0};
    for (int n = 0; n < 3; n++) {
        double part[4] = {0.0, 0.0, 0.0, cos(0.5 * angles[n])}, t[4];
        part[order[n]] = sin(0.5 * angles[n]);
        qmul(part, acc, t); /* extrinsic: later axes apply after earlier ones */
        qset(acc, t);
    }
    qset(out, acc);
}

static double angle_between(const double *a, const double *b) {
    double c[4], d[4];
    qconj(a, c);
    qmul(b, c, d);
    return 2.0 * atan2(sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]), fabs(d[3]));
}

static double turned_angle(double e, double middle);

/* The box clamp of one joint (spec 3.12 steps 1-5, angles at the turn nearest the middle). */
static void clamp_joint(double *q, const int32_t *order, const double *low, const double *high,
                        double keep_tol) {
    double e1[3], e2[3], c1[3], c2[3];
    euler_pair(q, order, e1, e2);
    int keep1 = 1, keep2 = 1;
    for (int n = 0; n < 3; n++) {
        double lo = low[order[n]], hi = high[order[n]];
        /* at the turn nearest the box's middle (limits._near_middle) */
        e1[n] = turned_angle(e1[n], 0.5 * (lo + hi));
        e2[n] = turned_angle(e2[n], 0.5 * (lo + hi));
        c1[n] = clampd(e1[n], lo, hi);
        c2[n] = clampd(e2[n], lo, hi);
        if (fabs(c1[n] - e1[n]) > keep_tol) keep1 = 0;
        if (fabs(c2[n] - e2[n]) > keep_tol) keep2 = 0;
    }
    if (keep1 || keep2) return;
    /* limits._clamped: both clamped solutions, then each with the clamp of its first or
     * third angle passed on to the other as far as they turn about one axis */
    double cand[6][3], e[2][3], *c[2] = {c1, c2};
    int i0 = order[0], j0 = order[1];
    double parity = ((j0 - i0 + 3) % 3 == 1) ? 1.0 : -1.0;
    for (int n = 0; n < 3; n++) {
        e[0][n] = e1[n]; e[1][n] = e2[n];
        cand[0][n] = c1[n]; cand[1][n] = c2[n];
    }
    for (int t = 0; t < 2; t++) {
        double g = -parity * sin(c[t][1]);
        double third = clampd(e[t][2] + g * (e[t][0] - c[t][0]), low[order[2]], high[order[2]]);
        double first = clampd(e[t][0] + g * (e[t][2] - c[t][2]), low[order[0]], high[order[0]]);
        double *a = cand[2 + 2 * t], *b = cand[3 + 2 * t];
        a[0] = c[t][0]; a[1] = c[t][1]; a[2] = third;
        b[0] = first; b[1] = c[t][1]; b[2] = c[t][2];
    }
    double best[4], least = INFINITY;
    for (int t = 0; t < 6; t++) {
        double qc[4];
        from_euler(cand[t], order, qc);
        double d = angle_between(qc, q);
        if (d < least) { least = d; qset(best, qc); } /* the first nearest */
    }
    double s = best[0] * q[0] + best[1] * q[1] + best[2] * q[2] + best[3] * q[3];
    double sign = s < 0 ? -1.0 : 1.0;
    for (int n = 0; n < 4; n++) q[n] = sign * best[n];
}

void rn_limit_rotations(int frames, double *rotations,
                        const uint8_t *enabled, const int32_t *orders,
                        const double *low, const double *high, double keep_tol) {
    for (int f = 0; f < frames; f++)
        for (int j = 0; j < NJ; j++)
            if (enabled[j])
                clamp_joint(rotations + ((size_t)f * NJ + j) * 4, orders + 3 * j, low + 3 * j,
                            high + 3 * j, keep_tol);
}

/* ------------------------------------------------------------------ twist first */
/* rinions/motion/twist_limits.py, rule by rule: turn a joint about its own bone (children
 * counter-turned) before the box clamp, first candidate within tol of the least violation. */

static void tf_axis_angle(const double *axis, double angle, double *out) {
    double n = sqrt(dot3(axis, axis));
    if (n <= EPS) { qset(out, Q_IDENTITY); return; }
    double s = sin(0.5 * angle) / n;
    out[0] = axis[0] * s; out[1] = axis[1] * s; out[2] = axis[2] * s; out[3] = cos(0.5 * angle);
}

static double turned_angle(double e, double middle) {
    return e - 2.0 * PI * nearbyint((e - middle) / (2.0 * PI));
}

static double box_violation(const double *q, const int32_t *order, const double *lo,
                            const double *hi) {
    double e[2][3], best = 0.0;
    euler_pair(q, order, e[0], e[1]);
    for (int s = 0; s < 2; s++) {
        double v = 0.0;
        for (int n = 0; n < 3; n++) {
            double t = turned_angle(e[s][n], 0.5 * (lo[n] + hi[n]));
            double below = lo[n] - t, above = t - hi[n];
            v += (below > 0.0 ? below : 0.0) + (above > 0.0 ? above : 0.0);
        }
        if (s == 0 || v < best) best = v;
        if (best == 0.0) break; /* inside under the first solution: nothing is below 0 */
    }
    return best;
}

static double twist_angle(const double *q, const double *axis) {
    return wrap(2.0 * atan2(dot3(q, axis), q[3]));
}

static void euler_turns(const double *q, const int32_t *order, const double *lo,
                        const double *hi, const double *axis, double *out) {
    double e[2][3];
    double sign = axis[order[0]] >= 0 ? 1.0 : -1.0;
    euler_pair(q, order, e[0], e[1]);
    for (int s = 0; s < 2; s++) {
        double first = turned_angle(e[s][0], 0.5 * (lo[0] + hi[0]));
        out[s] = sign * (clampd(first, lo[0], hi[0]) - first);
    }
}

static void turned(const double *q, const double *axis, double phi, double *out) {
    double t[4];
    tf_axis_angle(axis, phi, t);
    qmul(q, t, out);
}

static double child_violation(const double *qc, const int32_t *order, const double *lo,
                              const double *hi, const double *axis, int free, double given) {
    double turns[3], cand[4];
    double best = isnan(given) ? box_violation(qc, order, lo, hi) : given;
    if (!free || best == 0.0) return best; /* a locked child counts as given */
    turns[0] = -twist_angle(qc, axis);
    euler_turns(qc, order, lo, hi, axis, turns + 1);
    for (int n = 0; n < 3; n++) {
        turned(qc, axis, turns[n], cand);
        best = fmin(best, box_violation(cand, order, lo, hi));
        if (best == 0.0) break; /* nothing is below 0 */
    }
    return best;
}

static void hinge_turns(const double *qc, const double *a, const double *ac, const double *h,
                        double *out) {
    double d[3], ad_cross[3];
    qrotate(qc, ac, d);
    double ad = dot3(d, a), ha = dot3(h, a);
    double big_a = dot3(d, h) - ad * ha;
    cross3(a, d, ad_cross);
    double big_b = -dot3(ad_cross, h);
    double c = ad * ha;
    double r = hypot(big_a, big_b);
    double base = atan2(big_b, big_a);
    double off = acos(clampd(-c / fmax(r, 1e-12), -1.0, 1.0));
    out[0] = wrap(base + off);
    out[1] = wrap(base - off);
}

#define TWIST_MAX_CANDIDATES 128

static int finite4(const double *q) {
    return isfinite(q[0]) && isfinite(q[1]) && isfinite(q[2]) && isfinite(q[3]);
}

void rn_twist_limits(int frames, double *rotations, const uint8_t *enabled,
                     const int32_t *orders, const double *low, const double *high,
                     int n_joints, const int32_t *joints, const double *axes,
                     const int32_t *primary, const double *hinge, const int32_t *parents,
                     int n_grid, const double *grid, double tol, double inside_tol,
                     double *memory, const uint8_t *locked, double keep_tol) {
    double turned[NJ * 4]; /* the frame before as turned, before its clamp */
    double grid_half[2 * TWIST_MAX_CANDIDATES]; /* sin and cos of half of each grid turn */
    for (int g = 0; g < n_grid && g < TWIST_MAX_CANDIDATES; g++) {
        grid_half[2 * g] = sin(0.5 * grid[g]);
        grid_half[2 * g + 1] = cos(0.5 * grid[g]);
    }
    for (int f = 0; f < frames; f++) {
        double *rot = rotations + (size_t)f * NJ * 4;
        const double *before = f > 0 ? turned : memory; /* the frame before, or NULL */
        /* each joint's violation as it stands, once (NaN: not known or changed since) */
        double viol[NJ];
        for (int k = 0; k < NJ; k++) viol[k] = NAN;
        for (int n = 0; n < n_joints; n++) {
            int j = joints[n], c = primary[j];
            if (locked && locked[j]) continue;
            if (c >= 0 && !enabled[c]) c = -1;
            int free = !(c >= 0 && locked && locked[c]);
            const double *a = axes + 3 * j;
            double lo_j[3], hi_j[3], lo_c[3] = {0}, hi_c[3] = {0};
            for (int k = 0; k < 3; k++) {
                lo_j[k] = low[3 * j + orders[3 * j + k]];
                hi_j[k] = high[3 * j + orders[3 * j + k]];
                if (c >= 0) {
                    lo_c[k] = low[3 * c + orders[3 * c + k]];
                    hi_c[k] = high[3 * c + orders[3 * c + k]];
                }
            }
            double *q = rot + j * 4;
            /* The skip test of the reference, cheapest terms first: the child's turned
             * candidates are only needed when the child as given is not inside. */
            if (isnan(viol[j])) viol[j] = box_violation(q, orders + 3 * j, lo_j, hi_j);
            double score0 = viol[j];
            if (score0 <= inside_tol && c >= 0) {
                if (isnan(viol[c])) viol[c] = box_violation(rot + c * 4, orders + 3 * c, lo_c, hi_c);
                if (score0 + viol[c] > inside_tol)
                    score0 += child_violation(rot + c * 4, orders + 3 * c, lo_c, hi_c,
                                              axes + 3 * c, free, viol[c]);
            }
            if (!(score0 > inside_tol)) continue;
            double phi[TWIST_MAX_CANDIDATES], score[TWIST_MAX_CANDIDATES];
            int rank[TWIST_MAX_CANDIDATES];
            int m = 0;
            const double *prev = before && finite4(before + j * 4) ? before + j * 4 : NULL;
            double keep = 0.0; /* the turn that would keep the previous twist: the centre */
            if (prev) {
                double cq[4], d[4];
                qconj(q, cq);
                qmul(cq, prev, d);
                keep = twist_angle(d, a);
            }
            phi[m++] = 0.0;
            const double *h = c >= 0 ? hinge + 3 * c : NULL;
            if (h && (h[0] != 0.0 || h[1] != 0.0 || h[2] != 0.0)) {
                hinge_turns(rot + c * 4, a, axes + 3 * c, h, phi + m);
                m += 2;
            }
            euler_turns(q, orders + 3 * j, lo_j, hi_j, a, phi + m);
            m += 2;
            phi[m++] = -twist_angle(q, a);
            int m_fixed = m;
            for (int g = 0; g < n_grid && m < TWIST_MAX_CANDIDATES; g++) phi[m++] = grid[g];
            for (int k = 0; k < m; k++) rank[k] = k;
            if (prev) { /* stable insertion sort by distance from the kept twist */
                double dist[TWIST_MAX_CANDIDATES];
                for (int k = 0; k < m; k++) /* nanoradians: equal ones keep the order */
                    dist[k] = nearbyint(fabs(wrap(phi[k] - keep)) * 1e9);
                for (int k = 1; k < m; k++) {
                    int r = rank[k], i = k - 1;
                    while (i >= 0 && dist[rank[i]] > dist[r]) { rank[i + 1] = rank[i]; i--; }
                    rank[i + 1] = r;
                }
            }
            /* The reference's pick, evaluating as little as it needs: the first inside in
             * rank order (only a candidate whose own part is inside can be), else the least
             * score (a candidate whose own part is not below the least so far cannot lower
             * it), then the first in rank order within tol of it. A score is the joint's own
             * violation plus its child's, so the own part bounds it from below. */
            double own[TWIST_MAX_CANDIDATES], turn_q[TWIST_MAX_CANDIDATES][4];
            uint8_t full[TWIST_MAX_CANDIDATES];
            const double *axis_c = c >= 0 ? axes + 3 * c : a;
            int pick = -1;
#define TWIST_FULL(r)                                                                      \
    do {                                                                                   \
        score[r] = own[r];                                                                 \
        if (c >= 0) {                                                                      \
            double inv_[4], qc_[4];                                                        \
            qconj(turn_q[r], inv_);                                                        \
            qmul(inv_, rot + c * 4, qc_);                                                  \
            score[r] += child_violation(qc_, orders + 3 * c, lo_c, hi_c, axis_c, free, NAN); \
        }                                                                                  \
        full[r] = 1;                                                                       \
    } while (0)
            for (int k = 0; k < m; k++) {
                double cand[4];
                int r = rank[k];
                if (r >= m_fixed) {
                    const double *sc = grid_half + 2 * (r - m_fixed); /* sin, cos of phi / 2 */
                    double n = sqrt(dot3(a, a));
                    if (n <= EPS) qset(turn_q[r], Q_IDENTITY);
                    else {
                        double f = sc[0] / n;
                        turn_q[r][0] = a[0] * f; turn_q[r][1] = a[1] * f;
                        turn_q[r][2] = a[2] * f; turn_q[r][3] = sc[1];
                    }
                } else {
                    tf_axis_angle(a, phi[r], turn_q[r]);
                }
                qmul(q, turn_q[r], cand);
                own[r] = box_violation(cand, orders + 3 * j, lo_j, hi_j);
                full[r] = 0;
                if (!(own[r] <= inside_tol)) continue;
                TWIST_FULL(r);
                if (score[r] <= inside_tol) { pick = r; break; } /* the first inside wins */
            }
            if (pick < 0) {
                double least = INFINITY;
                for (int r = 0; r < m; r++)
                    if (full[r] && score[r] < least) least = score[r];
                for (int k = 0; k < m; k++) {
                    int r = rank[k];
                    if (full[r] || !(own[r] < least)) continue;
                    TWIST_FULL(r);
                    if (score[r] < least) least = score[r];
                }
                for (int k = 0; k < m && pick < 0; k++) {
                    int r = rank[k];
                    if (!(own[r] <= least + tol)) continue;
                    if (!full[r]) TWIST_FULL(r);
                    if (score[r] <= least + tol) pick = r;
                }
                if (pick < 0) pick = rank[m - 1];
            }
#undef TWIST_FULL
            double t[4], cand[4], back[4];
            tf_axis_angle(a, phi[pick], t);
            qmul(q, t, cand);
            qset(q, cand);
            viol[j] = NAN;
            tf_axis_angle(a, -phi[pick], back);
            for (int k = 0; k < NJ; k++) {
                if (parents[k] != j || !enabled[k]) continue;
                double moved[4];
                qmul(back, rot + k * 4, moved);
                qset(rot + k * 4, moved);
                viol[k] = NAN;
            }
        }
        memcpy(turned, rot, sizeof turned);
        /* then the box clamp (limits.apply); a joint known to be inside is kept as it is */
        for (int j = 0; j < NJ; j++)
            if (enabled[j] && !(viol[j] == 0.0))
                clamp_joint(rot + j * 4, orders + 3 * j, low + 3 * j, high + 3 * j, keep_tol);
    }
    if (memory && frames > 0)
        for (int n = 0; n < n_joints; n++) qset(memory + joints[n] * 4, turned + joints[n] * 4);
}

/* ------------------------------------------------------------------------ One Euro */

static double euro_alpha(double cutoff, double dt) {
    double tau = 1.0 / (2.0 * PI * cutoff);
    return 1.0 / (1.0 + tau / dt);
}

void rn_one_euro(int frames, double *positions, const uint8_t *valid, const double *times,
                 double *x, double *t, double *ring, double *ring_t, int32_t *head,
                 double *moving, double *stop, double *fast, int window, double min_cutoff,
                 double beta, double deadband, int settle, int onset) {
    double tau_rest = 1.0 / (2.0 * PI * min_cutoff);
    for (int f = 0; f < frames; f++) {
        double now = times[f];
        double *pos = positions + (size_t)f * NJ * 3;
        const uint8_t *ok = valid + (size_t)f * NJ;
        int h = (head[0] + window - 1) % window;
        head[0] = h;
        for (int j = 0; j < NJ; j++) {
            double *p = pos + j * 3, *xj = x + j * 3;
            double dt = now - t[j]; /* NaN when never seen */
            int running = ok[j] && dt > 0, same = ok[j] && dt == 0;
            if (!ok[j]) { /* lost: restart the speed estimate, nothing to filter */
                for (int k = 0; k < window; k++) ring_t[k * NJ + j] = NAN;
                for (int i = 0; i < 3; i++) ring[(h * NJ + j) * 3 + i] = p[i];
                t[j] = NAN;
                moving[j] = 0.0;
                stop[j] = NAN;
                fast[j] = 0.0;
                continue;
            }
            int start = !running && !same;
            for (int i = 0; i < 3; i++) ring[(h * NJ + j) * 3 + i] = p[i];
            ring_t[h * NJ + j] = (ok[j] && !same) ? now : NAN;
            /* least-squares slope over the samples held, in one pass: times taken from the
             * newest (a fraction of a second) and positions from the newest sample, so the
             * sums do not cancel */
            int n = 0;
            double sd = 0.0, sdd = 0.0, sx[3] = {0.0, 0.0, 0.0}, sdx[3] = {0.0, 0.0, 0.0};
            for (int k = 0; k < window; k++) {
                double tk = ring_t[k * NJ + j];
                if (isnan(tk)) continue;
                double d = tk - now;
                const double *rk = ring + (k * NJ + j) * 3;
                n++;
                sd += d;
                sdd += d * d;
                for (int i = 0; i < 3; i++) {
                    double xk = rk[i] - p[i];
                    sx[i] += xk;
                    sdx[i] += d * xk;
                }
            }
            double speed = 0.0;
            if (n >= 2) {
                double var = sdd - sd * sd / n, cov[3];
                for (int i = 0; i < 3; i++) cov[i] = sdx[i] - sd * sx[i] / n;
                if (!(var > 0)) var = 1.0;
                speed = sqrt(cov[0] * cov[0] + cov[1] * cov[1] + cov[2] * cov[2]) / var;
            }
            if (same)
                for (int i = 0; i < 3; i++) p[i] = xj[i];
            double s = speed - deadband;
            int mv = s > 0;
            fast[j] = mv ? fast[j] + 1.0 : 0.0; /* a resting joint moves after onset frames */
            if (mv && !(fast[j] >= onset || moving[j] > 0)) mv = 0;
            if (running) {
                double a = euro_alpha(min_cutoff + beta * (mv ? s : 0.0), dt);
                if (settle && !mv && moving[j] > 0) { /* just stopped: the newest mean */
                    int count = 0;
                    double mean[3] = {0.0, 0.0, 0.0};
                    for (int k = 0; k < settle; k++) {
                        int slot = (h + k) % window;
                        if (isnan(ring_t[slot * NJ + j])) continue;
                        count++;
                        for (int i = 0; i < 3; i++) mean[i] += ring[(slot * NJ + j) * 3 + i];
                    }
                    for (int i = 0; i < 3; i++) p[i] = mean[i] / (count > 1 ? count : 1);
                    a = 1.0;
                    stop[j] = now - (count - 1) * dt;
                } else if (settle && !mv && isfinite(stop[j])) { /* at rest: running mean */
                    double tau = fmin(tau_rest, now - stop[j]);
                    a = dt / (dt + tau);
                }
                if (settle && mv) stop[j] = NAN;
                for (int i = 0; i < 3; i++) p[i] = xj[i] + a * (p[i] - xj[i]);
            }
            if (settle && start) stop[j] = now; /* seen afresh: the mean starts with it */
            moving[j] = mv ? 1.0 : 0.0;
            if (ok[j]) {
                for (int i = 0; i < 3; i++) xj[i] = p[i];
                t[j] = now;
            } else {
                t[j] = NAN;
            }
        }
    }
}

/* ------------------------------------------------------------------------ frame I/O */

int rn_frame_input(const double *sdk, const double *confidence, const double *to_sl,
                   int n_fed, const int32_t *src, const int32_t *dst, const uint8_t *measured,
                   double threshold, double now, double hold_time,
                   double *held, double *held_time, double *positions, uint8_t *valid) {
    uint8_t seen[NJ];
    memset(seen, 0, sizeof seen);
    for (int k = 0; k < n_fed; k++) {
        const double *p = sdk + 3 * src[k];
        double *out = positions + 3 * dst[k];
        for (int c = 0; c < 3; c++)
            out[c] = p[0] * to_sl[0 * 3 + c] + p[1] * to_sl[1 * 3 + c] + p[2] * to_sl[2 * 3 + c];
        int finite = isfinite(out[0]) && isfinite(out[1]) && isfinite(out[2]);
        seen[dst[k]] = finite && (confidence == NULL || confidence[src[k]] >= threshold);
    }
    int all_seen = 1;
    for (int j = 0; j < NJ; j++) {
        double *p = positions + 3 * j;
        int fresh = seen[j] && measured[j];
        if (measured[j] && !fresh) all_seen = 0;
        if (fresh) {
            memcpy(held + 3 * j, p, 3 * sizeof(double));
            held_time[j] = now;
            valid[j] = 1;
        } else if (now - held_time[j] <= hold_time) {
            memcpy(p, held + 3 * j, 3 * sizeof(double));
            valid[j] = 1;
        } else {
            p[0] = p[1] = p[2] = 0.0;
            valid[j] = 0;
        }
    }
    return all_seen;
}

void rn_hold_rotations(double *rotations, const uint8_t *ok, double now, double hold_time,
                       double *held, double *held_time) {
    for (int j = 0; j < NJ; j++) {
        double *q = rotations + 4 * j;
        if (ok[j]) {
            qset(held + 4 * j, q);
            held_time[j] = now;
        } else if (now - held_time[j] <= hold_time) {
            qset(q, held + 4 * j);
        }
    }
}

int rn_bone_check(double *positions, uint8_t *valid, int n_bones, const int32_t *a,
                  const int32_t *b, const double *lo, const double *hi, const uint8_t *below,
                  double *lengths, double now, double hold, double *good, double *good_t) {
    uint8_t drop[NJ];
    int bad = 0;
    memset(drop, 0, sizeof drop);
    for (int k = 0; k < n_bones; k++) {
        lengths[k] = -1.0;
        if (!(valid[a[k]] && valid[b[k]])) continue;
        double d[3];
        for (int i = 0; i < 3; i++) d[i] = positions[3 * b[k] + i] - positions[3 * a[k] + i];
        double len = sqrt(dot3(d, d));
        lengths[k] = len;
        if (len < lo[k] || len > hi[k]) {
            bad++;
            for (int j = 0; j < NJ; j++) drop[j] |= below[k * NJ + j];
        }
    }
    /* BoneLengthCheck._hold_dropped: a dropped joint takes its last plausible position
     * while it is fresh; the others are remembered */
    for (int j = 0; j < NJ; j++) {
        int keep = 0;
        if (bad && drop[j] && valid[j]) {
            valid[j] = 0;
            if (now - good_t[j] <= hold) {
                memcpy(positions + 3 * j, good + 3 * j, 3 * sizeof(double));
                valid[j] = 1;
                keep = 1;
            }
        }
        if (valid[j] && !keep) {
            memcpy(good + 3 * j, positions + 3 * j, 3 * sizeof(double));
            good_t[j] = now;
        }
    }
    return bad;
}

void rn_frames_input(int frames, int n_sdk, const double *sdk, const double *confidence,
                     const double *to_sl, int n_fed, const int32_t *src, const int32_t *dst,
                     const uint8_t *measured, double threshold, const double *times,
                     double hold_time, double *held, double *held_time, double *positions,
                     uint8_t *valid) {
    for (int f = 0; f < frames; f++)
        rn_frame_input(sdk + (size_t)f * n_sdk * 3,
                       confidence ? confidence + (size_t)f * n_sdk : NULL, to_sl, n_fed, src,
                       dst, measured, threshold, times[f], hold_time, held, held_time,
                       positions + (size_t)f * NJ * 3, valid + (size_t)f * NJ);
}

void rn_frames_hold_rotations(int frames, double *rotations, const uint8_t *ok,
                              const double *times, double hold_time, double *held,
                              double *held_time) {
    for (int f = 0; f < frames; f++)
        rn_hold_rotations(rotations + (size_t)f * NJ * 4, ok + (size_t)f * NJ, times[f],
                          hold_time, held, held_time);
}
