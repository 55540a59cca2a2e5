"""A rig dies with its owner: ``rig up --owner PID`` and the test suite's ``$RIG_OWNER``.

The toy rig (``toy_nodes.py``) is brought up with ``--only quiet`` (a supervisor, two brokers and
a node off the schedule: up as soon as its processes run, however loaded the machine) with an
owner; the owner is killed, by SIGTERM and by SIGKILL, and 5 s later no process and no socket of
the rig is left. The same for a pytest process that brought a rig up through the suite's own
fixture (tests/conftest.py sets ``$RIG_OWNER``) and is killed in the middle of its test, as a CI
timeout kills it. A plain ``rig up`` (no owner) stays a daemon.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from datetime import datetime
from pathlib import Path

import pytest

from procscan import procs_of
from toy_nodes import write_toy_config

pytestmark = [pytest.mark.integration, pytest.mark.timeout(480)]

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
#: What the issue asks: nothing of the rig is left this long after its owner died.
GONE_WITHIN_S = 5.0
#: A sanity bound for the supervisor's own exit once it has stopped the rig.
EXIT_WITHIN_S = 30.0


def env(**extra: str) -> dict[str, str]:
    e = dict(os.environ, **extra)
    e["PYTHONPATH"] = os.pathsep.join([str(HERE), e.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return e


def rig(*args: str, environ: dict[str, str] | None = None, timeout: float = 300.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rig.cli.main", *args], capture_output=True, text=True,
                          env=environ or env(), timeout=timeout)


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace").strip()[:160]
    except OSError:
        return "(gone)"


def left_of(run_root: Path) -> tuple[list[str], list[str]]:
    """The processes (pid and command line) and sockets of the rigs under ``run_root``."""
    return [f"{p}: {_cmdline(p)}" for p in procs_of(run_root)], sorted(str(p) for p in run_root.rglob("*.sock"))


def wait_gone(run_root: Path, t_kill: float, within_s: float) -> tuple[list[str], list[str]]:
    """Wait until nothing of the rigs under ``run_root`` is left, at most ``within_s`` after
    ``t_kill``; what is left then."""
    while True:
        left = left_of(run_root)
        if left == ([], []) or time.monotonic() - t_kill > within_s:
            return left
        time.sleep(0.1)


def assert_rig_gone(run_root: Path, t_kill: float, t_kill_wall: float, what: str) -> None:
    """What the issue asks: GONE_WITHIN_S after ``what``, no node, no broker and no socket of the
    rigs under ``run_root`` is left, and their supervisors have stopped them (``rig NAME down``
    in their logs). The supervisor's own exit after that line is held to a sanity bound only:
    on a machine that other work loads with real-time processes, a normal process can wait
    seconds for a CPU."""
    procs, socks = wait_gone(run_root, t_kill, GONE_WITHIN_S)
    assert socks == [] and all(" -m rig.supervisor " in p for p in procs), \
        f"left {GONE_WITHIN_S:g} s after {what}: {procs}, {socks}"
    logs = list(run_root.glob("*/logs/supervisor.log"))
    assert logs, "no supervisor log"
    for log in logs:
        down = [ln for ln in log.read_text().splitlines() if re.search(r" INFO rig \S+ down$", ln)]
        assert down, f"{log}: the rig was not stopped: {log.read_text()[-1500:]}"
        t_down = datetime.strptime(down[-1][:23], "%Y-%m-%d %H:%M:%S,%f").timestamp()
        assert t_down - t_kill_wall <= GONE_WITHIN_S, f"{log}: down {t_down - t_kill_wall:.1f} s after {what}"
    assert wait_gone(run_root, t_kill, EXIT_WITHIN_S) == ([], []), f"left {EXIT_WITHIN_S:g} s after {what}"


def cleanup(run_root: Path) -> None:
    """Whatever a failed test left: killed, so that it cannot disturb the next one."""
    for pid in procs_of(run_root):
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass


def owner_process() -> subprocess.Popen:
    """A process to own a rig: it waits until its stdin closes or it is killed."""
    return subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE,
                            start_new_session=True)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_a_rig_stops_when_its_owner_dies(tmp_path, no_leaks, sig):
    cfg = write_toy_config(tmp_path / "toy.toml", up_timeout_s=150.0)
    owner = owner_process()
    try:
        r = rig("up", "--config", str(cfg), "--only", "quiet", "--owner", str(owner.pid))
        assert r.returncode == 0, r.stdout + r.stderr
        st = json.loads(rig("status", "--json").stdout)
        assert st["phase"] == "up" and len(procs_of(no_leaks)) >= 4  # supervisor, 2 brokers, the node
        state = json.loads((Path(st["run_dir"]) / "supervisor.json").read_text())
        assert state["owner"] == owner.pid
        owner.send_signal(sig)
        t_kill, t_kill_wall = time.monotonic(), time.time()
        owner.wait(10)
        assert_rig_gone(no_leaks, t_kill, t_kill_wall, f"the owner's {sig.name}")
        log = (Path(st["run_dir"]) / "logs" / "supervisor.log").read_text()
        assert f"stopping rig {st['rig']} (owner pid {owner.pid} exited)" in log
        assert rig("status").returncode == 2
    finally:
        if owner.poll() is None:
            owner.kill()
        owner.wait(10)
        owner.stdin.close()
        cleanup(no_leaks)


def test_a_plain_rig_up_stays_a_daemon(tmp_path, no_leaks):
    cfg = write_toy_config(tmp_path / "toy.toml", up_timeout_s=150.0)
    plain = {k: v for k, v in env().items() if k != "RIG_OWNER"}
    try:
        r = rig("up", "--config", str(cfg), "--only", "quiet", environ=plain)
        assert r.returncode == 0, r.stdout + r.stderr
        time.sleep(2.0)  # the process that brought it up is long gone
        st = json.loads(rig("status", "--json", environ=plain).stdout)
        assert st["phase"] == "up"
        assert json.loads((Path(st["run_dir"]) / "supervisor.json").read_text())["owner"] is None
    finally:
        d = rig("down", environ=plain)
        cleanup(no_leaks)
    assert d.returncode == 0, d.stderr


def test_an_owner_that_is_not_running_is_refused(tmp_path):
    cfg = write_toy_config(tmp_path / "toy.toml", up_timeout_s=150.0)
    gone = owner_process()
    gone.kill()
    gone.wait(10)
    gone.stdin.close()
    r = rig("up", "--config", str(cfg), "--owner", str(gone.pid))
    assert (r.returncode, r.stderr) == (2, f"error: rig up --owner: no process {gone.pid} is running\n")
    r = rig("up", "--config", str(cfg), "--owner", "me")
    assert r.returncode == 2 and r.stderr.startswith("error: rig up --owner: expected a process id")


# --------------------------------------------------------------------------- a killed test run
INNER_TEST = textwrap.dedent('''
    """Brings the toy rig up as the suite's fixtures do (`rig up` with the conftest's environment)
    and holds it until the test process is killed."""
    import os
    import subprocess
    import sys
    import time
    from pathlib import Path

    from toy_nodes import write_toy_config


    def test_holds_a_rig(tmp_path):
        cfg = write_toy_config(tmp_path / "toy.toml", up_timeout_s=150.0)
        r = subprocess.run([sys.executable, "-m", "rig.cli.main", "up", "--config", str(cfg), "--only", "quiet"],
                           capture_output=True, text=True)
        assert r.returncode == 0, r.stdout + r.stderr
        Path(os.environ["HOLD_FILE"]).write_text(os.environ["RIG_RUN_ROOT"])
        time.sleep(600)
''')


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_a_killed_pytest_leaves_no_rig_behind(tmp_path, sig):
    """pytest (with tests/conftest.py) is killed in the middle of a test that has a rig up."""
    inner = tmp_path / "inner"
    inner.mkdir()
    (inner / "test_hold.py").write_text(INNER_TEST)
    hold = tmp_path / "hold"
    environ = env(HOLD_FILE=str(hold))
    # tests/ first: `-p conftest` loads the suite's conftest.py (no_leaks, $RIG_OWNER) as a plugin
    environ["PYTHONPATH"] = os.pathsep.join([str(ROOT / "tests"), environ["PYTHONPATH"]])
    environ.pop("RIG_OWNER", None)
    # a short base directory: the inner rig's socket paths must fit a Unix socket's 107 bytes
    basetemp = Path(tempfile.mkdtemp(prefix="rigpt"))
    p = subprocess.Popen([sys.executable, "-m", "pytest", "-q", "-p", "conftest", "-p", "no:cacheprovider",
                          "--rootdir", str(inner), "--basetemp", str(basetemp / "t"), str(inner)],
                         cwd=inner, env=environ, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    run_root = None
    try:
        deadline = time.monotonic() + 300
        while not hold.exists():
            assert p.poll() is None, p.stdout.read()
            assert time.monotonic() < deadline, "the inner test did not bring its rig up"
            time.sleep(0.1)
        time.sleep(0.1)
        run_root = Path(hold.read_text())
        assert len(procs_of(run_root)) >= 4, "the inner test's rig is up"
        p.send_signal(sig)
        t_kill, t_kill_wall = time.monotonic(), time.time()
        p.wait(30)
        assert_rig_gone(run_root, t_kill, t_kill_wall, f"pytest's {sig.name}")
    finally:
        if p.poll() is None:
            p.kill()
        p.wait(30)
        p.stdout.close()
        if run_root is not None:
            cleanup(run_root)
        shutil.rmtree(basetemp, ignore_errors=True)
