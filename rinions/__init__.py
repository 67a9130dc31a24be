"""Rinions: live body motion onto Second Life / OpenSim avatars."""

__version__ = "0.1.0"
