"""Fake of the ``openni`` package (OpenNI2 + NiTE2 Python bindings) for tests."""
