"""``rinions devices``: sensors recognised by USB id from sysfs, pyusb and hidapi listings."""

from __future__ import annotations

import json
import sys
import types

import pytest

from rinions import cli, devices


def make_sysfs(root, entries):
    for name, vid, pid, product in entries:
        d = root / name
        d.mkdir(parents=True)
        (d / "idVendor").write_text(f"{vid:04x}\n")
        (d / "idProduct").write_text(f"{pid:04x}\n")
        if product:
            (d / "product").write_text(product + "\n")
    (root / "usb1-port1").mkdir()  # an interface-like entry without ids is skipped


def test_sysfs_listing_finds_kinect_and_xtion(tmp_path):
    make_sysfs(tmp_path, [
        ("1-1", 0x045E, 0x02AE, "Xbox NUI Camera"),
        ("1-2", 0x1D27, 0x0601, "PrimeSense Device"),
        ("2-1", 0x046D, 0xC52B, "Unifying Receiver"),
        ("3-1", 0x045E, 0x02D8, ""),
    ])  # fmt: skip
    found = devices.find_sensors(devices.sysfs_devices(tmp_path))
    assert [(s.vendor_id, s.product_id, s.location) for s in found] == [
        ("045e", "02ae", "1-1"), ("1d27", "0601", "1-2"), ("045e", "02d8", "3-1"),
    ]  # fmt: skip
    assert "Kinect v1" in found[0].model and "Xtion" in found[1].model
    assert "Kinect v2" in found[2].model and found[1].driver == "openni2"


def test_missing_sysfs_gives_nothing(tmp_path):
    assert list(devices.sysfs_devices(tmp_path / "absent")) == []


def test_same_sensor_through_two_listings_is_listed_once():
    seen = [
        devices.UsbDevice(0x1D27, 0x0600, "", "1-4", "sysfs"),
        devices.UsbDevice(0x1D27, 0x0600, "", "bus 1 address 5", "pyusb"),
        devices.UsbDevice(0x045E, 0x02C4, "Xbox NUI", "/dev/hidraw0", "hidapi"),
    ]
    found = devices.find_sensors(seen)
    assert [(s.product_id, s.source) for s in found] == [("0600", "sysfs"), ("02c4", "hidapi")]


def test_pyusb_and_hidapi_listings(monkeypatch):
    usb_dev = types.SimpleNamespace(idVendor=0x045E, idProduct=0x02BF, bus=3, address=7)
    usb_core = types.ModuleType("usb.core")
    usb_core.find = lambda find_all: iter([usb_dev])
    usb_pkg = types.ModuleType("usb")
    usb_pkg.core = usb_core
    hid = types.ModuleType("hid")
    hid.enumerate = lambda: [
        {"vendor_id": 0x1D27, "product_id": 0x0609, "product_string": "Xtion 2", "path": b"p1"}
    ]
    monkeypatch.setitem(sys.modules, "usb", usb_pkg)
    monkeypatch.setitem(sys.modules, "usb.core", usb_core)
    monkeypatch.setitem(sys.modules, "hid", hid)
    usb_list = list(devices.pyusb_devices())
    hid_list = list(devices.hid_devices())
    assert usb_list[0].location == "bus 3 address 7" and usb_list[0].source == "pyusb"
    assert hid_list[0].product == "Xtion 2"
    found = devices.find_sensors(usb_list + hid_list)
    assert [s.product_id for s in found] == ["02bf", "0609"]


def test_sdk_bindings_report_import_errors(monkeypatch):
    fake = types.ModuleType("openni")
    fake.__version__ = "2.3.0"
    monkeypatch.setitem(sys.modules, "openni", fake)
    result = {b.module: b for b in devices.sdk_bindings(["openni", "pykinect2"])}
    assert result["openni"].importable and result["openni"].detail == "2.3.0"
    assert not result["pykinect2"].importable
    assert "pykinect2" in result["pykinect2"].detail


@pytest.mark.parametrize("as_json", [True, False])
def test_devices_command(monkeypatch, capsys, as_json):
    fake_devices = [devices.UsbDevice(0x045E, 0x02C4, "", "2-1", "sysfs")]
    monkeypatch.setattr(devices, "all_usb_devices", lambda: iter(fake_devices))
    assert cli.main(["devices", "--json"] if as_json else ["devices"]) == 0
    out = capsys.readouterr().out
    if as_json:
        data = json.loads(out)
        assert data["sensors"][0]["product_id"] == "02c4"
        assert {b["module"] for b in data["bindings"]} >= {"openni", "pykinect2"}
    else:
        assert "Kinect v2" in out and "045e:02c4" in out and "SDK bindings" in out
