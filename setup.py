"""Only here to hand the cffi build script to setuptools (everything else is in pyproject)."""

from setuptools import setup

setup(cffi_modules=["csrc/build_ffi.py:ffibuilder"])
