/* Motion-solver kernels; their one Python caller is rinions/motion/solver_native.py.
 *
 * Plain C99 math, no Python. The per-frame geometry (aim bones, twist sources, hinges)
 * is described by the plan tables that rinions.motion.plan.build_plan makes; the pure-Python
 * reference of every kernel lives in rinions/motion (geometry, frame_steps, filters, limits)
 * and the tests compare both, value by value.
 * Quaternions are x, y, z, w; positions (34, 3) SL frame; arrays are C-contiguous doubles.
 */
#ifndef RINIONS_SOLVER_CORE_H
#define RINIONS_SOLVER_CORE_H

#include <stdint.h>

#define RN_SOLVER_JOINTS 34   /* SHM joints */
#define RN_SOLVER_ROW_INTS 8  /* joint, ancestor, origin, aim, kind, sec_a, sec_b, level */
#define RN_SOLVER_ROW_DOUBLES 19 /* share, rest_aim[3], rest_frame[9], hinge_v[3], hinge_h[3] */
#define RN_SOLVER_CONFIG 5    /* hip_up, upper_body, pelvis_measured, upper leg 0, 1 */

/* World rotations of one plan for `frames` frames, then parent-relative rotations.
 * positions (F,34,3), valid (F,34), orientations (F,34,4) and orientation_ok (F,34) or
 * NULL; rows (n_rows, 8) int32 sorted by level, row_data (n_rows, 19); ends, virtual and
 * all_pairs are (n, 2) int32 (joint, ancestor); virtual_offsets (n_virtual, 3);
 * mid_rest (3): hip centre from the pelvis at rest. Writes rotations (F,34,4), ok (F,34)
 * and pelvis (F,3). Returns 0. */
int rn_solve_poses(int frames, const double *positions, const uint8_t *valid,
                   const double *orientations, const uint8_t *orientation_ok,
                   int n_rows, const int32_t *rows, const double *row_data,
                   int n_ends, const int32_t *ends,
                   int n_virtual, const int32_t *virtual_pairs, const double *virtual_offsets,
                   int n_all, const int32_t *all_pairs,
                   const int32_t *config, const double *mid_rest,
                   double *rotations, uint8_t *ok, double *pelvis);

/* Clamp (F, 34, 4) rotations in place into their Euler boxes (spec 3.12): enabled (34),
 * orders (34, 3) axis numbers in application order, low/high (34, 3) radians about x, y, z;
 * a rotation within keep_tol of its box under either Euler solution is kept as it is. */
void rn_limit_rotations(int frames, double *rotations,
                        const uint8_t *enabled, const int32_t *orders,
                        const double *low, const double *high, double keep_tol);
/* Twist first (rinions/motion/twist_limits.py) over `frames` frames of (34, 4) rotations in
 * place: joints (n_joints) in skeleton order, axes (34, 3) bone axes, primary (34) child or -1,
 * hinge (34, 3) hinge axes (0: none), parents (34), grid (n_grid) turns in radians;
 * tol: equally good candidates, inside_tol: violation that counts as inside; memory (34, 4)
 * or NULL: in, the turned rotations of the frame before the first (NaN: none), out, the
 * last frame's; locked (34) or NULL: joints whose twist is measured (not turned). Each
 * frame then gets the box clamp of rn_limit_rotations (keep_tol), so the pair is one call. */
void rn_twist_limits(int frames, double *rotations, const uint8_t *enabled,
                     const int32_t *orders, const double *low, const double *high,
                     int n_joints, const int32_t *joints, const double *axes,
                     const int32_t *primary, const double *hinge, const int32_t *parents,
                     int n_grid, const double *grid, double tol, double inside_tol,
                     double *memory, const uint8_t *locked, double keep_tol);

/* One Euro filter (rinions.motion.filters.OneEuro, least-squares speed form) over `frames`
 * frames of (34, 3) positions in place. valid (F, 34); times (F). State kept by the caller:
 * x (34, 3) last outputs, t (34) their times (NaN: none), ring (window, 34, 3) raw samples,
 * ring_t (window, 34) their times (NaN: empty), head (1) newest ring slot. */
void rn_one_euro(int frames, double *positions, const uint8_t *valid, const double *times,
                 double *x, double *t, double *ring, double *ring_t, int32_t *head,
                 double *moving, double *stop, double *fast, int window, double min_cutoff,
                 double beta, double deadband, int settle, int onset);

/* Per-frame input step (rinions.motion.frame_steps.FrameSteps.frame_input): SDK positions
 * (n, 3) -> SL frame (row vector times to_sl (3, 3)) scattered to the 34 joints
 * (src[k] -> dst[k]), the confidence threshold (confidence NULL: all seen; a NaN
 * position is never seen), and hold-last: a joint not seen keeps its last position for
 * hold_time seconds. Updates
 * held (34, 3) / held_time (34); writes positions (34, 3) (0 where invalid) and
 * valid (34). Returns 1 when every measured joint was seen. */
int rn_frame_input(const double *sdk, const double *confidence, const double *to_sl,
                   int n_fed, const int32_t *src, const int32_t *dst, const uint8_t *measured,
                   double threshold, double now, double hold_time,
                   double *held, double *held_time, double *positions, uint8_t *valid);

/* Rotation hold-last: joints solved this frame (ok) update held (34, 4) / held_time (34);
 * the others take their held rotation while it is younger than hold_time. */
void rn_hold_rotations(double *rotations, const uint8_t *ok, double now, double hold_time,
                       double *held, double *held_time);

/* Bone-length plausibility (rinions.motion.filters.BoneLengthCheck) for one frame: bone k runs
 * from joint a[k] to b[k]; when both ends are valid its length (written to lengths, or -1)
 * must lie in [lo[k], hi[k]], otherwise the joints of below[k] (n_bones, 34) are
 * invalidated, and then take their last plausible position good (34, 3) from good_t (34)
 * while it is at most hold seconds old (the others update good). Returns the number of
 * implausible bones. */
int rn_bone_check(double *positions, uint8_t *valid, int n_bones, const int32_t *a,
                  const int32_t *b, const double *lo, const double *hi, const uint8_t *below,
                  double *lengths, double now, double hold, double *good, double *good_t);

/* rn_frame_input and rn_hold_rotations over `frames` frames (strides: n_sdk joints of
 * SDK positions, 34 joints of outputs); confidence (frames, n_sdk) or NULL; times (frames). */
void rn_frames_input(int frames, int n_sdk, const double *sdk, const double *confidence,
                     const double *to_sl, int n_fed, const int32_t *src, const int32_t *dst,
                     const uint8_t *measured, double threshold, const double *times,
                     double hold_time, double *held, double *held_time, double *positions,
                     uint8_t *valid);
void rn_frames_hold_rotations(int frames, double *rotations, const uint8_t *ok,
                              const double *times, double hold_time, double *held,
                              double *held_time);

#endif
