"""The motion math: sensor positions -> joint rotations.

``quat`` (quaternion primitives), ``skeleton`` (the SL default skeleton and forward kinematics),
``jointsets`` (how each sensor's joints map onto the SL joints), ``solver`` (positions ->
rotations), ``filters`` (smoothing), ``limits`` (joint rotation limits), ``ground_truth`` (known
motions for the accuracy harness). Nothing here does I/O.
"""
