"""The original config file and allow-list syntax (spec 5.10), masks checked bit for bit."""

from __future__ import annotations

import argparse
import ipaddress

import pytest
from hypothesis import given
from hypothesis import strategies as st

from rinions.errors import ConfigError
from rinions.net.relay.config import AllowList, RelayConfig, parse_allow_entry, parse_config_text
from rinions.relay import add_arguments, config_from_args

SAMPLE = """# anm_server sample
MinUdpDataPort   8201
MaxUdpDataPort 8300   # trailing comment
MaxIdleTime 600
GroupKeyPrefix NSL_
Temp_File_Dir /tmp/anm/
Hosts_Allow_File /etc/anm/hosts.allow"""  # no newline after the last line


def test_config_file_keys_and_last_line_without_newline():
    values = parse_config_text(SAMPLE)
    assert values == {
        "min_data_port": 8201,
        "max_data_port": 8300,
        "max_idle_time": 600.0,
        "group_key_prefix": b"NSL_",
        "temp_file_dir": "/tmp/anm/",
        "hosts_allow_file": "/etc/anm/hosts.allow",
    }


def test_an_unknown_key_is_an_error_naming_the_line():
    with pytest.raises(ConfigError, match=r"config:2: unknown key 'UnknownKey' \(known: Min"):
        parse_config_text("MaxIdleTime 600\nUnknownKey whatever\n")


def test_config_file_crlf_and_errors(tmp_path):
    path = tmp_path / "anm.conf"
    path.write_bytes(b"MinUdpDataPort 9000\r\nMaxUdpDataPort 9010\r\n")
    cfg = RelayConfig.from_file(path, max_data_port=9005)  # command line wins
    assert (cfg.min_data_port, cfg.max_data_port) == (9000, 9005)
    with pytest.raises(ConfigError, match="MinUdpDataPort"):
        parse_config_text("MinUdpDataPort eighty")
    with pytest.raises(ConfigError):
        RelayConfig(min_data_port=9000, max_data_port=8999)


def test_command_line_overrides_file(tmp_path):
    conf = tmp_path / "anm.conf"
    allow = tmp_path / "allow"
    allow.write_text("127.0.0.1\n")
    conf.write_text(f"MinUdpDataPort 9000\nMaxUdpDataPort 9010\nHosts_Allow_File {allow}\n")
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["-f", str(conf), "--max-port", "9004", "-p", "7000", "-ld"])
    cfg = config_from_args(args)
    assert (cfg.login_port, cfg.min_data_port, cfg.max_data_port) == (7000, 9000, 9004)
    assert cfg.allow is not None and cfg.allow.allows("127.0.0.1")
    assert not cfg.allow.allows("127.0.0.2")
    assert cfg.datalog_dir == "/var/anm_server/datalog/"


def test_unreadable_allow_file_means_no_access_control(tmp_path):
    cfg = RelayConfig(hosts_allow_file=str(tmp_path / "missing")).with_allow_file()
    assert cfg.allow is None


def mask_of(text: str) -> tuple[str, str]:
    e = parse_allow_entry(text, resolve=lambda name: "192.0.2.7")
    return str(ipaddress.IPv4Address(e.network)), str(ipaddress.IPv4Address(e.mask))


@pytest.mark.parametrize(
    ("entry", "network", "mask"),
    [
        ("192.168.1.1", "192.168.1.1", "255.255.255.255"),
        ("192.168.27", "192.168.27.0", "255.255.255.0"),
        ("192.168.27.", "192.168.27.0", "255.255.255.0"),
        ("10", "10.0.0.0", "255.0.0.0"),
        ("192.168.28.20/255.255.255.0", "192.168.28.0", "255.255.255.0"),
        ("192.168.28.10/255.255.", "192.168.0.0", "255.255.0.0"),
        ("192.168.28.0/20", "192.168.16.0", "255.255.240.0"),
        ("192.168.28.0/0", "0.0.0.0", "0.0.0.0"),
        ("relay.example.org", "192.0.2.7", "255.255.255.255"),
        ("relay.example.org/24", "192.0.2.0", "255.255.255.0"),
        ("relay.example.org/255.255.0.0", "192.0.0.0", "255.255.0.0"),
    ],
)
def test_allow_entry_forms(entry, network, mask):
    assert mask_of(entry) == (network, mask)


@pytest.mark.parametrize("bad", ["300.1.1.1", "1.2.3.4.5", "1.2.3.4/33", "1.2.3.4/x"])
def test_bad_allow_entries(bad):
    with pytest.raises(ConfigError):
        parse_allow_entry(bad)


def test_allow_list_file_text():
    text = "  # comment\r\n\r\n 192.168.27 \r\n10.1.0.0/16\n127.0.0.1"
    allow = AllowList.parse(text)
    assert len(allow.entries) == 3
    assert allow.allows("192.168.27.200") and allow.allows("10.1.255.1")
    assert allow.allows("127.0.0.1")
    assert not allow.allows("192.168.28.1") and not allow.allows("10.2.0.1")


@given(st.integers(0, 2**32 - 1), st.integers(0, 32), st.integers(0, 2**32 - 1))
def test_prefix_masks_match_ipaddress(net, bits, probe):
    text = f"{ipaddress.IPv4Address(net)}/{bits}"
    allow = AllowList.parse(text)
    network = ipaddress.IPv4Network(text, strict=False)
    assert allow.allows(str(ipaddress.IPv4Address(probe))) == (
        ipaddress.IPv4Address(probe) in network
    )


def test_budget_options_reach_the_config(tmp_path):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(
        ["-f", str(tmp_path / "none.conf"), "--data-log-max-files", "5",
         "--data-log-max-folders", "3", "--data-log-max-mb", "2", "--pending-timeout", "2.5",
         "--max-groups-per-source", "4"]
    )  # fmt: skip
    (tmp_path / "none.conf").write_text("")
    cfg = config_from_args(args)
    assert (cfg.datalog_max_files, cfg.datalog_max_folders) == (5, 3)
    assert cfg.datalog_max_bytes == 2 << 20
    assert (cfg.pending_timeout, cfg.max_groups_per_source) == (2.5, 4)
