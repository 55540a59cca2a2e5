"""No lost data: ``rig record`` writes every frame the broker delivered, at full load.

Each test runs its own brokers (a fresh rig name) with the shipped [bus] settings: dcs at
500 kbit/s with bit-timing emulation, harness (the plant's wires) without it. The recorder
(``rig record`` as a process) attaches first; then sender processes saturate the buses through
the brokers: on dcs one sender of 8-byte frames as fast as the emulated bus takes them and one
of 4-byte frames, on harness one of 8-byte frames as fast as the broker and the recorder take
them (backpressure). Every frame carries its sender's sequence number. When the
senders are done the broker's own counts are read (frames transmitted per bus, and frames
delivered to the recorder's connection) and the recorder is stopped:

- SIGINT and SIGTERM: the file is complete: frames on the bus == frames delivered to the
  recorder == frames in the file == frames the senders sent, each sender's sequence whole and
  in order; python-can's reader and cantools' candump parser read it;
- SIGKILL in the middle of the load: the file is readable up to its last flush (no torn line or
  block), holds at least what was on disk before the kill, and every sender's frames in it are
  a gap-free prefix of what it sent.

Run as a script, this file is a sender: ``python test_no_lost_data.py sender BUS ID DLC SECONDS``.
"""

from __future__ import annotations

import io
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import pytest

HERE = Path(__file__).resolve()
ROOT = HERE.parents[2]
pytestmark = pytest.mark.integration


def _sender(bus: str, can_id: str, dlc: str, seconds: str) -> int:
    """Send numbered frames as fast as the bus takes them for SECONDS; print how many."""
    import can

    cid, n_bytes, dur = int(can_id, 16), int(dlc), float(seconds)
    pad = bytes(range(0xA0, 0xA8))
    with can.Bus(interface="rigbus", channel=bus, receive=False) as b:
        print("ready", flush=True)
        sys.stdin.readline()  # "go"
        n = 0
        retries = 0
        t_end = time.monotonic() + dur
        while time.monotonic() < t_end:
            msg = can.Message(arbitration_id=cid, is_extended_id=False,
                              data=(n.to_bytes(4, "little") + pad)[:n_bytes])
            try:
                b.send(msg, timeout=5.0)
            except can.CanError:  # held back too long: nothing was sent, send the same number again
                retries += 1
                continue
            n += 1
    print(f"sent {n} retries {retries}", flush=True)
    return 0


if __name__ == "__main__":  # pragma: no cover - the sender process
    sys.exit(_sender(*sys.argv[2:]) if sys.argv[1] == "sender" else 2)


import can  # noqa: E402
import cantools  # noqa: E402

from rig import paths  # noqa: E402
from rig.bus import rigbus_control  # noqa: E402
from rig.errors import BusError  # noqa: E402
from rig.recorder import read_recording  # noqa: E402

#: (bus, id, dlc) of the senders
SENDERS = [("dcs", 0x300, 8), ("dcs", 0x301, 4), ("harness", 0x302, 8)]


def rig_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "rig.cli.main", *args]


def _clients(bus: str) -> list[dict]:
    try:
        return rigbus_control(None, bus, {"op": "clients"})["clients"]
    except BusError:
        return []


def _stats(bus: str) -> dict:
    return rigbus_control(None, bus, {"op": "stats"})["stats"]


def _wait(pred, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v:
            return v
        assert time.monotonic() < deadline, f"{what}: not within {timeout_s} s"
        time.sleep(0.05)


class Load:
    """The sender processes: started together, each reporting how many frames it sent."""

    def __init__(self, seconds: float):
        self.procs = [subprocess.Popen([sys.executable, str(HERE), "sender", bus, f"{cid:X}", str(dlc), str(seconds)],
                                       stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                       text=True, cwd=ROOT) for bus, cid, dlc in SENDERS]
        for p in self.procs:
            assert p.stdout.readline().strip() == "ready", p.stderr.read()

    def go(self) -> None:
        for p in self.procs:
            p.stdin.write("go\n")
            p.stdin.flush()

    def finish(self, timeout: float) -> dict[tuple[str, int], int]:
        sent = {}
        for (bus, cid, _), p in zip(SENDERS, self.procs):
            out, err = p.communicate(timeout=timeout)
            assert p.returncode == 0, err
            sent[(bus, cid)] = int(out.split("sent ")[1].split()[0])
        return sent

    def kill(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
            p.communicate()


class Recording:
    """A ``rig record --wait FILE dcs harness`` process, attached before the load starts."""

    def __init__(self, out: Path, *extra: str):
        self.out = out
        self.p = subprocess.Popen(rig_cmd("record", "--wait", "-q", str(out), "dcs", "harness", *extra), cwd=ROOT,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for bus in ("dcs", "harness"):
            _wait(lambda bus=bus: any(c["pid"] == self.p.pid for c in _clients(bus)) or self.p.poll() is not None, 60,
                  f"recorder on {bus}")
            assert self.p.poll() is None, self.p.communicate()[1]

    def delivered(self, bus: str) -> int:
        """Frames the broker has handed to the recorder's connection."""
        mine = [c for c in _clients(bus) if c["pid"] == self.p.pid]
        assert len(mine) == 1, _clients(bus)
        return int(mine[0]["rx_frames"])

    def stop(self, sig: int, timeout: float = 60.0) -> tuple[int, str]:
        self.p.send_signal(sig)
        _, err = self.p.communicate(timeout=timeout)
        return self.p.returncode, err

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
        self.p.communicate()


def _stop_brokers() -> None:
    for bus in ("dcs", "harness"):
        try:
            rigbus_control(None, bus, {"op": "stop"}, timeout=2.0)
        except BusError:
            pass
    d = paths.run_dir(create=False)
    deadline = time.monotonic() + 15
    while list(d.glob("bus-*.pid")) and time.monotonic() < deadline:
        time.sleep(0.1)


def numbered(frames) -> dict[tuple[str, int], list[int]]:
    """Sequence numbers per (bus, sender id), in file order."""
    out = defaultdict(list)
    for m in frames:
        if m.is_error_frame:
            continue
        out[(str(m.channel), m.arbitration_id)].append(int.from_bytes(bytes(m.data[:4]), "little"))
    return out


def log_frames_three_ways(path: Path) -> tuple[list, int, int]:
    """The frames of a .log by the rig's reader, and the frame counts by python-can's reader
    (``can.LogReader``, the file as it is) and by cantools' candump parser."""
    text = path.read_text()
    assert not [ln for ln in text.split("\n") if ln.startswith("#")], "frame lines only (the events are beside it)"
    assert text.endswith("\n"), "the last line is whole"
    n_pycan = len(list(can.LogReader(str(path))))
    n_cantools = sum(1 for _ in cantools.logreader.Parser(io.StringIO(text)))
    rec = read_recording(path)
    assert rec.bad_lines == 0
    return rec.frames, n_pycan, n_cantools


def _run_full_load(tmp_path: Path, seconds: float, sig: int, suffix: str) -> dict:
    out = tmp_path / f"run{suffix}"
    rec = Recording(out)
    load = None
    try:
        from rig.config import load_config

        shipped = load_config(ROOT / "config" / "rig.toml").bus
        for bus in ("dcs", "harness"):
            st = _stats(bus)
            assert st["bit_timing"] is shipped[bus].bit_timing and st["frames"] == 0, st
        load = Load(seconds)
        load.go()
        sent = load.finish(timeout=seconds + 120)
        load = None
        # every frame has left the broker: its counts are final
        on_bus = {}
        for bus in ("dcs", "harness"):
            _wait(lambda bus=bus: _stats(bus)["pending_frames"] == 0, 30, f"{bus} drained")
            st = _stats(bus)
            on_bus[bus] = st["frames"]
            # nobody was cut off for stalling, nothing dropped by the broker
            assert st["disconnects"]["stalled"] == 0 and st["disconnects"]["refused"] == 0, st["disconnects"]
            assert st["errors"]["dropped"] == 0 and st["errors"]["bus_off_dropped"] == 0, st["errors"]
        delivered = {bus: rec.delivered(bus) for bus in on_bus}
        rc, err = rec.stop(sig)
    finally:
        if load is not None:
            load.kill()
        rec.kill()
        _stop_brokers()
    assert rc == 0, err
    per_bus_sent = defaultdict(int)
    for (bus, _), n in sent.items():
        per_bus_sent[bus] += n
    assert on_bus == dict(per_bus_sent) == delivered, (on_bus, dict(per_bus_sent), delivered)
    if suffix == ".log":
        frames, n_pycan, n_cantools = log_frames_three_ways(out)
        assert n_pycan == n_cantools == len(frames) == sum(on_bus.values())
    else:
        frames = list(can.BLFReader(str(out)))
        named = read_recording(out).frames
        assert len(frames) == len(named) == sum(on_bus.values())
        frames = named
    got = numbered(frames)
    for key, n in sent.items():
        assert got[key] == list(range(n)), f"{key}: {len(got[key])} frames in the file, {n} sent, in order"
    events = read_recording(out).events
    assert events[-1].kind == "stop" and int(events[-1].fields["frames"]) == sum(on_bus.values())
    assert not [e for e in events if e.kind == "gap"]
    return {"on_bus": on_bus, "sent": sent, "seconds": seconds}


@pytest.mark.parametrize("sig, suffix", [(signal.SIGINT, ".log"), (signal.SIGTERM, ".log"),
                                         (signal.SIGTERM, ".blf")], ids=["sigint-log", "sigterm-log", "sigterm-blf"])
def test_recorder_writes_every_delivered_frame_and_flushes_on_signal(tmp_path, sig, suffix):
    r = _run_full_load(tmp_path, 5.0, sig, suffix)
    print(f"\n5 s at full load ({suffix}, stopped by {signal.Signals(sig).name}): {r['on_bus']} frames on the buses, "
          f"all in the file")
    # the emulated dcs bus was the bottleneck: at 500 kbit/s, near its frame rate (sanity bound only)
    assert r["on_bus"]["dcs"] > 5.0 * 1000, r


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_sixty_seconds_at_full_load_nothing_lost(tmp_path):
    r = _run_full_load(tmp_path, 60.0, signal.SIGINT, ".log")
    print(f"\n60 s at full load: {r['on_bus']} frames on the buses, all of them in the file; senders {r['sent']}")


@pytest.mark.parametrize("suffix", [".log", ".blf"])
def test_sigkill_under_load_leaves_a_readable_prefix(tmp_path, suffix):
    out = tmp_path / f"killed{suffix}"
    rec = Recording(out, "--flush-interval", "0.2")
    load = None
    try:
        load = Load(30.0)
        load.go()

        def on_disk() -> int:
            try:
                if suffix == ".log":
                    return log_frames_three_ways(out)[1]
                return len(list(can.BLFReader(str(out))))
            except Exception:  # noqa: BLE001 - a flush in progress: look again
                return -1

        _wait(lambda: on_disk() > 2000, 60, "frames flushed to disk under load")
        time.sleep(0.5)

        def readable() -> int | None:
            n = on_disk()
            return n if n > 0 else None  # (-1: caught in the middle of a flush)

        before = _wait(readable, 10, "a readable file between flushes")
        rec.p.send_signal(signal.SIGKILL)
        rec.p.wait(20)
    finally:
        if load is not None:
            load.kill()
        rec.kill()
        _stop_brokers()
    if suffix == ".log":
        frames, n_pycan, n_cantools = log_frames_three_ways(out)
        assert n_pycan == n_cantools == len(frames) >= before
    else:
        frames = list(can.BLFReader(str(out)))  # python-can reads it without an error
        assert len(frames) >= before
        frames = read_recording(out).frames
    got = numbered(frames)
    assert set(got) <= {(bus, cid) for bus, cid, _ in SENDERS} and got
    for key, seq in got.items():
        assert seq == list(range(len(seq))), f"{key}: frames in the file are not a gap-free prefix"


def test_every_reader_reads_a_recorded_log_as_it_is(tmp_path):
    """python-can's CanutilsLogReader and can.LogReader, ``python -m can.player`` and
    ``cantools decode`` read the recorded .log as it is, each counting the broker's frames
    (can-utils' log2asc and canplayer: tests/vcan/test_recording_can_utils.py, in the VM)."""
    from rig.dbc import Codec

    out = tmp_path / "plain.log"
    codec = Codec(ROOT / "dbc" / "dcs.dbc", "dcs")
    rec = Recording(out)
    try:
        with can.Bus(interface="rigbus", channel="dcs", receive=False) as b:
            for i in range(200):  # DBC frames, so that cantools decodes each of them
                b.send(codec.encode("REF", {"CYCLE_COUNT": i % 4, "MASTER_ID": 1}))
        _wait(lambda: rec.delivered("dcs") == 200, 20, "delivered")
        on_bus = _stats("dcs")["frames"]
        rc, err = rec.stop(signal.SIGINT)
    finally:
        rec.kill()
        _stop_brokers()
    assert rc == 0, err
    assert on_bus == 200
    assert len(list(can.CanutilsLogReader(str(out)))) == len(list(can.LogReader(str(out)))) == on_bus
    # cantools decode: every line decoded (`... :: REF(...)`)
    dec = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(ROOT / "dbc" / "dcs.dbc")],
                         stdin=open(out), capture_output=True, text=True, timeout=60)
    assert dec.returncode == 0, dec.stderr
    assert sum(" :: REF(" in line for line in dec.stdout.splitlines()) == on_bus, dec.stdout[-500:]
    # python -m can.player plays it back onto the bus, frame for frame
    listen = can.Bus(interface="rigbus", channel="harness")
    try:
        play = subprocess.run([sys.executable, "-m", "can.player", "-i", "rigbus", "-c", "harness", "--ignore-timestamps",
                               str(out)], capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert play.returncode == 0, play.stderr
        got = []
        while len(got) < on_bus:
            m = listen.recv(timeout=10.0)
            assert m is not None, f"{len(got)} of {on_bus} frames played back"
            got.append(m)
    finally:
        listen.shutdown()
        _stop_brokers()
    assert [bytes(m.data) for m in got] == [bytes(m.data) for m in can.LogReader(str(out))]
    # the events are beside the file
    assert [e.kind for e in read_recording(out).events][-1] == "stop"
