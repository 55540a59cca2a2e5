"""``rig fault`` against a real rig on the embedded bus: the plant, a node's runtime, the
supervisor and the brokers, read back through PLANT_STATUS, the metrics files, the process state
and ``rig fault status``, and stamped into a ``rig record`` recording.

Each test brings up a reduced rig of the real configuration, ``rig up --only plant,daq1 --bus
rigbus`` (the plant on the harness bus; daq1 on both buses and the time master of the dcs bus),
and takes it down again (``rig down``), whatever happens.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]

ROOT = Path(__file__).resolve().parents[2]


def rig(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rig.cli.main", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def rig_popen(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "rig.cli.main", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT)


def ok(r: subprocess.CompletedProcess) -> list[str]:
    assert r.returncode == 0, f"exit {r.returncode}\nstdout: {r.stdout}\nstderr: {r.stderr}"
    assert "Traceback" not in r.stderr
    return r.stdout.splitlines()


def status() -> dict:
    r = rig("fault", "status", "--json")
    ok(r)
    return json.loads(r.stdout)


def fault_rows(st: dict, fault: str, target: str) -> list[dict]:
    return [r for r in st["faults"] if r["fault"] == fault and r["target"] == target]


def run_dir() -> Path:
    return Path(os.environ["RIG_RUN_ROOT"]) / os.environ["RIG_NAME"]


def metrics(node: str) -> dict:
    return json.loads((run_dir() / "metrics" / f"{node}.json").read_text())


def node_pid(node: str) -> int | None:
    st = json.loads((run_dir() / "supervisor.json").read_text())
    return st["processes"][node]["pid"]


def proc_state(pid: int) -> str:
    data = Path(f"/proc/{pid}/stat").read_text()
    return data[data.rfind(")") + 2]


def wait_for(pred, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            pytest.fail(f"{what}: not seen within {timeout_s} s")
        time.sleep(0.2)


def read_until(p: subprocess.Popen, text: str, timeout_s: float = 30.0) -> list[str]:
    """Lines of ``p``'s stdout up to the one containing ``text``."""
    lines: list[str] = []
    done = threading.Event()

    def reader():
        for line in p.stdout:
            lines.append(line.rstrip("\n"))
            if text in line:
                done.set()
                return
        done.set()

    threading.Thread(target=reader, daemon=True).start()
    if not done.wait(timeout_s) or not any(text in x for x in lines):
        pytest.fail(f"no line with {text!r} from {p.args}: {lines}")
    return lines


@pytest.fixture
def up():
    """A reduced real rig: the plant and daq1 on the embedded bus; always taken down."""
    r = rig("up", "--only", "plant,daq1", "--bus", "rigbus", timeout=180)
    try:
        assert r.returncode == 0, r.stdout + r.stderr
        yield
    finally:
        d = rig("down")
        if d.returncode != 0:  # the CLI itself failed: stop the supervisor directly
            from rig.supervisor import supervisor_pid

            pid = supervisor_pid(run_dir())
            if pid and pid > 0:
                os.kill(pid, signal.SIGTERM)
                deadline = time.monotonic() + 30
                while supervisor_pid(run_dir()) is not None and time.monotonic() < deadline:
                    time.sleep(0.1)


CONFIRM_S = r"\(\d+\.\d\d s\)"


def test_plant_faults_are_confirmed_listed_and_cleared(up):
    lines = ok(rig("fault", "inject", "lock", "a8"))
    assert lines[0] == "lock on a8: sent to the plant on harness (1 TEST_CMD frame)"
    assert re.fullmatch(rf"confirmed: (PLANT_STATUS FAULT_MASK bit 2 \(lock\) set|the plant lists it \(live\)) {CONFIRM_S}",
                        lines[1]), lines
    st = status()
    row = fault_rows(st, "lock", "a8")
    assert len(row) == 1 and row[0]["source"] == "plant" and row[0]["active"] and row[0]["owner"] == "plant"
    assert st["plant_status"]["fault_mask"] & (1 << 2) and "lock" in st["plant_status"]["faults"]
    assert metrics("plant")["status"]["fault_mask"] & (1 << 2)
    text = ok(rig("fault", "status"))
    assert any(re.match(r"lock\s+a8\s+plant\s+plant\s+active\s+-\s+\d+\.\d s ago\s+when cleared", x) for x in text), text
    assert text[-1].startswith("PLANT_STATUS: FAULT_MASK 0x00000004 (lock), ACTIVE_FAULTS 1")

    # a timed sensor fault with its unit: the plant keeps its time
    lines = ok(rig("fault", "inject", "bias", "nh", "2%", "--for", "5"))
    assert lines[0] == "bias on nh: value=2, for 5000 ms: sent to the plant on harness (3 TEST_CMD frames)"
    assert lines[1].startswith("confirmed: ")
    row = fault_rows(status(), "bias", "nh")
    assert row and row[0]["value"] == pytest.approx(2.0) and row[0]["duration_ms"] == pytest.approx(5000.0)
    wait_for(lambda: not fault_rows(status(), "bias", "nh"), 20, "bias on nh expiring")  # the plant ends it

    # the intermittent-contact fault of the catalogue, and an intermittent timing of another
    ok(rig("fault", "inject", "intermittent", "p_hi", "100", "--value2", "20"))
    lines = ok(rig("fault", "inject", "noise", "tc", "1", "--intermittent", "100/200"))
    row = fault_rows(status(), "noise", "tc")
    assert row and row[0]["on_ms"] == 100 and row[0]["off_ms"] == 200

    # --at: a countdown first
    lines = ok(rig("fault", "inject", "lock", "wf", "--at", "0.5"))
    assert lines[0] == "lock on wf: in 0.5 s (Ctrl-C cancels)"
    assert lines[1] == "lock on wf: sent to the plant on harness (1 TEST_CMD frame)"
    assert fault_rows(status(), "lock", "wf")

    # a command the catalogue allows but the plant refuses: not confirmed, exit 1
    r = rig("fault", "inject", "stuck", "a8", "0.01")
    assert r.returncode == 1, r.stdout + r.stderr
    assert re.fullmatch(r"not confirmed: refused by the plant: stuck on a8: expected a position between the stops "
                        rf"0\.06712 \.\. 0\.12712 m2, got 0\.01 {CONFIRM_S}", r.stdout.splitlines()[1]), r.stdout

    lines = ok(rig("fault", "clear", "lock", "a8"))
    assert lines[0] == "lock on a8: clear sent to the plant on harness"
    assert lines[1].startswith("confirmed: ")
    assert not fault_rows(status(), "lock", "a8")
    lines = ok(rig("fault", "clear", "--all"))
    assert lines[0].startswith("all faults cleared: ") and "TEST_CMD clear_all on harness, dcs" in lines[0]
    assert lines[1].startswith("confirmed: no faults reported by ")
    st = status()
    assert st["faults"] == [] and st["plant_status"]["fault_mask"] == 0
    assert ok(rig("fault", "status"))[0] == f'no faults in force (rig "{os.environ["RIG_NAME"]}")'


def test_node_faults_runtime_and_supervisor(up):
    # silence: the node's runtime applies it and lists it in its metrics
    lines = ok(rig("fault", "inject", "silence", "daq1"))
    assert lines[0] == "silence on daq1: sent to daq1 on dcs (1 TEST_CMD frame)"
    assert re.fullmatch(rf"confirmed: daq1 lists it in its metrics \(active\) {CONFIRM_S}", lines[1]), lines
    assert [f["name"] for f in metrics("daq1")["faults"]] == ["silence"]
    row = fault_rows(status(), "silence", "daq1")
    assert row and row[0]["source"] == "runtime" and row[0]["active"]
    lines = ok(rig("fault", "clear", "silence", "daq1"))
    assert lines[0] == "silence on daq1: clear sent to daq1 on dcs"
    assert lines[1].startswith("confirmed: daq1 no longer lists it")
    lines = ok(rig("fault", "inject", "slot_slip", "daq1", "2ms", "--for", "1"))
    assert lines[1].startswith("confirmed: daq1 lists it")
    wait_for(lambda: not metrics("daq1")["faults"], 10, "slot_slip on daq1 expiring")

    # stop held in the foreground with an intermittent timing; Ctrl-C clears it
    pid = node_pid("daq1")
    p = rig_popen("fault", "inject", "stop", "daq1", "--intermittent", "100/100")
    try:
        out = read_until(p, "holding it in the foreground")
        assert out[0].startswith(f"stop on daq1: intermittent 100/100 ms: SIGSTOP sent to pid {pid}; held by this process")
        row = fault_rows(status(), "stop", "daq1")
        assert row and row[0]["held_by"] == p.pid and row[0]["source"] == "supervisor"
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=30)
        assert p.returncode == 130 and "interrupted: stop on daq1: cleared" in err, err
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    time.sleep(0.2)
    assert proc_state(pid) != "T" and not fault_rows(status(), "stop", "daq1")

    # a held stop cleared from another command
    p = rig_popen("fault", "inject", "stop", "daq1", "--for", "60")
    try:
        read_until(p, "holding it in the foreground")
        assert proc_state(pid) == "T"
        lines = ok(rig("fault", "clear", "stop", "daq1"))
        assert lines[0] == f"stop on daq1: cleared (it was held by pid {p.pid}, which lets go); announced on dcs"
        assert lines[1].startswith(f"confirmed: pid {pid} runs again")
        out, err = p.communicate(timeout=30)
        assert p.returncode == 0, err
        assert re.search(r"stop on daq1: cleared by another command after \d+\.\d s", out), out
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()

    # a permanent stop: it stays after the command, until cleared
    lines = ok(rig("fault", "inject", "stop", "daq1"))
    assert lines[1].startswith(f"confirmed: pid {pid} is stopped (state T)")
    assert proc_state(pid) == "T"
    ok(rig("fault", "clear", "stop", "daq1"))
    assert proc_state(pid) != "T"

    # kill: the supervisor restarts the node
    lines = ok(rig("fault", "inject", "kill", "daq1"))
    assert lines[0] == f"kill on daq1: SIGKILL sent to pid {pid} (the supervisor restarts it); announced on dcs"
    assert lines[1].startswith(f"confirmed: pid {pid} is gone")
    wait_for(lambda: node_pid("daq1") not in (None, pid), 30, "daq1 restarted")


def test_bus_faults_and_stamps_in_a_recording(up, tmp_path):
    log = tmp_path / "run.log"
    # the stamps as comment lines in the .log itself (the default puts them in run.events.jsonl)
    rec = rig_popen("record", str(log), "-q", "--events-inline")
    try:
        wait_for(lambda: log.exists() and "rig recording" in log.read_text(), 30, "the recording started")
        ok(rig("fault", "inject", "lock", "a8"))
        # a bus fault with --for: held in the foreground, cleared on time
        lines = ok(rig("fault", "inject", "drop", "dcs", "5%", "--for", "1"))
        assert lines[0] == ("drop on dcs: value=5, for 1000 ms: broker of dcs: drop_pct = 5; held by this process "
                            "(for 1 s); announced on dcs")
        assert lines[1] == "confirmed: the broker answered: broker of dcs: drop_pct = 5"
        assert re.fullmatch(r"drop on dcs: cleared after \d+\.\d s", lines[-1]), lines
        # a permanent one, seen by status, cleared
        ok(rig("fault", "inject", "corrupt", "harness", "1"))
        row = fault_rows(status(), "corrupt", "harness")
        assert row and row[0]["source"] == "broker" and row[0]["value"] == 1.0
        assert ok(rig("fault", "clear", "corrupt", "harness"))[1].startswith("confirmed: the broker no longer reports it")
        # one node's controller bus-off
        lines = ok(rig("fault", "inject", "bus_off", "daq1"))
        assert "daq1's controller on dcs" in lines[0] and "forced bus-off" in lines[0]
        row = fault_rows(status(), "bus_off", "daq1")
        assert row and row[0]["source"] == "broker" and row[0]["detail"] == "controller on dcs bus-off"
        ok(rig("fault", "clear", "bus_off", "daq1"))
        assert not fault_rows(status(), "bus_off", "daq1")
        # the whole harness bus bus-off for a second: every controller, then every one back
        lines = ok(rig("fault", "inject", "bus_off", "harness", "--for", "1"))
        assert re.match(r"bus_off on harness: for 1000 ms: broker of harness: [2-9] controllers forced bus-off", lines[0]), lines
        assert lines[-1].startswith("bus_off on harness: cleared after")
        from rig.bus import rigbus_control

        clients = rigbus_control(os.environ["RIG_NAME"], "harness", {"op": "clients"})["clients"]
        assert clients and not any(c["bus_off"] for c in clients)
        # error frames at a rate, for a while
        lines = ok(rig("fault", "inject", "error_frames", "harness", "100", "--for", "1"))
        assert lines[-1].startswith("error_frames on harness: cleared after")
        stats = rigbus_control(os.environ["RIG_NAME"], "harness", {"op": "stats"})["stats"]
        assert 50 <= stats["errors"]["injected_error_frames"] <= 150  # 100/s for 1 s, by its clock
        ok(rig("fault", "clear", "lock", "a8"))
        time.sleep(1.0)  # the recorder's hold-back and flush
    finally:
        rec.send_signal(signal.SIGINT)
        try:
            rec.communicate(timeout=30)
        finally:
            if rec.poll() is None:
                rec.kill()
                rec.wait()
    comments = [x for x in log.read_text().splitlines() if x.startswith("#")]
    stamps = [re.sub(r"^# \(\d+\.\d{6}\) ", "", x) for x in comments]
    assert "rig fault-inject fault=lock code=2 target=a8 owner=plant bus=harness auth=ok" in stamps, comments
    assert "rig fault-clear fault=lock code=2 target=a8 bus=harness auth=ok" in stamps
    assert ("rig fault-inject fault=drop code=26 target=dcs owner=bus value=5 duration_ms=1000 bus=dcs auth=ok"
            in stamps), comments
    assert "rig fault-clear fault=drop code=26 target=dcs bus=dcs auth=ok" in stamps
    assert "rig fault-inject fault=corrupt code=27 target=harness owner=bus value=1 bus=dcs auth=ok" in stamps
    assert "rig fault-clear fault=corrupt code=27 target=harness bus=dcs auth=ok" in stamps
    assert "rig fault-inject fault=bus_off code=30 target=harness owner=bus duration_ms=1000 bus=dcs auth=ok" in stamps
    # the inject stamp of drop comes before its clear, one second apart
    t = {s: float(re.match(r"^# \((\d+\.\d+)\)", c).group(1)) for s, c in zip(stamps, comments)}
    dt = (t["rig fault-clear fault=drop code=26 target=dcs bus=dcs auth=ok"]
          - t["rig fault-inject fault=drop code=26 target=dcs owner=bus value=5 duration_ms=1000 bus=dcs auth=ok"])
    assert 0.9 <= dt <= 3.0


def test_node_fault_announcements_name_the_node_in_a_recorder_with_the_rigs_catalogue(up, tmp_path):
    """kill and stop are announced on the dcs bus; a Recorder that knows the rig's node targets
    stamps them with the node's name (``rig record`` uses the shared catalogue, see the report)."""
    from rig.bus import open_bus
    from rig.config import load_config
    from rig.dbc import Codec
    from rig.faults import catalogue_for_config
    from rig.recorder import Recorder, read_recording

    cfg = load_config(run_dir() / "rig.toml")
    path = tmp_path / "nodes.log"
    rec = Recorder(path, codecs={"dcs": Codec(cfg.bus["dcs"].dbc_path, "dcs")}, run_dir=run_dir(),
                   catalogue=catalogue_for_config(cfg))
    bus = open_bus("dcs", cfg, can_filters=[{"can_id": 0x210, "can_mask": 0x7FF, "extended": False}])
    stop = threading.Event()

    def pump():
        while not stop.is_set():
            m = bus.recv(0.1)
            if m is not None:
                rec.record(m, "dcs")
            rec.tick()

    th = threading.Thread(target=pump, daemon=True)
    th.start()
    try:
        ok(rig("fault", "inject", "stop", "daq1", "--for", "0.5"))
        ok(rig("fault", "inject", "kill", "daq1"))
        time.sleep(0.5)
    finally:
        stop.set()
        th.join(5)
        bus.shutdown()
        rec.stop()
    evs = [(e.kind, e.fields.get("fault"), e.fields.get("target"), e.fields.get("auth"))
           for e in read_recording(path).events if e.kind.startswith("fault")]
    assert evs == [("fault-inject", "stop", "daq1", "ok"), ("fault-clear", "stop", "daq1", "ok"),
                   ("fault-inject", "kill", "daq1", "ok")], evs


def test_a_babble_is_confirmed_on_the_bus_by_the_broker_s_count_of_its_identifier(up):
    """A babbling node's loop has no gaps to write its metrics in: the broker's count of the
    babble's identifier on the node's bus confirms it (rig.faults.report.BabbleOnBus)."""
    import can

    from rig.bus import open_bus
    from rig.config import load_config
    from rig.faults import catalogue_for_config
    from rig.faults.report import BabbleOnBus
    from rig.faults.state import RigState

    cfg = load_config(ROOT / "config" / "rig.toml")
    name = os.environ["RIG_NAME"]
    state = RigState(cfg, name, run_dir())
    cid = 0x7F0  # no message of dcs.dbc: all its traffic is the babble's
    req = catalogue_for_config(cfg).request("babble", "daq1", value=2000.0, value2=float(cid))
    watch = BabbleOnBus.start(state, req, "dcs")  # daq1's controller bus
    assert watch is not None and watch.bus == "dcs" and watch.normal_hz == 0.0
    assert watch.check() is None  # nothing of it on the bus yet
    tx = open_bus("dcs", cfg, rig=name)
    try:
        for k in range(BabbleOnBus.EXCESS + 5):
            tx.send(can.Message(arbitration_id=cid, is_extended_id=False, data=k.to_bytes(8, "little")))
        text = wait_for(watch.check, 10, "the broker counting the frames")
    finally:
        tx.shutdown()
    assert re.fullmatch(r"the bus dcs carries daq1's babble \(identifier 0x7F0: \d+ frames in \d+\.\d\d s\)", text), text

    # the command confirms a real babble (by the bus or the node's metrics, whichever first)
    lines = ok(rig("fault", "inject", "babble", "daq1", "500", "--value2", str(cid), "--for", "1"))
    assert lines[1].startswith("confirmed: "), lines
