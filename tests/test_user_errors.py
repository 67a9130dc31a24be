"""Every message a user can act on: each bad input is one line on stderr naming the setting and
what to do, exit status 2 for usage errors and 1 for runtime ones, and never a traceback."""

from __future__ import annotations

import os
import subprocess
import sys
import uuid as uuidlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
USAGE, RUNTIME = 2, 1


def rinions(*args: str, cwd: Path = ROOT, timeout: float = 60) -> subprocess.CompletedProcess:
    """``python -m rinions`` as a user runs it: private SHM prefix, no user config file."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("RINIONS_")}
    env.update(PYTHONPATH=str(ROOT), XDG_CONFIG_HOME=str(ROOT / "build" / "no-config"),
               RINIONS_SHM_PREFIX=f"terr{uuidlib.uuid4().hex[:8]}_")  # fmt: skip
    return subprocess.run(
        [sys.executable, "-m", "rinions", *args],
        capture_output=True, text=True, env=env, timeout=timeout, cwd=cwd,
    )  # fmt: skip


def one_line_error(result: subprocess.CompletedProcess, status: int, *words: str) -> str:
    """The single stderr line of a failed command, checked for status, traceback and words."""
    assert "Traceback" not in result.stderr + result.stdout, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == status, (result.returncode, result.stderr)
    assert len(lines) == 1, result.stderr
    for word in words:
        assert word in lines[0], (word, lines[0])
    return lines[0]


@pytest.mark.parametrize(
    ("option", "words"),
    [
        ("speed=abc", ("speed=", "number")),
        ("speed=0", ("speed=", "above 0")),
        ("scale=x", ("scale=", "number")),
        ("end=x", ("end=", "number")),
        ("start=-1", ("start=", "0 or more")),
        ("scheme=bogus", ("scheme=", "one of")),
        ("loop=maybe", ("loop=", "true or false")),
        ("bogus=1", ("bogus", "unknown option", "rinions drivers file")),
    ],
)
def test_bad_file_driver_options_are_one_line(option: str, words: tuple[str, ...]) -> None:
    demo = ROOT / "rinions" / "files" / "data" / "demo_motion.bvh"
    result = rinions("--driver", "file", "--input", str(demo), "--driver-option", option,
                     "--seconds", "1", "-q")  # fmt: skip
    one_line_error(result, USAGE, *words)


def test_start_past_the_end_says_what_to_lower() -> None:
    demo = ROOT / "rinions" / "files" / "data" / "demo_motion.bvh"
    result = rinions("--input", str(demo), "--driver-option", "start=100", "--seconds", "1", "-q")
    line = one_line_error(result, RUNTIME, "100 s and its end", "lasts", "start")
    assert "None" not in line


def test_a_folder_as_input_is_named_a_folder(tmp_path: Path) -> None:
    result = rinions("--driver", "file", "--input", str(tmp_path), "--seconds", "1", "-q")
    line = one_line_error(result, USAGE)
    assert "folder" in line and "no such file" not in line.lower()


def test_synthetic_and_openni2_option_values(tmp_path: Path) -> None:
    result = rinions("--driver", "synthetic", "--driver-option", "motion=flying", "--seconds", "1")
    one_line_error(result, USAGE, "motion=", "waving")
    result = rinions("--driver", "synthetic", "--driver-option", "fps=fast", "--seconds", "1")
    one_line_error(result, USAGE, "fps=", "number")


def test_input_without_driver_picks_the_file_driver() -> None:
    demo = ROOT / "rinions" / "files" / "data" / "demo_motion.bvh"
    result = rinions("--input", str(demo), "--seconds", "0.5", "-q", "--output", "shm")
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr


def test_a_file_played_once_says_so(tmp_path: Path) -> None:
    demo = ROOT / "rinions" / "files" / "data" / "demo_motion.bvh"
    result = rinions("--input", str(demo), "--driver-option", "loop=false",
                     "--driver-option", "pace=false", "-q")  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "played once to its end" in result.stderr and "loop=true" in result.stderr


def test_drivers_lists_every_option_with_default_and_meaning() -> None:
    result = rinions("drivers", "--verbose")
    assert result.returncode == 0, result.stderr
    from rinions.drivers import registry
    from rinions.drivers.options import spec

    for name in ("file", "synthetic", "openni2", "kinect", "demo", "vmc"):
        cls = registry.load_driver(name)
        for key, entry in cls.options.items():
            option = spec(entry)
            assert f"{key}={option.default_text()}" in result.stdout, (name, key)
            assert option.help in result.stdout
    one = rinions("drivers", "file")
    assert "speed=1.0" in one.stdout and "synthetic" not in one.stdout
    one_line_error(rinions("drivers", "nosuch"), USAGE, "nosuch", "file")


@pytest.mark.parametrize(("args", "status", "words"), [
    (("--seconds", "61"), USAGE, ("--seconds 61", "60 s upload limit", "or less")),
    (("--seconds", "60", "--fps", "60"), USAGE, ("--seconds 60", "59.97")),
    (("--fps", "500"), USAGE, ("--fps 500", "1 to 120")),
])  # fmt: skip
def test_target_bvh_usage_errors(tmp_path: Path, args, status, words) -> None:
    result = rinions("target-bvh", str(tmp_path / "t.bvh"), *args)
    line = one_line_error(result, status, *words)
    assert "BvhRecorder" not in line


def test_target_bvh_names_the_setting_that_takes_the_uuid(tmp_path: Path) -> None:
    result = rinions("target-bvh", str(tmp_path / "t.bvh"))
    assert result.returncode == 0, result.stderr
    assert "--uuid" in result.stdout and 'uuid = "' in result.stdout
    assert "animation_uuid" not in result.stdout
    missing = rinions("target-bvh", str(tmp_path / "no" / "t.bvh"))
    one_line_error(missing, RUNTIME, "does not exist", str(tmp_path / "no"))


def test_run_help_names_every_config_key_as_its_option() -> None:
    from rinions import config

    text = rinions("run", "--help").stdout
    for key in config.KEYS:
        assert "--" + key.replace("_", "-") in text, key
    assert config.load({"frame": "root"}).config.frame == "root"


def test_quiet_prints_no_notice() -> None:
    result = rinions("-q", "--seconds", "0.3")
    assert result.returncode == 0, result.stderr
    assert result.stderr.strip() == ""
    loud = rinions("--seconds", "0.3")
    assert "demo motion" in loud.stderr


def test_config_file_given_before_the_command(tmp_path: Path) -> None:
    cfg = tmp_path / "r.toml"
    cfg.write_text('group = "FROM_FILE"\n')
    result = rinions("--config", str(cfg), "config", "show")
    assert result.returncode == 0, result.stderr
    assert 'group = "FROM_FILE"' in result.stdout


def test_the_guide_lists_every_built_in_driver_option() -> None:
    from rinions.drivers import registry

    guide = (ROOT / "docs" / "guide.md").read_text()
    table = guide[guide.index("## Driver options") :]
    for name in ("file", "synthetic", "openni2", "kinect", "demo", "vmc"):
        for key in registry.load_driver(name).options:
            assert f"`{key}`" in table, (name, key)


def free_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.mark.parametrize(("args", "status", "words"), [
    (("-p", "99999"), USAGE, ("--port 99999", "65535")),
    (("-p", "abc"), USAGE, ("-p/--port", "invalid int")),
    (("--bind", "10.99.99.99", "-p", "0"), RUNTIME, ("--bind 10.99.99.99", "address of this")),
    (("--bind", "not.a.host.invalid", "-p", "0"), RUNTIME, ("--bind", "does not resolve")),
    (("-u", "nosuchuser", "-p", "0"), USAGE, ("-u/--user", "nosuchuser", "no such user")),
    (("-l", "-p", "0", "-f", "{cfg}"), RUNTIME, ("-l/--log-file", "does not exist")),
    (("-l", "/nonexistent/dir/x.log", "-p", "0"), RUNTIME, ("/nonexistent/dir", "does not exist")),
    (("--pid-file", "/nonexistent/x.pid", "-p", "0"), RUNTIME, ("--pid-file", "does not exist")),
    (("--max-registrants", "0", "-p", "0"), USAGE, ("--max-registrants 0", "at least 1")),
    (("--stats", "-1", "-p", "0"), USAGE, ("--stats -1",)),
    (("--spin-us", "-5", "-p", "0"), USAGE, ("--spin-us -5",)),
    (("-p", "8250"), USAGE, ("--port 8250", "inside the data-port range")),
    (("-f", "{bogus}", "-p", "0"), USAGE, ("BogusKey", "unknown key", ":2:")),
    (("-f", "{badint}", "-p", "0"), USAGE, ("MaxUdpDataPort", "not a whole number")),
])  # fmt: skip
def test_relay_settings_are_one_line(tmp_path: Path, args, status, words) -> None:
    files = {
        "{cfg}": "Temp_File_Dir /nonexistent/anm/\n",
        "{bogus}": "MinUdpDataPort 8201\nBogusKey 1\n",
        "{badint}": "MaxUdpDataPort abc\n",
    }
    real = []
    for arg in args:
        if arg in files:
            path = tmp_path / "anm.conf"
            path.write_text(files[arg])
            arg = str(path)
        real.append(arg)
    result = rinions("relay", *real, timeout=30)
    line = one_line_error(result, status, *words)
    assert "invalid literal" not in line


def test_relay_port_in_use_is_one_line() -> None:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        result = rinions("relay", "--bind", "127.0.0.1", "-p", str(port), timeout=30)
    one_line_error(result, RUNTIME, f"--port {port}", "already in use")


def test_relay_with_every_data_port_taken_stops_with_one_line() -> None:
    import socket

    socks = []
    try:
        first = free_port()
        for port in range(first, first + 3):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", port))
            socks.append(s)
        result = rinions("relay", "--bind", "127.0.0.1", "-p", "0", "--min-port", str(first),
                         "--max-port", str(first + 2), timeout=30)  # fmt: skip
    except OSError:
        pytest.skip("platform: no three consecutive free ports")
    finally:
        for s in socks:
            s.close()
    one_line_error(result, RUNTIME, "no data port is free", "--min-port/--max-port")


def test_relay_help_shows_the_defaults() -> None:
    text = " ".join(rinions("relay", "--help").stdout.split())
    for default in ("default 8201", "default 8299", "default 300", "default 600"):
        assert default in text, default
