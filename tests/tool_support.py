"""Tools the C tests build with: found, or skipped here and failed in CI (see conftest)."""

from __future__ import annotations

import pytest


def need(tool: str | None, what: str) -> str:
    """The tool's path, or a skip naming what to install (in CI the conftest fails it)."""
    if not tool:
        pytest.skip(f"{what} not installed: .ci/run installs it on Debian/Ubuntu")
    return tool
