"""Driver discovery through entry points: built-ins, an installed plugin, broken plugins."""

from __future__ import annotations

import itertools
import subprocess
import sys
from pathlib import Path

import pytest

from rinions.drivers import registry
from rinions.drivers.base import DEVICE, Driver
from rinions.errors import DriverError

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "rinions-example-driver"
BUILTINS = {"openni2", "kinect", "file", "synthetic", "demo"}


@pytest.fixture(autouse=True)
def fresh_registry():
    registry.refresh()
    yield
    registry.refresh()


def infos():
    return {info.name: info for info in registry.list_drivers()}


def test_builtins_are_found_with_reasons():
    found = infos()
    assert set(found) >= BUILTINS
    assert all(found[n].origin == registry.BUILTIN for n in BUILTINS)
    assert found["synthetic"].available and found["file"].available and found["demo"].available
    for name in ("openni2", "kinect"):
        assert found[name].kind == DEVICE
        assert found[name].available or found[name].reason  # never silently unavailable
    for name in BUILTINS:
        assert issubclass(registry.load_driver(name), Driver)
        assert registry.load_driver(name).name == name


def test_source_tree_table_matches_pyproject():
    tomllib = pytest.importorskip("tomllib")
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["entry-points"][registry.GROUP] == registry.SOURCE_TREE_BUILTINS


def test_unknown_name_lists_the_installed_ones():
    with pytest.raises(DriverError, match="synthetic"):
        registry.load_driver("telepathy")


class _Exploding(Driver):
    name = "exploding"

    @classmethod
    def availability(cls):
        raise RuntimeError("probe crashed")

    def open(self):
        pass

    def frames(self):
        return iter(())

    def close(self):
        pass


def installed_plugins(site: Path, entries: dict[str, str]) -> None:
    """A distribution's metadata on ``site`` with these entry points (as pip would leave it)."""
    info = site / "rinions_broken_plugins-1.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: rinions-broken-plugins\n"
                                   "Version: 1.0\n")  # fmt: skip
    lines = "".join(f"{name} = {value}\n" for name, value in entries.items())
    (info / "entry_points.txt").write_text(f"[{registry.GROUP}]\n{lines}")


def test_broken_plugins_are_reported_not_fatal(tmp_path, monkeypatch, caplog):
    installed_plugins(tmp_path, {
        "broken": "rinions_no_such_plugin:Driver",
        "notadriver": "json:dumps",
        "exploding": f"{__name__}:_Exploding",
        "file": "json:loads",  # a taken name
    })  # fmt: skip
    monkeypatch.syspath_prepend(str(tmp_path))
    registry.refresh()
    found = registry.list_drivers()
    by_name = {}
    for info in found:
        by_name.setdefault(info.name, []).append(info)
    assert set(by_name) >= BUILTINS
    broken = by_name["broken"][0]
    assert not broken.available and "ModuleNotFoundError" in broken.error
    assert broken.origin == registry.PLUGIN
    assert "not a subclass" in by_name["notadriver"][0].error
    assert "probe crashed" in by_name["exploding"][0].reason
    assert any("already taken" in i.error for i in by_name["file"])
    assert registry.load_driver("file").__name__ == "FileDriver"  # the built-in keeps it
    with pytest.raises(DriverError, match="broken"):
        registry.load_driver("broken")
    assert "rinions_no_such_plugin" in caplog.text


def test_auto_prefers_openni2_then_kinect(monkeypatch):
    openni2 = registry.load_driver("openni2")
    kinect = registry.load_driver("kinect")
    monkeypatch.setattr(openni2, "availability", classmethod(lambda cls: (False, "no")))
    monkeypatch.setattr(kinect, "availability", classmethod(lambda cls: (False, "no")))
    assert registry.auto_driver() is None
    monkeypatch.setattr(kinect, "availability", classmethod(lambda cls: (True, "")))
    assert registry.auto_driver() is kinect
    monkeypatch.setattr(openni2, "availability", classmethod(lambda cls: (True, "")))
    assert registry.auto_driver() is openni2


def test_installed_example_plugin_is_discovered(tmp_path, monkeypatch):
    target = tmp_path / "site"
    result = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation",
         "--no-index", "--quiet", "--target", str(target), str(EXAMPLE)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    monkeypatch.syspath_prepend(str(target))
    registry.refresh()
    found = infos()
    assert found["example"].origin == registry.PLUGIN and found["example"].available
    assert set(found) >= BUILTINS
    driver_class = registry.load_driver("example")
    with driver_class(frames=3) as driver:
        frames = list(itertools.islice(driver.frames(), 3))
    assert [f.joint_set for f in frames] == ["generic"] * 3
    assert frames[1].positions.shape == (30, 3)
    sys.modules.pop("rinions_example_driver", None)
