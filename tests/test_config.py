"""Configuration: precedence file < environment < command line, and errors naming the key."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from rinions import config
from rinions.errors import ConfigError
from rinions.formats import DEFAULT_LOGIN_PORT, DEFAULT_UUID

UUID_B = "0123abcd-4567-89ef-0123-456789abcdef"


@pytest.fixture(autouse=True)
def no_user_config(monkeypatch, tmp_path):
    """The real user's config file must not leak into these tests."""
    monkeypatch.setattr(config, "default_config_path", lambda: tmp_path / "absent.toml")


@pytest.fixture
def toml_file(tmp_path):
    def write(text: str):
        path = tmp_path / "rinions.toml"
        path.write_text(text)
        return path

    return write


def load(cli=None, *, file=None, env=None):
    return config.load(cli or {}, config_file=file, environ=env or {})


def test_defaults_without_any_source():
    eff = load()
    assert eff.config == config.RunConfig()
    assert set(eff.sources.values()) == {config.DEFAULT}
    assert eff.config.effective_output == "shm"
    assert eff.file is None


def test_precedence_file_then_env_then_command_line(toml_file):
    path = toml_file(f'fps = 10\ngroup = "FILEGROUP"\nmirror = false\nuuid = "{UUID_B}"\n')
    env = {"RINIONS_FPS": "20", "RINIONS_GROUP": "ENVGROUP"}
    eff = load({"fps": "25"}, file=path, env=env)
    assert eff.config.fps == 25.0 and eff.sources["fps"] == config.COMMAND_LINE
    assert eff.config.group == "ENVGROUP" and eff.sources["group"] == "RINIONS_GROUP"
    assert eff.config.mirror is False and str(path) in eff.sources["mirror"]
    assert eff.config.uuid == UUID_B
    assert eff.config.driver == "auto" and eff.sources["driver"] == config.DEFAULT


def test_run_table_in_file_overrides_top_level(toml_file):
    path = toml_file('driver = "demo"\n[run]\ndriver = "synthetic"\n')
    assert load(file=path).config.driver == "synthetic"


def test_default_file_in_user_config_folder(monkeypatch, tmp_path):
    default = tmp_path / "config.toml"
    default.write_text("window = 7\n")
    monkeypatch.setattr(config, "default_config_path", lambda: default)
    eff = load()
    assert eff.config.window == 7 and eff.file == default


def test_config_env_variable_names_the_file(tmp_path):
    path = tmp_path / "other.toml"
    path.write_text("beta = 2.5\n")
    assert load(env={"RINIONS_CONFIG": str(path)}).config.beta == 2.5


def test_environment_booleans_and_relay():
    eff = load(env={"RINIONS_MIRROR": "off", "RINIONS_RELAY": "relay.example.org"})
    assert eff.config.mirror is False
    assert eff.config.relay_address == ("relay.example.org", DEFAULT_LOGIN_PORT)
    assert eff.config.effective_output == "net"
    assert eff.config.uses_network and not eff.config.writes_shm


@pytest.mark.parametrize(
    ("source", "key", "value", "fragment"),
    [
        ("cli", "fps", "fast", "expected a number"),
        ("env", "fps", "-3", "between"),
        ("cli", "uuid", "not-a-uuid", "36-character"),
        ("env", "group", "x" * 17, "1 to 16"),
        ("cli", "relay", "host:99999", "port"),
        ("cli", "output", "cloud", "one of"),
        ("env", "mirror", "maybe", "true or false"),
        ("cli", "window", "16", "between"),
        ("cli", "record", "out.txt", ".bvh"),
        ("cli", "input", "/nonexistent/walk.bvh", "no such file"),
    ],
)
def test_bad_values_name_the_key_and_source(source, key, value, fragment):
    kwargs = {"cli": {key: value}} if source == "cli" else {"env": {config.env_name(key): value}}
    with pytest.raises(ConfigError) as err:
        load(**kwargs)
    text = str(err.value)
    assert repr(key) in text and fragment in text
    assert ("command line" if source == "cli" else config.env_name(key)) in text


def test_bad_value_in_file_names_key_and_file(toml_file):
    path = toml_file("fps = true\n")
    with pytest.raises(ConfigError, match=r"'fps' from config file .*rinions.toml"):
        load(file=path)


def test_unknown_key_in_file(toml_file):
    with pytest.raises(ConfigError, match="unknown key 'fsp'"):
        load(file=toml_file("fsp = 30\n"))


def test_broken_toml_and_missing_file(toml_file, tmp_path):
    with pytest.raises(ConfigError, match="rinions.toml"):
        load(file=toml_file("fps = = 3\n"))
    with pytest.raises(ConfigError, match="not found"):
        load(file=tmp_path / "missing.toml")


def test_net_output_needs_relay():
    with pytest.raises(ConfigError, match="'output'.*needs a relay"):
        load({"output": "both"})


def test_driver_options_from_every_source(toml_file):
    path = toml_file('[driver_option]\nloop = true\nspeed = 2\n')
    assert load(file=path).config.driver_option == {"loop": True, "speed": 2}
    assert load(env={"RINIONS_DRIVER_OPTION": "a=1,b=x,c=off,d=2.5"}).config.driver_option == {
        "a": 1, "b": "x", "c": False, "d": 2.5
    }
    assert load({"driver_option": ["k=v"]}).config.driver_option == {"k": "v"}
    with pytest.raises(ConfigError, match="'driver_option'"):
        load({"driver_option": ["novalue"]})


def test_render_is_valid_toml_that_loads_back(toml_file):
    eff = load({"fps": "12", "relay": "[::1]:9000", "driver_option": ["x=1"]},
               env={"RINIONS_UUID": UUID_B.upper()})
    text = config.render(eff)
    assert "fps = 12.0  # command line" in text
    assert "RINIONS_UUID" in text
    again = load(file=toml_file(text))
    assert again.config == eff.config


@given(st.uuids())
def test_any_uuid_in_any_case_is_accepted(u):
    text = str(u)
    assert config.parse_uuid(text.upper()) == text


def _uuid_oracle(text: str) -> str | None:
    """What parse_uuid must return for ``text``, worked out independently: the stripped
    text in lower case when it is five groups of 8-4-4-4-12 ASCII hex digits, else None."""
    stripped = text.strip()
    groups = stripped.split("-")
    hex_digits = set("0123456789abcdefABCDEF")
    if [len(g) for g in groups] != [8, 4, 4, 4, 12] or not set("".join(groups)) <= hex_digits:
        return None
    return stripped.lower()


@st.composite
def _uuid_like(draw) -> str:
    """Any text, or a near miss of a valid UUID: any case, one character changed, cut,
    padded with whitespace."""
    if draw(st.booleans()):
        return draw(st.text(max_size=40))
    text = str(draw(st.uuids()))
    text = text.upper() if draw(st.booleans()) else text
    at = draw(st.integers(0, 40))
    change = draw(st.sampled_from(["", "g", "-", "0", "F", " ", "\u0660", "\n"]))
    text = (text[:at] + change + text[at + 1 :])[: draw(st.integers(30, 40))]
    pad = draw(st.sampled_from(["", " ", "\t", "\n"]))
    return pad + text + pad


@given(_uuid_like())
def test_uuid_parser_accepts_exactly_the_8_4_4_4_12_hex_form(text):
    want = _uuid_oracle(text)
    if want is None:
        with pytest.raises(ValueError, match="must be the 36-character animation UUID"):
            config.parse_uuid(text)
    else:
        assert config.parse_uuid(text) == want


@given(st.integers(1, 65535), st.sampled_from(["localhost", "10.0.0.1", "[::1]", "relay.org"]))
def test_relay_round_trip(port, host):
    parsed = config.parse_relay(f"{host}:{port}")
    assert parsed == (host.strip("[]"), port)


def test_default_uuid_is_valid():
    assert config.parse_uuid(DEFAULT_UUID) == DEFAULT_UUID


def test_every_key_is_its_options_name():
    from rinions import cli

    for key in config.KEYS:
        assert cli._flag(key) == "--" + key.replace("_", "-")
    assert config.load({"frame": "root"}).config.frame == "root"


@pytest.mark.parametrize(("old", "new", "value", "parsed"), [
    ("rotation_frame", "frame", "root", "root"),
    ("driver_options", "driver_option", "speed=2", {"speed": 2}),
])  # fmt: skip
def test_old_key_names_still_read_with_a_warning(toml_file, caplog, old, new, value, parsed):
    quoted = f'"{value}"' if old != "driver_options" else "{ speed = 2 }"
    eff = load(file=toml_file(f"{old} = {quoted}\n"))
    assert getattr(eff.config, new) == parsed
    assert f"{old} is now called {new}" in caplog.text
    caplog.clear()
    eff = load(env={config.env_name(old): value})
    assert getattr(eff.config, new) == parsed
    assert f"RINIONS_{old.upper()} is now called RINIONS_{new.upper()}" in caplog.text
