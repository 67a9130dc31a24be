"""Rinions: live body motion onto Second Life / OpenSim avatars.

The packages follow the data flow: ``drivers`` (inputs) -> ``motion`` (positions to joint
rotations) -> ``shm`` (the viewer's shared memory) | ``net`` (codec, client, relay parts); ``files``
holds the motion file formats. The commands (``cli``, ``pipeline``, ``monitor``, ``status``,
``config``, ``relay``) sit at the top.
"""

from rinions import _moved

__version__ = "0.2.0"

_moved.install()
