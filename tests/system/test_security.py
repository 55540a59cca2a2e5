"""Security on a running rig (issue 9, item 3): authenticated commands, private files, no
packets off the host.

MON_CMD and TEST_CMD carry a SecOC-style truncated MAC (HMAC-SHA256, 32-bit tag, 8-bit truncated
freshness; :mod:`rig.secoc`) with the rig's key (``RUN_DIR/secoc.key``, mode 0600). On the
shipped rig (``rig up --bus rigbus``) a bus listener records the MON_CMD that ``rig cmd setpoint``
sends; then:

- the recorded frame sent again at once is refused as a replay (or, on a machine too slow to
  resend it within the 250 ms window, as stale);
- after a newer command has moved the setpoint back, the recorded one sent again after more
  than 1 s is refused as stale, by python-can and by ``rig send``, and the setpoint stays where
  the newer command put it;
- a forged command (a valid layout with a wrong MAC, or the recorded frame with its setpoint
  changed) is refused as bad_mac;
- every refusal is answered in CORE_STATUS (CMD_SEQ, CMD_RESULT) and counted (REFUSALS, the
  core's metrics);
- a TEST_CMD forged to the plant (a lock of A8 signed with another key) is refused and counted
  (plant status refused_by_reason), and no fault is inserted; a genuine one replayed is refused.

The run directory is 0700, the brokers' and the supervisor's sockets and the key 0600.
``udp_multicast`` outside ff11::/16, IPv4 or with a hop limit other than 0 is refused by
:func:`rig.bus.open_bus` (and by the configuration check) with one line.
"""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import can
import pytest

from rig import faults, paths, secoc
from rig.bus import open_bus
from rig.config import load_config
from rig.dbc import Codec
from rig.errors import BusError, ConfigError
from rig.fuzz import FrameFuzzer
from rig.processes import absolutise_paths, dump_toml

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "rig.toml"
DCS = Codec(ROOT / "dbc" / "dcs.dbc", "dcs")
HARNESS = Codec(ROOT / "dbc" / "harness.dbc", "harness")
MON_CMD = DCS.message("MON_CMD").frame_id
TEST_CMD = DCS.message("TEST_CMD").frame_id
CORE_STATUS = DCS.message("CORE_STATUS").frame_id
RESULT = {str(v): int(k) for k, v in DCS.message("CORE_STATUS").get_signal_by_name("CMD_RESULT").choices.items()}


def rig(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rig.cli.main", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def force_down() -> subprocess.CompletedProcess:
    r = rig("down")
    if r.returncode not in (0, 2) or "Traceback" in r.stderr:
        from rig.supervisor import supervisor_pid

        d = paths.run_dir(create=False)
        pid = supervisor_pid(d)
        if pid and pid > 0:
            os.kill(pid, signal.SIGTERM)
            deadline = time.monotonic() + 30
            while supervisor_pid(d) is not None and time.monotonic() < deadline:
                time.sleep(0.1)
    return r


def metrics(node: str) -> dict:
    return json.loads((paths.run_dir(create=False) / "metrics" / f"{node}.json").read_text())


def wait_for(pred, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            pytest.fail(f"{what}: not within {timeout_s} s")
        time.sleep(0.1)


class Listener:
    """Records MON_CMD, TEST_CMD and CORE_STATUS on a bus; can resend a frame the moment it sees it."""

    def __init__(self, bus_name: str, ids: list[int]):
        self.bus = can.Bus(interface="rigbus", channel=bus_name,
                           can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids])
        self.frames: list[can.Message] = []
        self.echo_next: int | None = None  # resend the next frame of this id at once
        self.echoed: list[tuple[float, can.Message]] = []
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            m = self.bus.recv(0.05)
            if m is None or m.is_error_frame:
                continue
            if self.echo_next is not None and m.arbitration_id == self.echo_next:
                self.echo_next = None
                self.bus.send(can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data), is_extended_id=False))
                self.echoed.append((time.time(), m))
            with self.lock:
                self.frames.append(m)

    def of(self, can_id: int, since: float = 0.0) -> list[can.Message]:
        with self.lock:
            return [m for m in self.frames if m.arbitration_id == can_id and m.timestamp >= since]

    def send(self, data: bytes, can_id: int = MON_CMD) -> float:
        t = time.time()
        self.bus.send(can.Message(arbitration_id=can_id, data=bytes(data), is_extended_id=False))
        return t

    def answer(self, seq: int, result: str, since: float, timeout_s: float = 10.0) -> can.Message:
        """The CORE_STATUS frame that shows (seq, result) after ``since``."""
        def found():
            for m in self.of(CORE_STATUS, since):
                d = DCS.decode(m)
                if d.status == "ok" and int(d.signals["CMD_SEQ"]) == seq and int(d.signals["CMD_RESULT"]) == RESULT[result]:
                    return m
            return None
        return wait_for(found, timeout_s, f"CORE_STATUS answer {result} for CMD_SEQ {seq}")

    def close(self) -> None:
        self.stop.set()
        self.t.join(5)
        self.bus.shutdown()


def results() -> dict:
    return dict(metrics("core")["status"]["commands"]["results"])


def setpoint() -> float:
    return float(metrics("core")["status"]["setpoints"]["pi_t_dpct"])


def seq_of(data: bytes) -> int:
    return DCS.decode(can.Message(arbitration_id=MON_CMD, data=data, is_extended_id=False)).signals["FRESHNESS"] & 0xF


def shipped_config(tmp_path: Path) -> Path:
    data = absolutise_paths(tomllib.loads(CONFIG.read_text()), CONFIG.parent)
    data["supervisor"]["up_timeout_s"] = 120.0  # seven Python nodes on a shared 2-core machine
    data["supervisor"]["watchdog_s"] = 15.0
    p = tmp_path / "rig.toml"
    p.write_text(dump_toml(data))
    return p


@pytest.mark.system
@pytest.mark.timeout(600)
def test_replayed_forged_and_stale_commands_are_refused_and_counted(tmp_path):
    up = rig("up", "--config", str(shipped_config(tmp_path)), "--bus", "rigbus")
    assert up.returncode == 0, up.stdout + up.stderr
    dcs = harness = None
    try:
        run_dir = paths.run_dir(create=False)
        # ---- private files
        assert stat.S_IMODE(run_dir.stat().st_mode) == 0o700
        assert stat.S_IMODE(run_dir.parent.stat().st_mode) == 0o700
        socks = sorted(run_dir.glob("*.sock"))
        assert {p.name for p in socks} >= {"bus-dcs.sock", "bus-harness.sock", "supervisor.sock"}
        for p in socks + [run_dir / secoc.KEY_FILE]:
            assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
        key = secoc.load_or_create_key(run_dir)
        sec = secoc.SecOC(key)

        dcs = Listener("dcs", [MON_CMD, CORE_STATUS, TEST_CMD])
        harness = Listener("harness", [TEST_CMD])
        wait_for(lambda: metrics("core")["status"]["mode"] == "normal", 60, "core in normal mode")
        r0 = results()
        refusals0 = metrics("core")["status"]["refusals"]

        # ---- a genuine command, recorded on the bus; sent again the moment it is seen
        dcs.echo_next = MON_CMD
        t_cmd = time.time()
        r = rig("cmd", "setpoint", "--pi-t", "+0.5%", "--timeout", "10")
        assert r.returncode == 0 and r.stdout.strip() == "accepted", r.stdout + r.stderr
        rec = dcs.of(MON_CMD, t_cmd)[0]
        f1 = bytes(rec.data)
        assert DCS.decode(rec, secoc.SecOC(key), int(rec.timestamp * 1000)).status in ("ok", "replay")
        wait_for(lambda: dcs.echoed, 10, "the recorded MON_CMD resent")
        t_echo, _ = dcs.echoed[0]
        quick = wait_for(lambda: next((k for k in ("replay", "stale") if results().get(k, 0) > r0.get(k, 0)), None),
                         10, "the immediate resend refused")
        dcs.answer(seq_of(f1), quick, t_echo)
        assert setpoint() == pytest.approx(0.5)

        # ---- a newer genuine command moves the setpoint back to 0
        time.sleep(0.3)  # min_cmd_interval_ms
        fresh = secoc.next_freshness(run_dir)
        f2 = DCS.encode("MON_CMD", {"CMD": 1, "SP_NH_DPCT": 0.0, "SP_PI_T_DPCT": 0.0}, freshness=fresh, secoc=sec)
        t2 = dcs.send(bytes(f2.data))
        dcs.answer(fresh & 0xF, "accepted", t2)
        wait_for(lambda: setpoint() == 0.0, 10, "setpoint back to 0")

        # ---- the recorded +0.5 % command again, more than 1 s after it was made: stale
        wait_for(lambda: time.time() - rec.timestamp > 1.5, 10, "1.5 s")
        before = results()
        t3 = dcs.send(f1)
        wait_for(lambda: results().get("stale", 0) == before.get("stale", 0) + 1, 10, "stale replay counted")
        dcs.answer(seq_of(f1), "stale", t3)
        # ... and by rig send, as an operator would (seconds later: stale, or bad_mac once it is older
        # than the 10 s in which the core still recognises its own old MACs)
        before = results()
        r = rig("send", f"{MON_CMD:03X}#{f1.hex().upper()}", "dcs")
        assert r.returncode == 0, r.stderr
        kind = wait_for(lambda: next((k for k in ("stale", "bad_mac") if results().get(k, 0) > before.get(k, 0)), None),
                        15, "rig send replay refused")
        # ---- forged: the recorded frame with its setpoint changed (MAC kept), and a fresh layout
        #      with the MAC of another key
        data = bytearray(f1)
        data[2] ^= 0x10  # SP_PI_T_DPCT bits
        before = results()
        t4 = dcs.send(bytes(data))
        wait_for(lambda: results().get("bad_mac", 0) == before.get("bad_mac", 0) + 1, 10, "tampered frame refused")
        dcs.answer(seq_of(bytes(data)), "bad_mac", t4)
        forger = FrameFuzzer(DCS, seed=9, weights={"forged_mac": 1})
        forged = next(f for f in iter(forger) if f.name == "MON_CMD")
        before = results()
        t5 = dcs.send(bytes(forged.msg.data))
        wait_for(lambda: results().get("bad_mac", 0) == before.get("bad_mac", 0) + 1, 10, "forged frame refused")
        dcs.answer(seq_of(bytes(forged.msg.data)), "bad_mac", t5)

        # ---- nothing of it moved the setpoint; every refusal is counted
        time.sleep(0.5)
        assert setpoint() == 0.0
        rs = results()
        assert rs.get("accepted", 0) == r0.get("accepted", 0) + 2, rs
        refused = sum(rs.get(k, 0) - r0.get(k, 0) for k in ("replay", "stale", "bad_mac"))
        assert refused == 5, rs
        assert metrics("core")["status"]["refusals"] - refusals0 == 5
        last = DCS.decode(dcs.of(CORE_STATUS)[-1]).signals
        assert int(last["REFUSALS"]) == (refusals0 + 5) % 256

        # ---- TEST_CMD: a lock of A8 forged with another key, sent to the plant on the harness
        plant0 = metrics("plant")["status"]
        wrong = secoc.SecOC(bytes(32))
        req = faults.CATALOGUE.request("lock", "a8")
        frames = [HARNESS.encode("TEST_CMD", sig, freshness=secoc.next_freshness(run_dir), secoc=wrong)
                  for sig in faults.encode_request(req)]
        for m in frames:
            harness.send(bytes(m.data), TEST_CMD)
        n0 = plant0["refused_by_reason"].get("bad_status", 0)
        wait_for(lambda: metrics("plant")["status"]["refused_by_reason"].get("bad_status", 0) >= n0 + len(frames), 10,
                 "forged TEST_CMD refused by the plant")
        st = metrics("plant")["status"]
        assert "auth" in st["last_refusal"], st["last_refusal"]
        assert st["active_faults"] == 0 and st["faults"] == [], st["faults"]
        # a genuine TEST_CMD (clear all) is taken; the same frame again after 1.5 s is stale
        ok = HARNESS.encode("TEST_CMD", faults.encode_clear_all(), freshness=secoc.next_freshness(run_dir), secoc=sec)
        acc0 = st["test_cmd"]["accepted"]
        harness.send(bytes(ok.data), TEST_CMD)
        wait_for(lambda: metrics("plant")["status"]["test_cmd"]["accepted"] == acc0 + 1, 10, "genuine TEST_CMD taken")
        time.sleep(1.5)
        n1 = metrics("plant")["status"]["refused_by_reason"].get("bad_status", 0)
        harness.send(bytes(ok.data), TEST_CMD)
        wait_for(lambda: metrics("plant")["status"]["refused_by_reason"].get("bad_status", 0) == n1 + 1, 10,
                 "replayed TEST_CMD refused")
        assert "stale" in metrics("plant")["status"]["last_refusal"]
        assert metrics("plant")["status"]["test_cmd"]["accepted"] == acc0 + 1
        print(f"\nsecurity: immediate resend -> {quick}, rig send replay -> {kind}, core refusals +5, "
              f"plant refused forged TEST_CMD x{len(frames)} and a stale replay")
    finally:
        for lst in (dcs, harness):
            if lst is not None:
                lst.close()
        down = force_down()
    assert down.returncode == 0, down.stderr


# ---------------------------------------------------------------------------- files of a broker


@pytest.mark.integration
def test_a_broker_keeps_its_run_directory_0700_and_its_socket_0600():
    bus = can.Bus(interface="rigbus", channel="dcs", receive=False)
    try:
        d = paths.run_dir(create=False)
        assert stat.S_IMODE(d.stat().st_mode) == 0o700
        sock = d / "bus-dcs.sock"
        assert stat.S_ISSOCK(sock.stat().st_mode) and stat.S_IMODE(sock.stat().st_mode) == 0o600
        others = [p for p in d.iterdir() if stat.S_IMODE(p.stat().st_mode) & 0o077]
        assert others == [], others  # nothing in the run directory is open to others
    finally:
        bus.shutdown()
        from rig.bus import rigbus_control

        try:
            rigbus_control(None, "dcs", {"op": "stop"}, timeout=2.0)
        except BusError:
            pass
        deadline = time.monotonic() + 15
        while (paths.run_dir(create=False) / "bus-dcs.pid").exists() and time.monotonic() < deadline:
            time.sleep(0.1)


def test_a_run_directory_opened_up_by_hand_is_made_private_again():
    d = paths.run_dir()
    os.chmod(d, 0o755)
    assert stat.S_IMODE(paths.run_dir().stat().st_mode) == 0o700


def test_a_key_readable_by_others_is_refused(tmp_path):
    d = paths.run_dir()
    secoc.load_or_create_key(d)
    os.chmod(d / secoc.KEY_FILE, 0o644)
    with pytest.raises(Exception, match="accessible by others"):
        secoc.load_or_create_key(d)


# ---------------------------------------------------------------------------- udp_multicast


def _udp_config(tmp_path: Path, group: str, hop: int):
    data = absolutise_paths(tomllib.loads(CONFIG.read_text()), CONFIG.parent)
    data["bus"]["dcs"].update(backend="udp_multicast", group=group, hop_limit=hop)
    p = tmp_path / "udp.toml"
    p.write_text(dump_toml(data))
    return data, p


@pytest.mark.parametrize("group, hop, words", [
    ("ff02::1", 0, "ff11::/16"),            # link-local: leaves the host
    ("ff05::1:3", 0, "ff11::/16"),          # site-local
    ("ff0e::1", 0, "ff11::/16"),            # global
    ("ff12::1", 0, "ff11::/16"),            # interface-local scope, but the transient flag set: not ff11::
    ("239.255.0.1", 0, "IPv4"),             # IPv4 multicast
    ("224.0.0.1", 0, "IPv4"),
    ("::1", 0, "ff11::/16"),                # not multicast at all
    ("not-an-address", 0, "ff11::/16"),
    ("", 0, "ff11::/16"),
    ("ff11::1", 1, "hop_limit"),            # the right group with packets allowed to travel
    ("ff11::1", 255, "hop_limit"),
])
def test_udp_multicast_off_the_host_is_refused_in_one_line(tmp_path, group, hop, words):
    data, path = _udp_config(tmp_path, group, hop)
    # the bus layer refuses to open it (whatever the configuration loader let through)
    from rig.config import BusConfig

    bc = BusConfig(dbc=str(ROOT / "dbc" / "dcs.dbc"), backend="udp_multicast", group=group, hop_limit=hop,
                   name="dcs")
    with pytest.raises(BusError) as e:
        open_bus("dcs", bc)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("bus dcs: ") and words in msg, msg
    # the configuration check refuses it too, naming the key
    with pytest.raises(ConfigError, match=r"bus\.dcs\.(group|hop_limit)"):
        load_config(path)
    r = subprocess.run([sys.executable, "-m", "rig.cli.main", "config", "check", str(path)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    # and a tool that opens the bus says so in one line
    r = subprocess.run([sys.executable, "-m", "rig.cli.main", "dump", "dcs", "-n", "1", "--config", str(path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr


def test_udp_multicast_on_an_interface_local_group_opens(tmp_path):
    from rig.config import BusConfig

    bc = BusConfig(dbc=str(ROOT / "dbc" / "dcs.dbc"), backend="udp_multicast", group="ff11::1:7", hop_limit=0,
                   port=43119, name="dcs")
    try:
        bus = open_bus("dcs", bc)
    except BusError as exc:  # a kernel without IPv6 multicast on loopback: refused in one line, not opened
        assert "\n" not in str(exc)
        pytest.skip(f"no IPv6 interface-local multicast here: {exc}")
    bus.shutdown()
