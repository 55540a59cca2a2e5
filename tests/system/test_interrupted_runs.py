"""``rig run`` and ``rig demo`` leave the machine as they found it, even when Ctrl-C stops them.

Each is started in a session of its own, and Ctrl-C (SIGINT to its process group, as a
terminal sends it) comes at one of several moments: while the lockstep twin runs (demo), while
its rig comes up, while the rig runs the scenario, and while the rig goes down (run). The command
then exits with 130 ("interrupted"), and within 10 s no process and no socket of its rigs is left
and the run root it used is as empty as it was before.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from _rig import ROOT
from procscan import procs_of

pytestmark = [pytest.mark.system, pytest.mark.timeout(400)]

#: What "as it found it" allows: the rigs' processes and files gone this long after the command exited.
GONE_WITHIN_S = 10.0

SCENARIO = textwrap.dedent("""
    [scenario]
    name = "short-step"
    description = "pi_t +1.85 % at 1 s, 3 s in all: long enough to be interrupted"
    duration_s = 3.0
    seed = 1

    [[actions]]
    at_s = 1.0
    setpoint = { nh_pct = 0.0, pi_t_pct = 1.85 }

    [[checks]]
    name = "n_h within 5 % of design"
    kind = "band"
    signal = "nh"
    lo = -5.0
    hi = 5.0
""")


def states(run_root: Path) -> list[dict]:
    out = []
    for p in run_root.glob("*/supervisor.json"):
        try:
            out.append(json.loads(p.read_text()))
        except (OSError, ValueError):
            pass
    return out


def supervisor_logs(run_root: Path) -> str:
    text = ""
    for p in run_root.glob("*/logs/supervisor.log"):
        try:
            text += p.read_text()
        except OSError:
            pass
    return text


#: moment -> what is seen when Ctrl-C comes (``seen(run_root, out_dir)``)
MOMENTS = {
    # the lockstep twin's recording has begun, no rig yet (rig demo runs lockstep first)
    "lockstep": lambda root, out: bool(list(out.glob("*/lockstep-*"))) and not list(root.glob("*/supervisor.json")),
    "rig-up": lambda root, out: any(s.get("phase") == "starting" for s in states(root)),
    "running": lambda root, out: any(s.get("phase") == "up" for s in states(root)),
    "rig-down": lambda root, out: "stopping rig" in supervisor_logs(root),
}


def interrupt(argv: list[str], run_root: Path, moment: str, timeout_s: float = 240.0,
              sig: int = signal.SIGINT, out_dir: Path | None = None) -> tuple[int, str]:
    """Run ``argv``; Ctrl-C (or ``sig``) to its process group at ``moment``; its exit code and output."""
    env = dict(os.environ)
    env.pop("RIG_OWNER", None)  # the command owns its rigs itself
    p = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         start_new_session=True)
    try:
        t0 = time.monotonic()
        seen = MOMENTS[moment]
        while not seen(run_root, out_dir or run_root):
            assert p.poll() is None, f"ended before the moment {moment!r}: {p.communicate()[0][-2000:]}"
            assert time.monotonic() - t0 < timeout_s, f"moment {moment!r} not reached in {timeout_s:g} s"
            time.sleep(0.05)
        os.killpg(p.pid, sig)
        out, _ = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.communicate()
    return p.returncode, out


def assert_as_found(run_root: Path, out: str) -> None:
    deadline = time.monotonic() + GONE_WITHIN_S
    while True:
        left = (procs_of(run_root), sorted(str(p.relative_to(run_root)) for p in run_root.rglob("*")))
        if left == ([], []) or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    for pid in left[0]:  # a failed test must not leave them running
        os.kill(pid, signal.SIGKILL)
    assert left == ([], []), f"left behind (processes, files): {left}; output: {out[-1500:]}"


def assert_no_rig_within(run_root: Path, t_kill: float, within_s: float, what: str) -> None:
    """No process and no socket under ``run_root`` ``within_s`` after ``t_kill`` (the run
    directory's logs may stay: a killed command cleans up nothing itself)."""
    while (procs_of(run_root) or list(run_root.rglob("*.sock"))) and time.monotonic() - t_kill < within_s:
        time.sleep(0.1)
    left = procs_of(run_root), sorted(str(p) for p in run_root.rglob("*.sock"))
    for pid in left[0]:
        os.kill(pid, signal.SIGKILL)
    assert left == ([], []), f"left {within_s:g} s after {what}: {left}"


@pytest.mark.parametrize("moment", ["rig-up", "running", "rig-down"])
def test_rig_run_interrupted_leaves_nothing(tmp_path, no_leaks, moment):
    sc = tmp_path / "short.toml"
    sc.write_text(SCENARIO)
    rc, out = interrupt([sys.executable, "-m", "rig.cli.main", "run", str(sc), "--bus", "rigbus"], no_leaks, moment)
    assert rc == 130 and out.rstrip().endswith("interrupted"), out[-2000:]
    assert_as_found(no_leaks, out)


@pytest.mark.parametrize("moment", ["lockstep", "rig-up", "running"])
def test_rig_demo_interrupted_leaves_nothing(tmp_path, no_leaks, moment):
    rc, out = interrupt([sys.executable, "-m", "rig.cli.main", "demo", "--bus", "rigbus", "-o", str(tmp_path / "demo")],
                        no_leaks, moment, out_dir=tmp_path / "demo")
    assert rc == 130 and out.rstrip().endswith("interrupted"), out[-2000:]
    assert_as_found(no_leaks, out)


def test_rig_run_ended_by_sigterm_leaves_nothing(tmp_path, no_leaks):
    """SIGTERM (a CI timeout, `kill`) ends it as Ctrl-C does."""
    sc = tmp_path / "short.toml"
    sc.write_text(SCENARIO)
    rc, out = interrupt([sys.executable, "-m", "rig.cli.main", "run", str(sc), "--bus", "rigbus"], no_leaks, "running",
                        sig=signal.SIGTERM)
    assert rc == 130 and out.rstrip().endswith("interrupted"), out[-2000:]
    assert_as_found(no_leaks, out)


def test_rig_run_killed_leaves_no_rig_running(tmp_path, no_leaks):
    """SIGKILL gives it no time to clean up: its rig stops by itself (it dies with its owner);
    only the run directory's logs are left."""
    sc = tmp_path / "short.toml"
    sc.write_text(SCENARIO)
    rc, out = interrupt([sys.executable, "-m", "rig.cli.main", "run", str(sc), "--bus", "rigbus"], no_leaks, "running",
                        sig=signal.SIGKILL)
    t_kill = time.monotonic()
    assert rc == -signal.SIGKILL
    assert_no_rig_within(no_leaks, t_kill, 5.0, "the SIGKILL")


BENCH = textwrap.dedent("""
    from rig import bench
    plan = bench.Plan(measure_s=60.0, settle_s=1.0, hold_s=2.0, hold_settle_s=1.0, lockstep_sim_s=0.3,
                      broker=False, cycles_ms=(10,))
    bench.run(plan=plan, progress=bench.Progress(quiet=True))
""")


def test_a_bench_killed_by_sigterm_leaves_no_rig_running(no_leaks):
    """What was seen once: SIGTERM to a running bench left its rig (supervisor, nodes, brokers)
    running. The bench's rig dies with the bench."""
    rc, out = interrupt([sys.executable, "-c", BENCH], no_leaks, "running", sig=signal.SIGTERM)
    t_kill = time.monotonic()
    assert rc == -signal.SIGTERM, out[-2000:]
    assert_no_rig_within(no_leaks, t_kill, 5.0, "the SIGTERM")
