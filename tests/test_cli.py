"""The ``rinions`` command line: subcommands, help, version, errors as single lines."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import uuid as uuidlib

import pytest

from rinions import __version__, cli, config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def rinions(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """Run ``python -m rinions`` as a user would: private SHM prefix, no user config file."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("RINIONS_")}
    env.update(PYTHONPATH=ROOT, XDG_CONFIG_HOME=os.path.join(ROOT, "build", "no-config"),
               RINIONS_SHM_PREFIX=f"tcli{uuidlib.uuid4().hex[:8]}_")
    return subprocess.run(
        [sys.executable, "-m", "rinions", *args],
        capture_output=True, text=True, env=env, timeout=timeout, cwd=ROOT,
    )


@pytest.fixture(autouse=True)
def no_user_config(monkeypatch, tmp_path):
    monkeypatch.setattr(config, "default_config_path", lambda: tmp_path / "absent.toml")
    for key in list(os.environ):
        if key.startswith("RINIONS_") and key != "RINIONS_SHM_PREFIX":
            monkeypatch.delenv(key)


def test_version(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"rinions {__version__}"


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        ([], ["run"]),
        (["--driver", "demo"], ["run", "--driver", "demo"]),
        (["monitor", "--once"], ["monitor", "--once"]),
        (["--help"], ["--help"]),
        (["config", "show"], ["config", "show"]),
    ],
)
def test_no_subcommand_means_run(argv, expected):
    assert cli._with_default_command(argv) == expected


@pytest.mark.parametrize("command", ["run", "relay", "monitor", "drivers", "devices",
                                     "target-bvh", "config"])
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main([command, "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    assert f"rinions {command}" in text and len(text) > 200


def test_top_level_help_lists_commands_and_first_steps(capsys):
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    text = capsys.readouterr().out
    for command in cli.SUBCOMMANDS:
        assert command in text
    assert "rinions monitor" in text and "first steps" in text


def test_run_help_lists_every_config_key(capsys):
    with pytest.raises(SystemExit):
        cli.main(["run", "--help"])
    text = capsys.readouterr().out
    for key in config.KEYS:
        assert cli._flag(key) in text


def test_config_show_reports_sources(capsys, monkeypatch):
    monkeypatch.setenv("RINIONS_GROUP", "FROMENV")
    assert cli.main(["config", "show", "--fps", "12", "--no-mirror"]) == 0
    text = capsys.readouterr().out
    assert "fps = 12.0  # command line" in text
    assert 'group = "FROMENV"  # RINIONS_GROUP' in text
    assert "mirror = false  # command line" in text


def test_config_show_json_with_file(tmp_path, capsys):
    path = tmp_path / "c.toml"
    path.write_text('driver = "synthetic"\nwindow = 5\n')
    assert cli.main(["config", "show", "--json", "--config", str(path), "--window", "9"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["file"] == str(path)
    assert data["values"]["driver"] == "synthetic" and data["values"]["window"] == 9
    assert data["sources"]["window"] == "command line"


def test_bad_value_is_one_line_naming_the_key(capsys, monkeypatch):
    monkeypatch.setenv("RINIONS_UUID", "1234")
    assert cli.main(["config", "show"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'uuid'" in err[0] and "RINIONS_UUID" in err[0]


def test_usage_mistake_goes_through_argparse(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["run", "--no-such-option"])
    assert exit_info.value.code == 2
    assert "unrecognized arguments" in capsys.readouterr().err


def test_drivers_command_lists_builtins(capsys):
    assert cli.main(["drivers", "--json"]) == 0
    infos = {d["name"]: d for d in json.loads(capsys.readouterr().out)}
    assert {"openni2", "kinect", "file", "synthetic", "demo"} <= set(infos)
    assert all("available" in d for d in infos.values())


@pytest.mark.skipif(
    importlib.util.find_spec("openni") is not None, reason="platform: the real OpenNI is installed"
)
def test_openni2_without_openni_is_one_clear_line():
    result = rinions("--driver", "openni2", "--seconds", "1")
    assert result.returncode != 0
    errors = [line for line in result.stderr.splitlines() if "error" in line]
    assert len(errors) == 1, result.stderr
    assert "openni2" in errors[0] and "pip install openni" in errors[0]
    assert "Traceback" not in result.stderr and result.stdout == ""


def test_auto_falls_back_to_demo_with_notice():
    result = rinions("--driver", "auto", "--seconds", "0.5")
    assert result.returncode == 0, result.stderr
    lines = result.stderr.splitlines()
    notices = [line for line in lines if line.startswith("rinions:") and "demo" in line]
    assert len(notices) == 1 and "no depth sensor" in notices[0]


def test_output_into_a_closed_pipe_is_not_an_error() -> None:
    import subprocess
    import sys

    # `true` exits at once, so the listing is written into a pipe nobody reads
    cmd = f"'{sys.executable}' -m rinions drivers | true"
    result = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, timeout=60)
    assert "Traceback" not in result.stderr
    assert "BrokenPipeError" not in result.stderr
