"""``rig trace`` on a running toy rig (``toy_nodes.write_toy_config``: core, daq1, quiet on the
embedded bus), with slots lost on purpose for two known causes, in one 3 s recording.

A helper process outside the rig (comm ``hog-burn``), pinned to CPU 1 at SCHED_FIFO 50 (above
the toy nodes, which run SCHED_OTHER), works in rounds of 203.7 ms while ``rig trace`` records
(while the run directory holds its ``tracing`` file). For the first 100 ms of a round it spins
on CPU 1, where daq1 is pinned too, in spins of 1.5 ms 0.8 ms apart: a Tx enable window of daq1
(800 us) that falls inside a spin is lost to it (``other``, named ``hog-burn``), while the gaps
let daq1 take its REFs and serve the missed trigger in the same cycle, so that its runtime marks
the slot lost (a trigger still pending when the next cycle opens is counted lost but not marked:
``rig.runtime.tx.TxPlan.open_cycle``; the trace notes the difference). The spins' period (2.3
ms) is no divisor of the 10 ms cycle, so their phase against the cycle moves on. Then, 110,
132.5, 155 and 177.5 ms into the round (four phases of the cycle), it stops daq1 (SIGSTOP) for
4 ms and continues it: a Tx enable window inside a stop is lost while the node did not ask for
a CPU (``self``). The hog writes each interval on CLOCK_MONOTONIC, the trace's clock. Needs
root and tracefs; skipped with the reason otherwise."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from rig.rundir import RunDir
from toy_nodes import write_toy_config

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

HERE = Path(__file__).resolve().parent
HOG_CPU = 1

HOG = r"""
import ctypes, os, signal, sys, time
libc = ctypes.CDLL(None)
libc.prctl(15, b"hog-burn", 0, 0, 0)            # PR_SET_NAME: the comm the trace shows
libc.prctl(1, signal.SIGKILL, 0, 0, 0)          # PR_SET_PDEATHSIG: never outlive the test
victim, cpu, out, tracing = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
os.sched_setaffinity(0, {cpu})
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
signal.signal(signal.SIGTERM, lambda *_: (os.kill(victim, signal.SIGCONT), sys.exit(0)))
print("ready", flush=True)
end = time.monotonic() + 60.0
while not os.path.exists(tracing) and time.monotonic() < end:  # rig trace records from now on
    time.sleep(0.005)
with open(out, "w", buffering=1) as f:
    t = time.monotonic()
    while os.path.exists(tracing) and time.monotonic() < end:
        while time.monotonic() < t + 0.100:  # spins of 1.5 ms, 0.8 ms apart, for 100 ms
            a = time.monotonic()
            while time.monotonic() - a < 0.0015:
                pass
            f.write(f"burn {a:.6f} {time.monotonic():.6f}\n")
            time.sleep(0.0008)
        for k in range(4):  # four phases 2.5 ms apart: one of them holds daq1's Tx trigger
            time.sleep(max(0.0, t + 0.110 + 0.0225 * k - time.monotonic()))
            a = time.monotonic()
            os.kill(victim, signal.SIGSTOP)
            time.sleep(0.004)
            b = time.monotonic()
            os.kill(victim, signal.SIGCONT)
            f.write(f"stop {a:.6f} {b:.6f}\n")
        t += 0.2037
        time.sleep(max(0.0, t - time.monotonic()))
"""


def _env(**extra: str) -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join([str(HERE), e.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    e.update(extra)
    return e


def rig(*args: str, timeout: float = 150.0, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rig.cli.main", *args], capture_output=True, text=True,
                          env=_env(**env), timeout=timeout)


def _tracefs_or_skip() -> None:
    if os.geteuid() != 0:
        pytest.skip("rig trace needs root (tracefs, SCHED_FIFO 99 probes)")
    if (os.cpu_count() or 1) < 2:
        pytest.skip("needs two CPUs (daq1 and the hog on one, the rest of the rig on the other)")
    from rig.trace.tracefs import TraceError, tracefs_root

    try:
        tracefs_root()
    except TraceError as exc:
        pytest.skip(f"no tracefs: {exc}")


@pytest.fixture
def toy_up(tmp_path):
    _tracefs_or_skip()
    cfg = write_toy_config(tmp_path / "toy.toml")
    r = rig("up", "--config", str(cfg))
    assert r.returncode == 0, f"rig up failed: {r.stdout}{r.stderr}"
    try:
        yield cfg
    finally:
        r = rig("down")
        assert r.returncode == 0, r.stderr


def _intervals(path: Path) -> dict[str, list[tuple[float, float]]]:
    out: dict[str, list[tuple[float, float]]] = {"burn": [], "stop": []}
    for line in path.read_text().splitlines():
        kind, a, b = line.split()
        out[kind].append((float(a), float(b)))
    return out


def _inside(a: float, b: float, spans: list[tuple[float, float]], margin: float) -> bool:
    return any(s + margin <= a and b <= e for s, e in spans)


def _check_tracks(doc: dict, status: dict) -> None:
    meta = [e for e in doc["traceEvents"] if e["ph"] == "M"]
    procs = {e["pid"]: e["args"]["name"] for e in meta if e["name"] == "process_name"}
    threads = {(e["pid"], e.get("tid")): e["args"]["name"] for e in meta if e["name"] == "thread_name"}
    for name, row in {**status["nodes"], **status["brokers"]}.items():
        assert procs.get(row["pid"]) == name, (name, row["pid"], procs)
    for name, row in status["nodes"].items():
        assert threads.get((row["pid"], 1)) == "steps" and threads.get((row["pid"], 2)) == "slots", name
    assert procs.get(status["supervisor_pid"]) == "supervisor"
    cpus = {t for (p, t), n in threads.items() if n.startswith("cpu") and procs.get(p) == "CPUs"}
    assert cpus == set(range(len(doc["otherData"]["cpus"])))
    ran = {e["name"] for e in doc["traceEvents"] if e["ph"] == "X" and procs.get(e["pid"]) == "CPUs"}
    assert {"daq1", "core", "bus-dcs", "hog-burn"} <= ran, sorted(ran)[:40]


def test_rig_trace_explains_slots_lost_to_a_process_outside_the_rig_and_to_the_node_itself(toy_up, tmp_path):
    st = json.loads(rig("status", "--json").stdout)
    daq1 = st["nodes"]["daq1"]["pid"]
    os.sched_setaffinity(daq1, {HOG_CPU})
    spans = tmp_path / "hog.txt"
    tracing = RunDir.find().path / "tracing"
    hog = subprocess.Popen([sys.executable, "-c", HOG, str(daq1), str(HOG_CPU), str(spans), str(tracing)],
                           stdout=subprocess.PIPE)
    try:
        assert hog.stdout.readline().strip() == b"ready"
        out = tmp_path / "x.json"
        r = rig("trace", "--seconds", "3", "--explain", "--json", "-o", str(out), timeout=120)
    finally:
        hog.send_signal(signal.SIGTERM)
        hog.wait(10)
        os.kill(daq1, signal.SIGCONT)
    assert r.returncode == 0, r.stderr
    ex = json.loads(r.stdout)
    doc = json.loads(out.read_text())
    assert ex["seconds"] >= 2.9 and "lost" in ex["summary"] and "by_cause" in ex["summary"]
    from rig.trace.tracefs import cpus_online

    assert set(ex["steal_ms"]) == {f"cpu{c}" for c in cpus_online()} and min(ex["steal_ms"].values()) >= 0, ex["steal_ms"]
    _check_tracks(doc, json.loads(rig("status", "--json").stdout))

    t0 = doc["otherData"]["t0_s"]
    iv = _intervals(spans)
    burnt, stopped = [], []
    for f in ex["lost_slots"]:
        if f["node"] != "daq1":
            continue
        a = t0 + f["t"]
        b = a + f["enable_us"] / 1e6
        if _inside(a, b, iv["burn"], 0.0002):
            # a node that slept through the spin did not want the CPU then (it waited for a
            # frame, say): only one that waited for a CPU was held up by the hog
            if f["node_state_us"].get("waiting", 0) >= 0.9 * f["enable_us"]:
                burnt.append(f)
        elif _inside(a, b, iv["stop"], 0.001):
            stopped.append(f)
    assert len(burnt) >= 5, (len(iv["burn"]), ex["summary"])
    assert len(stopped) >= 3, (len(iv["stop"]), ex["summary"])
    # a window in which the machine itself took the CPU away (a probe at SCHED_FIFO 99 on it woke
    # late: no guest task, the hog included, could have held it up) is the host's, with that
    # evidence in its blame; one in four at most, and every other one is the hog's
    hosted = [f for f in burnt if f["cause"] == "host"]
    for f in hosted:
        assert f["culprit"] == "host" and f["blame_us"].get("host:host", 0) > 0, f
    assert len(hosted) <= len(burnt) // 4, [(f["t"], f["blame_us"]) for f in hosted]
    burnt = [f for f in burnt if f["cause"] != "host"]

    def held(f, name):
        return sum(o["us"] for o in f["occupants"] if o["cpu"] == HOG_CPU and o["name"] == name)

    # a rig process above the hog (the dcs broker, say) may have held CPU 1 longer than the hog in
    # a window that fell in a burn: that window is that process's, as its occupants show; one in
    # four at most, and every other one is the hog's
    above = [f for f in burnt if (f["cause"], f["culprit"]) != ("other", "hog-burn")]
    for f in above:
        assert f["cause"] == "rig" and held(f, f["culprit"]) > held(f, "hog-burn"), f
    assert len(above) <= len(burnt) // 4, [(f["t"], f["blame_us"]) for f in above]
    for f in burnt:
        if f not in above:
            assert held(f, "hog-burn") >= 0.5 * f["enable_us"], f
    for f in stopped:
        assert (f["cause"], f["culprit"]) == ("self", "daq1"), f
        assert f["node_state_us"].get("stopped", 0) >= 0.9 * f["enable_us"], f

    # no tracefs instance and no tracing file left behind (a probe left running fails no_leaks)
    inst = Path("/sys/kernel/tracing/instances")
    assert not [d.name for d in inst.iterdir() if d.name.startswith(f"rig-{os.environ['RIG_NAME']}-")]
    assert not tracing.exists()

    # and without tracefs: one error line, exit 2, although the rig is up
    r = rig("trace", "--seconds", "1", RIG_TRACEFS="/nonexistent")
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("error: ") and "tracefs" in r.stderr, r.stderr
