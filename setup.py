"""Only here to hand the cffi build script to setuptools (everything else is in pyproject).

The extension uses only CPython's stable ABI (cffi builds it with ``Py_LIMITED_API``), so one
wheel per OS and architecture serves every Python from 3.9 on (tag ``cp39-abi3``).
"""

from setuptools import setup

setup(
    cffi_modules=["csrc/build_ffi.py:ffibuilder"],
    options={"bdist_wheel": {"py_limited_api": "cp39"}},
)
