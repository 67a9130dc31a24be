"""Shared memory: the segments the patched viewer reads (the design's core, C only).

``SegmentSet`` writes or reads the whole set of segments; ``ViewerReader`` reads it exactly as the
patched viewer does. The layout's constants are in :mod:`rinions.formats`.
"""

from rinions.shm.segments import (
    PREFIX_ENV,
    ChannelSnapshot,
    SegmentSet,
    ViewerPose,
    ViewerReader,
    default_prefix,
)

__all__ = [
    "PREFIX_ENV",
    "ChannelSnapshot",
    "SegmentSet",
    "ViewerPose",
    "ViewerReader",
    "default_prefix",
]
