"""The one door to the C core: features, the engine vocabulary, and no silent fallback in CI."""

from __future__ import annotations

import os

import pytest

from rinions import _native
from rinions.errors import ConfigError, NativeUnavailable, RinionsError


@pytest.mark.parametrize("feature", sorted(_native.FEATURES))
def test_every_feature_of_the_c_core_is_built(feature: str) -> None:
    """A broken C build must not turn into skipped modules: here (and in CI) it fails."""
    if not os.environ.get("CI") and not _native.available(feature):
        pytest.skip(f"C core without {feature} (python csrc/build_ffi.py)")
    assert _native.available(feature)
    ffi, lib = _native.require(feature)
    assert hasattr(lib, _native.FEATURES[feature]) and ffi is not None


def test_engine_vocabulary() -> None:
    assert _native.ENGINES == ("auto", "c", "python")
    assert _native.choose_engine("python", "solver") == "python"
    auto = "c" if _native.available("solver") else "python"
    assert _native.choose_engine("auto", "solver") == auto
    with pytest.raises(ConfigError, match="engine must be one of auto, c, python"):
        _native.choose_engine("numpy-ish", "solver")


def test_missing_c_core_is_one_error_type(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(_native, "lib", None)
    assert not _native.available("codec")
    assert _native.choose_engine("auto", "codec") == "python"
    with pytest.raises(NativeUnavailable, match="pip install") as info:
        _native.choose_engine("c", "codec")
    assert isinstance(info.value, RinionsError)


def test_a_core_built_without_a_feature_names_it(monkeypatch: pytest.MonkeyPatch) -> None:
    class Partial:
        rj_open = object()

    monkeypatch.setattr(_native, "lib", Partial())
    assert _native.available("shm") and not _native.available("relay")
    with pytest.raises(NativeUnavailable, match="without relay"):
        _native.require("relay")
