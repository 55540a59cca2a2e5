"""open_bus backends that need no broker: udp_multicast guards, virtual, socketcan errors."""

from __future__ import annotations

from pathlib import Path

import can
import pytest

from rig.bus import check_udp_group, interface_exists, open_bus
from rig.config import BusConfig, RigConfig, RigSection
from rig.errors import BusError


def bus(**kw) -> BusConfig:
    return BusConfig(dbc="x.dbc", **kw)


def rig_config(**buses) -> RigConfig:
    return RigConfig(Path("config/rig.toml"), {"rig": RigSection(), "bus": buses}, {})


@pytest.mark.parametrize(
    "group, hop, words",
    [
        ("239.74.163.2", 0, ["IPv4", "239.74.163.2"]),
        ("ff15:7079:7468:6f6e:6465:6d6f:6d63:6173", 0, ["ff11::/16", "ff15:7079"]),
        ("ff02::1", 0, ["ff11::/16", "ff02::1"]),
        ("ff12::1", 0, ["ff11::/16", "ff12::1"]),
        ("ff11::1", 1, ["hop_limit", "ff11::1"]),
        ("ff11::1", 255, ["hop_limit"]),
        ("", 0, ["needs a group"]),
        ("not-an-address", 0, ["not-an-address"]),
        ("::1", 0, ["ff11::/16"]),
    ],
)
def test_udp_multicast_refuses_groups_that_can_leave_the_host(group, hop, words):
    b = bus(backend="udp_multicast", group=group, hop_limit=hop)
    with pytest.raises(BusError) as ei:
        open_bus("dcs", b)
    text = str(ei.value)
    assert text.startswith("bus dcs: ")
    assert "\n" not in text
    for w in words:
        assert w in text


def test_udp_multicast_refuses_a_hop_limit_passed_as_keyword():
    with pytest.raises(BusError, match="hop_limit"):
        open_bus("dcs", bus(backend="udp_multicast", group="ff11::7"), hop_limit=1)


def test_udp_group_check_accepts_interface_local_groups():
    check_udp_group("dcs", "ff11::1", 0)
    check_udp_group("dcs", "ff11:abcd::42", 0)


def test_udp_multicast_good_group_carries_frames():
    pytest.importorskip("msgpack", reason="python-can's udp_multicast needs msgpack (not installed)")
    b = bus(backend="udp_multicast", group="ff11::7a3e", port=43917, hop_limit=0)
    try:
        rx = open_bus("dcs", b)
    except BusError as exc:
        pytest.skip(f"IPv6 multicast on this kernel: {exc}")
    try:
        try:
            tx = open_bus("dcs", b)
        except BusError as exc:
            pytest.skip(f"IPv6 multicast on this kernel: {exc}")
        try:
            try:
                tx.send(can.Message(arbitration_id=0x42, data=b"\x01\x02", is_extended_id=False))
            except can.CanError as exc:
                pytest.skip(f"IPv6 multicast send on this kernel: {exc}")
            m = rx.recv(2.0)
            if m is None:
                pytest.skip("the kernel did not loop the ff11:: multicast back (no multicast route)")
            assert m.arbitration_id == 0x42 and bytes(m.data) == b"\x01\x02"
        finally:
            tx.shutdown()
    finally:
        rx.shutdown()


def test_virtual_backend_connects_buses_of_one_rig_only(monkeypatch):
    b = bus(backend="virtual")
    a1 = open_bus("dcs", b, rig="r1")
    a2 = open_bus("dcs", b, rig="r1")
    other = open_bus("dcs", b, rig="r2")
    try:
        a1.send(can.Message(arbitration_id=0x10, data=b"\x05", is_extended_id=False))
        m = a2.recv(1.0)
        assert m is not None and m.arbitration_id == 0x10
        assert other.recv(0.05) is None
        assert a1.recv(0.05) is None  # no own messages unless asked
    finally:
        for x in (a1, a2, other):
            x.shutdown()


def test_virtual_backend_from_a_rig_config_and_filters():
    cfg = rig_config(dcs=bus(backend="virtual", name="dcs"))
    a = open_bus("dcs", cfg, rig="rf", receive_own_messages=True)
    f = open_bus("dcs", cfg, rig="rf", can_filters=[{"can_id": 0x100, "can_mask": 0x7F0, "extended": False}])
    try:
        for i in (0x105, 0x205):
            a.send(can.Message(arbitration_id=i, is_extended_id=False))
        assert [a.recv(1.0).arbitration_id for _ in range(2)] == [0x105, 0x205]
        assert f.recv(1.0).arbitration_id == 0x105
        assert f.recv(0.05) is None
    finally:
        a.shutdown()
        f.shutdown()


def test_unknown_bus_in_a_rig_config_is_one_line():
    with pytest.raises(BusError, match=r"bus 'dsc': not in config/rig\.toml \(known buses: dcs\)"):
        open_bus("dsc", rig_config(dcs=bus(backend="virtual")))


def test_socketcan_without_the_interface_is_refused():
    with pytest.raises(BusError, match="bus dcs: SocketCAN interface nosuchcan7 does not exist"):
        open_bus("dcs", bus(backend="socketcan", interface="nosuchcan7"))
    with pytest.raises(BusError, match="bus dcs: backend socketcan needs an interface"):
        open_bus("dcs", bus(backend="socketcan"))


def test_interface_exists():
    assert interface_exists("lo")
    assert not interface_exists("nosuchcan7")
    assert not interface_exists("")
    assert not interface_exists("../lo")
    assert not interface_exists("..")


def test_bad_config_type():
    with pytest.raises(BusError, match="expected a RigConfig or a BusConfig"):
        open_bus("dcs", {"backend": "virtual"})  # type: ignore[arg-type]


@pytest.mark.parametrize("kw, text", [
    ({"bitrate": 0}, "bitrate: expected a positive integer"),
    ({"bitrate": "fast"}, "bitrate: expected a positive integer"),
    ({"data_bitrate": -1}, "data_bitrate: expected a positive integer"),
    ({"bit_timing": "yes"}, "bit_timing: expected true or false"),
])
def test_rigbus_arguments_are_checked_before_any_broker_starts(kw, text, no_leaks):
    with pytest.raises(can.CanInitializationError, match=text):
        can.Bus(interface="rigbus", channel="unit/dcs", **kw)
    assert not list(no_leaks.rglob("bus-*"))


def test_rigbus_bad_filters_are_refused(no_leaks):
    with pytest.raises(ValueError, match="bad filter"):
        can.Bus(interface="rigbus", channel="unit/dcs", can_filters=[{"can_mask": 1}])
    assert not list(no_leaks.rglob("bus-*"))
