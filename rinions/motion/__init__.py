"""The motion math: sensor positions -> joint rotations.

``quat`` (quaternion primitives), ``skeleton`` (the SL default skeleton and forward kinematics),
``jointsets`` (how each sensor's joints map onto the SL joints), ``solver`` (the ``Solver``:
positions -> rotations) built from ``plan`` (solve tables), ``geometry`` (the numpy solve),
``root_form`` (the original's root-relative form) and ``frame_steps`` (input, hold-last);
``filters`` (smoothing), ``limits`` (joint rotation limits), ``ground_truth`` (known motions for
the accuracy harness). All of these are pure Python; ``solver_native`` is the only caller of
csrc/motion/solver_core.c (the C twins of the steps, filters and limits). Nothing here does I/O.
"""
