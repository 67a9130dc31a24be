"""The stages ``rinions run`` (and ``rinions convert``) builds from the run settings: the
solver with its filters, limits and mirror default per input, and the network client's
settings."""

from __future__ import annotations

from typing import Any

from rinions.config import RunConfig


def make_solver(cfg: RunConfig, joint_set: str) -> Any:
    """A solver for ``joint_set`` with the user's filter and limit settings."""
    from rinions.motion.filters import build_filters
    from rinions.motion.solver import Solver

    filters = build_filters(
        cfg.filter,
        cfg.window,
        min_cutoff=cfg.min_cutoff,
        beta=cfg.beta,
        vibration=cfg.canceller,
        bone_lengths=cfg.bone_lengths,
        rotation_smoothing=cfg.rotation_smoothing,
        rotation_window=cfg.window,
    )
    return Solver(
        joint_set,
        frame=cfg.frame,
        mirror=cfg.mirror,
        filters=filters,
        limits=joint_limits(cfg.limits),
        confidence=cfg.confidence,
        hold_time=cfg.hold,
        engine=cfg.engine,
    )


def solver_config(cfg: RunConfig, joint_set: str, *, mirror_given: bool) -> RunConfig:
    """``cfg`` with the mirror setting for this input: the user's ``--mirror``/``--no-mirror``
    if given, else the joint set's default (on for depth sensors, off for SL-frame positions)."""
    from dataclasses import replace

    from rinions.motion.jointsets import JOINT_SETS

    known = JOINT_SETS.get(str(joint_set).lower())
    if mirror_given or known is None:  # a plugin's own joint set: the setting as it is
        return cfg
    return replace(cfg, mirror=known.mirror_default)


def joint_limits(setting: str) -> Any:
    """``default`` -> the built-in table (None), ``off`` -> False, else the file's limits."""
    if setting == "default":
        return None
    if setting == "off":
        return False
    from rinions.motion.limits import load_limits

    return load_limits(setting)


def client_config(cfg: RunConfig) -> Any:
    from rinions.net.client.config import ClientConfig

    host, port = cfg.relay_address or ("127.0.0.1", 0)
    return ClientConfig(
        host=host,
        port=port,
        group=cfg.group,
        uuid=cfg.uuid,
        client_port=cfg.client_port,
        fps=cfg.fps or 1000.0,
        keepalive=cfg.keepalive,
        max_kbps=cfg.max_kbps,
        send_positions="all" if cfg.send_positions else "root",
        output="both" if cfg.effective_output == "both" else "net",
        playout=cfg.playout,
        group_secret=cfg.group_secret,
        relays=cfg.relay_addresses,
    )


__all__ = ["client_config", "joint_limits", "make_solver", "solver_config"]
