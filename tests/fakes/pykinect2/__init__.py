"""Fake of the ``pykinect2`` package (Kinect for Windows SDK 2.0 bindings) for tests."""
