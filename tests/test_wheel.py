"""A built wheel installs and runs the demo on a machine without a C compiler.

The wheel is built from this checkout (``pip wheel``), installed into a fresh virtual
environment with every compiler out of reach (an empty PATH but the venv's, ``CC``/``CXX``
pointing at ``false``), and ``rinions`` from that environment plays the demo for 2 s.
"""

from __future__ import annotations

import os
import subprocess
import sys
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def run(cmd: list[str], env: dict[str, str] | None = None, timeout: float = 600) -> str:
    """Run outside the checkout, so that no ``rinions`` folder is importable from the cwd."""
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout,
                            cwd=env["HOME"] if env else None)  # fmt: skip
    assert result.returncode == 0, f"{cmd}:\n{result.stdout}\n{result.stderr}"
    return result.stdout + result.stderr


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    run([sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "--no-build-isolation",
         "-q", "-w", str(out)])  # fmt: skip
    (built,) = out.glob("rinions-*.whl")
    return built


def test_the_wheel_is_one_for_every_python_of_this_platform(wheel: Path) -> None:
    assert "-cp39-abi3-" in wheel.name  # the stable ABI: Python 3.9 and later
    import zipfile

    names = zipfile.ZipFile(wheel).namelist()
    assert any(n.startswith("rinions/_shm") for n in names)  # the compiled core is inside
    assert "rinions/files/data/demo_motion.bvh" in names
    assert not any(n.endswith((".c", ".h")) for n in names)


def test_the_wheel_installs_and_runs_the_demo_without_a_compiler(
    wheel: Path, tmp_path: Path
) -> None:
    env_dir = tmp_path / "venv"
    # a clean environment: rinions and its dependencies come from the wheel and the index
    venv.EnvBuilder(with_pip=True).create(env_dir)
    bindir = env_dir / ("Scripts" if os.name == "nt" else "bin")
    python = str(bindir / "python")
    no_compiler = {
        "PATH": str(bindir), "CC": "false", "CXX": "false", "HOME": str(tmp_path),
        "RINIONS_SHM_PREFIX": f"twhl{os.getpid()}_", "XDG_CONFIG_HOME": str(tmp_path),
    }  # fmt: skip
    run([python, "-m", "pip", "install", "-q", "--only-binary", ":all:", str(wheel)],
        env=no_compiler)  # fmt: skip
    where = run([python, "-c", "import rinions, rinions._shm; print(rinions.__file__)"],
                env=no_compiler)  # fmt: skip
    assert str(env_dir) in where and str(ROOT) not in where
    out = run([str(bindir / "rinions"), "--seconds", "2", "-q"], env=no_compiler, timeout=60)
    assert "Traceback" not in out
