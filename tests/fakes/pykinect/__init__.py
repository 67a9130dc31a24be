"""Fake of ``pykinect`` (Kinect for Windows SDK 1.x bindings, PTVS) for tests."""
