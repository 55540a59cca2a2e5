"""Four toy nodes in four processes on the embedded bus (rigbus): the time-triggered schedule in
real time, and a time master killed and replaced.

The toy rig of ``tests/unit/test_runtime_toy.py`` runs with a generous layout here (1.2 ms Tx
enable per slot), since the test machine is shared: the benchmark (``python -m
rig.schedule_bench``) measures the timing itself. As under the supervisor, the node processes
and the brokers run with SCHED_FIFO when the system permits it. Every process is the runtime's entry point
(``rig.runtime.main``); each test stops its processes and the brokers.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import can
import cantools
import pytest

from rig.rtprio import realtime_env

HERE = Path(__file__).resolve().parent
UNIT = HERE.parent / "unit"
sys.path.insert(0, str(UNIT))

from test_runtime_toy import RUNTIME_LAUNCHER, load_toy, write_toy  # noqa: E402

from rig.schedule import build_schedule, frame_time_s  # noqa: E402

pytestmark = pytest.mark.integration

NODES = ("m1", "m2", "n3", "n4")
#: SCHED_FIFO priorities as the supervisor gives them ([nodes.*].rt_priority, [supervisor].broker_rt_priority)
RT_NODE, RT_BROKER = 20, 30
#: the scheduled bus's broker above the slots, as the CPU plan requires of every rig
#: (rig.cpuplan: [supervisor].slot_rt_priority 50 + 5, the shipped [bus.dcs].broker_rt_priority):
#: below them, a time master spinning at the slot priority for its REF's echo starves the
#: broker that would deliver it (at 30 it lost T1_DATA or sent it outside its window)
RT_TT_BROKER = 55


def realtime(pid: int, prio: int) -> None:
    """SCHED_FIFO for ``pid`` (0: this process) when permitted; otherwise normal scheduling."""
    try:
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(prio))
    except (OSError, AttributeError):
        pass

WIDE = '''
[schedule]
bus = "tt"
basic_cycle_ms = 10.0
cycles_in_matrix = 4
time_masters = ["m1", "m2"]
watch_us = 1000
takeover_step_us = 2000
step_lead_us = 1000
spin_us = 200

[[schedule.windows]]
kind = "reference"
name = "REF"
messages = ["REF"]
offset_us = 0
width_us = 500
tx_enable_us = 250

[[schedule.windows]]
kind = "exclusive"
owner = "m1"
messages = ["T1_DATA"]
offset_us = 500
width_us = 1600
tx_enable_us = 1200

[[schedule.windows]]
kind = "exclusive"
owner = "m2"
messages = ["T2_DATA"]
offset_us = 2100
width_us = 1600
tx_enable_us = 1200

[[schedule.windows]]
kind = "exclusive"
owner = "n3"
messages = ["T3_DATA"]
offset_us = 3700
width_us = 1600
tx_enable_us = 1200

[[schedule.windows]]
kind = "exclusive"
owner = "n4"
messages = [{ name = "T4_DATA", repeat = 2, cycle_offset = 1 }]
offset_us = 5300
width_us = 1600
tx_enable_us = 1200

[[schedule.windows]]
kind = "arbitrating"
name = "ARB"
offset_us = 6900
width_us = 1800
'''


class Rig:
    """The toy processes, a spy on the bus and the run directory."""

    def __init__(self, tmp: Path, node_args: dict[str, str] | None = None):
        self.tmp = tmp
        args = {n: ", ".join(x for x in ("keep_log = false", (node_args or {}).get(n, "")) if x) for n in NODES}
        self.path = write_toy(tmp, backend="rigbus", rate_hz=200.0, schedule=WIDE, node_args=args,
                              rt_priority=RT_NODE)
        self.cfg = load_toy(self.path)
        self.sched = build_schedule(self.cfg)
        self.rig = os.environ["RIG_NAME"]
        from rig.paths import run_dir

        # the run directory on tmpfs, where the rig puts it by default ($XDG_RUNTIME_DIR): sockets,
        # metrics and stats files written on a shared disk can stall a writer for milliseconds
        self.shm = None
        target = run_dir(self.rig, create=False)
        if Path("/dev/shm").is_dir() and not target.exists():
            self.shm = Path(tempfile.mkdtemp(prefix="rig-tt-", dir="/dev/shm"))
            target.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
            target.symlink_to(self.shm, target_is_directory=True)
        self.run_dir = run_dir(self.rig)
        self.procs: dict[str, subprocess.Popen] = {}
        self.frames: list[can.Message] = []
        self._stop = threading.Event()
        self._spy = None
        self._thread = None

    def start(self, name: str) -> None:
        # its SCHED_FIFO priority passed as the supervisor passes it: taken when its start-up is done
        env = realtime_env(self.cfg.nodes[name].rt_priority,
                           dict(os.environ, PYTHONPATH=os.pathsep.join([str(UNIT), os.environ.get("PYTHONPATH", "")])))
        log = open(self.tmp / f"{name}.log", "ab")
        self.procs[name] = subprocess.Popen(
            [sys.executable, "-c", RUNTIME_LAUNCHER, "--config", str(self.path), "--name", self.rig, "--node", name],
            stdout=log, stderr=subprocess.STDOUT, env=env, cwd=self.tmp)
        log.close()

    def broker_priority(self) -> None:
        """Give the brokers the supervisor's SCHED_FIFO priority (every frame passes through them)."""
        from rig.bus.control import broker_pid

        for bus in ("tt", "io"):
            pid = broker_pid(self.rig, bus)
            if pid:
                realtime(pid, RT_TT_BROKER if bus == "tt" else RT_BROKER)

    def spy(self) -> None:
        from rig.bus import open_bus

        self._spy = open_bus("tt", self.cfg, rig=self.rig)

        def loop():
            while not self._stop.is_set():
                m = self._spy.recv(0.1)
                if m is not None and not m.is_error_frame:
                    self.frames.append(m)

        self._thread = threading.Thread(target=loop, daemon=True)
        self._thread.start()

    def metrics(self, name: str) -> dict | None:
        try:
            return json.loads((self.run_dir / "metrics" / f"{name}.json").read_text())
        except (OSError, ValueError):
            return None

    def wait(self, pred, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if pred():
                return
            time.sleep(0.1)
        logs = {n: (self.tmp / f"{n}.log").read_text()[-600:] for n in self.procs}
        raise AssertionError(f"timed out waiting for {what}; logs: {logs}")

    def full(self, names=NODES) -> bool:
        for n in names:
            m = self.metrics(n)
            if not m or not m.get("synced") or m.get("master") != "m1":
                return False
            if not all(m["membership"].get(x) for x in names):
                return False
        return True

    def stop(self) -> None:
        self._stop.set()
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        if self._thread is not None:
            self._thread.join(2)
        if self._spy is not None:
            self._spy.shutdown()
        from rig.bus.control import broker_pid, rigbus_control
        from rig.errors import BusError

        for bus in ("tt", "io"):
            pid = broker_pid(self.rig, bus)
            try:
                rigbus_control(self.rig, bus, {"op": "stop"})
            except BusError:
                pass
            deadline = time.monotonic() + 5
            while pid and time.monotonic() < deadline:
                try:
                    os.kill(pid, 0)
                except OSError:
                    break
                time.sleep(0.02)
        if self.shm is not None:
            shutil.rmtree(self.shm, ignore_errors=True)


@pytest.fixture
def toyrig(tmp_path):
    rigs = []

    def make(**kw):
        r = Rig(tmp_path, **kw)
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.stop()


def analyse(rig: Rig, frames: list[can.Message]):
    """REFs as (start, master id, membership, gap), the frames outside their window as (name,
    offset from the REF in us, start on the bus) and the number inside."""
    db = cantools.database.load_file(str(rig.cfg.bus["tt"].dbc_path))
    sched = rig.sched
    by_id = {sl.frame_id: (sl.name, w) for w in sched.exclusive for sl in w.slots}
    refs, outside, inside = [], [], 0
    start = None
    for m in frames:
        d = frame_time_s(m, sched.bitrate)
        if m.arbitration_id == sched.ref.frame_id:
            s = db.decode_message(m.arbitration_id, m.data)
            start = m.timestamp - d
            refs.append((start, s["MASTER_ID"], s["MEMBERSHIP"], s["GAP"]))
        elif m.arbitration_id in by_id and start is not None:
            name, w = by_id[m.arbitration_id]
            rel = m.timestamp - d - start
            if w.contains(rel, d):
                inside += 1
            else:
                outside.append((name, round(rel * 1e6), m.timestamp - d))
    return refs, outside, inside


#: A watchdog wake-up this late is a machine stall that can cost a slot (Tx enable is 1.2 ms).
STALL_S = 1.0e-3
#: How long after a stall its consequences may last: a stalled master is replaced after one cycle
#: and the watch time, listens to two REFs of its backup on its return and takes the role back
#: in the tail of the third (GAP, its membership of that short cycle incomplete), then one more.
AFTER_CYCLES = 8


class Watchdogs:
    """One :mod:`stallwatch` process per CPU (SCHED_FIFO 99, above the whole rig), for ``seconds``."""

    def __init__(self, tmp: Path, seconds: float):
        self.procs, self.files = [], []
        self.data: list[dict] = []
        for cpu in sorted(os.sched_getaffinity(0)):
            out = tmp / f"stalls-cpu{cpu}.json"
            self.files.append(out)
            self.procs.append(subprocess.Popen([sys.executable, str(HERE / "stallwatch.py"), str(cpu), str(out),
                                                str(seconds)]))

    def stalls(self) -> tuple[list[tuple[float, float]], dict[int, dict]]:
        """``[(planned, woken)]`` of every stall of at least STALL_S on any CPU, and per CPU its summary."""
        for p in self.procs:
            p.wait(30)
        self.data = [json.loads(f.read_text()) for f in self.files]
        out, per_cpu = [], {}
        for d in self.data:
            big = [(a, b) for a, b in d["stalls"] if b - a >= STALL_S]
            out += big
            per_cpu[d["cpu"]] = {"fifo": d["fifo"], "wakeups": d["wakeups"], "stalls_over_1ms": len(big),
                                 "max_ms": round(max((b - a for a, b in d["stalls"]), default=0.0) * 1e3, 1)}
        return sorted(out), per_cpu

    def all_stalls(self) -> list[tuple[float, float]]:
        """Every recorded late stretch (from stallwatch.MIN_STALL_S), for the failure messages
        (after :meth:`stalls`)."""
        return sorted((a, b) for d in self.data for a, b in d["stalls"])

    def stop(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
                p.wait(5)


@pytest.fixture
def watchdogs(tmp_path):
    made = []

    def make(seconds: float) -> Watchdogs:
        w = Watchdogs(tmp_path, seconds)
        made.append(w)
        return w

    yield make
    for w in made:
        w.stop()


def test_four_toy_nodes_for_10_s_lose_no_slot_and_keep_every_frame_in_its_window(toyrig, watchdogs):
    """Zero lost slots, every frame inside its window, m1 master with full membership in every
    REF: all of it for the rig's own part. The test machine is a virtual machine whose vCPUs its
    host stops now and then (0.25 wake-ups a second more than 2 ms late on each CPU, up to 60 ms,
    in a bare SCHED_FIFO loop with no rig running); no runtime can send a slot in a stall like
    that. A watchdog at SCHED_FIFO 99 on each CPU (above every process of the rig) records those
    stalls, and every departure from the schedule must fall within one (from a cycle before it
    to AFTER_CYCLES after: the takeover and handover a master's stall sets off). The raw counts are
    printed; on a machine without such stalls this is the plain zero-lost-slots test."""
    rig = toyrig()
    for n in NODES:
        rig.start(n)
    rig.wait(rig.full, 30.0, "all four nodes synchronised with full membership")
    rig.broker_priority()
    rig.spy()
    dogs = watchdogs(11.0)
    time.sleep(0.3)
    before = {n: rig.metrics(n) for n in NODES}
    t_a = time.time()
    time.sleep(10.0)
    t_b = time.time()
    after = {n: rig.metrics(n) for n in NODES}
    frames = list(rig.frames)
    stalls, per_cpu = dogs.stalls()
    refs, outside, inside = analyse(rig, frames)
    cycle = rig.sched.cycle_s
    lost = {n: after[n]["lost_slots"] - before[n]["lost_slots"] for n in NODES}
    lost_at = [(x["t"], n, x["window"], x["late_us"]) for n in NODES for x in after[n]["lost_recent"]
               if t_a - 0.1 <= x["t"] <= t_b + 0.1]
    # (the metrics keep the last 32 lost slots of each node: enough to place every one)
    assert all(lost[n] <= 32 for n in NODES), lost

    def explained(t: float) -> bool:
        return any(a - cycle <= t <= b + AFTER_CYCLES * cycle for a, b in stalls)

    window = [r for r in refs if t_a <= r[0] <= t_b]
    odd_refs = [(round(r[0], 4), r[1], bin(r[2])) for r in window if r[1] != 1 or r[2] & 0b11110 != 0b11110]
    anomalies = ([("lost", round(t, 4), n, w, late) for t, n, w, late in lost_at]
                 + [("outside", round(t, 4), name, rel) for name, rel, t in outside if t_a <= t <= t_b]
                 + [("ref", t, mid, mem) for t, mid, mem in odd_refs])
    unexplained = [x for x in anomalies if not explained(x[1])]
    covered = sum(min(b + AFTER_CYCLES * cycle, t_b) - max(a - cycle, t_a) for a, b in stalls
                  if b + AFTER_CYCLES * cycle > t_a and a - cycle < t_b)
    print("lost slots", lost, "frames outside", len(outside), "REFs", len(window), "odd REFs", len(odd_refs),
          "machine stalls >= 1 ms", len(stalls), per_cpu, "anomalies", len(anomalies), "unexplained", unexplained)
    assert sum(lost.values()) == len([x for x in anomalies if x[0] == "lost"]), (lost, lost_at)
    small = dogs.all_stalls()

    def nearest(t: float) -> str:
        d = min(small, key=lambda ab: abs(ab[0] - t), default=None)
        return "none" if d is None else f"{(d[0] - t) * 1e3:+.1f} ms, {(d[1] - d[0]) * 1e3:.1f} ms long"

    assert unexplained == [], (f"{len(unexplained)} departures from the schedule outside any machine stall: "
                               f"{[(x, nearest(x[1])) for x in unexplained[:10]]}; lost {lost}, stalls {per_cpu}")
    # the allowance must not swallow the test: the stalls (with their margins) cover little of it
    assert covered <= 0.2 * (t_b - t_a), f"the machine stalled through {covered:.1f} s of {t_b - t_a:.1f} s: {per_cpu}"
    # 10 s: ~1000 REFs, 3 frames per cycle plus T4_DATA every other cycle
    assert 950 <= len(window) <= 1050 and inside >= 3.3 * len(refs)
    for n in NODES:
        m = after[n]
        assert m["guardian_refusals"] == 0 and m["rx"]["crc"] == 0 and m["master"] == "m1"
        assert m["slot_offset_us"]["n"] > 0 and m["ref_jitter_us"]["n"] > 900
        print(n, "slot offset us", m["slot_offset_us"], "REF jitter us", m["ref_jitter_us"],
              "bus offset us", m["bus_offset_us"], "tet us", m["tet_us"])


def test_killing_the_master_process_hands_over_within_two_cycles(toyrig):
    rig = toyrig(node_args={"n4": "rogue = true"})
    for n in NODES:
        rig.start(n)
    rig.wait(rig.full, 30.0, "all four nodes synchronised with full membership")
    rig.broker_priority()
    rig.spy()
    time.sleep(1.0)
    t_kill = time.time()
    rig.procs["m1"].send_signal(signal.SIGKILL)
    rig.procs["m1"].wait(5)
    rest = ("m2", "n3", "n4")

    def taken_over():
        ms = [rig.metrics(n) for n in rest]
        return all(m and m["master"] == "m2" and m["membership"].get("m1") is False and m["t"] > t_kill + 0.1
                   for m in ms)

    rig.wait(taken_over, 10.0, "m2 as master with m1 out of the membership")
    time.sleep(0.3)
    frames = list(rig.frames)
    refs, outside, _ = analyse(rig, frames)
    last_m1 = max(r[0] for r in refs if r[1] == 1)
    first_m2 = min(r for r in refs if r[1] == 2 and r[0] > last_m1)
    cycle = rig.sched.cycle_s
    assert first_m2[0] - last_m1 <= 2 * cycle, (first_m2[0] - last_m1)
    assert first_m2[3] == 1  # GAP
    later = [r for r in refs if r[0] > first_m2[0] + 2.5 * cycle]
    assert later and all(r[1] == 2 for r in later)
    assert all(not r[2] & 0b10 for r in later)  # m1 out of the membership
    # the others in: each one's bit in most of the later vectors (a slot lost to the shared
    # machine drops a bit for one cycle; how many are lost is the schedule benchmark's to measure)
    heard = {n: sum(bool(r[2] >> (i + 2) & 1) for r in later) for i, n in enumerate(rest)}
    assert all(h >= 0.75 * len(later) for h in heard.values()), f"in {len(later)} REFs after the takeover: {heard}"
    assert any(r[2] & 0b11100 == 0b11100 for r in later)
    # n4's rogue T3_DATA (VALUE 1, ECHO 0) never reached the bus: its guardian refused it
    db = cantools.database.load_file(str(rig.cfg.bus["tt"].dbc_path))
    t3 = [db.decode_message(m.arbitration_id, m.data) for m in frames if m.arbitration_id == 0x102]
    assert t3 and not any(x["VALUE"] == 1 and x["ECHO"] == 0 for x in t3)
    m2 = rig.metrics("m2")
    assert m2["time_master"] is True and m2["counts"]["takeovers"] >= 1
    assert rig.metrics("n4")["guardian_refusals"] > 100
