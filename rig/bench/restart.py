"""``rig bench restart``: how long a node is off the bus after it dies, restarted cold and taken
over by its warm standby (:mod:`rig.standby`), measured in the same run.

The rig is brought up twice from the configuration: once with every restartable node's
``standby`` off (each restart is a fresh process) and once with it on. In each, ``--kills``
SIGKILLs go to the nodes in turn; each is timed from the kill to the node's first frame on the
bus again (not counting the frames the dead process had handed to the bus before the kill:
:func:`dead_frames_s`): a scheduled node's first frame in its own window of the scheduled bus (its slot),
any other node's first frame of a message the DBC files name it the sender of. The frames are
read by a listener on every bus (bus timestamps, the clock the kill is stamped with). A kill of
the time master also times the REF gap: the longest pause between two REFs on the bus around
it, in basic cycles (the backup master's takeover). Each kill also times the dying process's own
exit (SIGKILL until its pidfd is readable: its threads gone, its memory freed), which comes
before anything can take its place.

Where each restart's time went comes from the log lines of the supervisor and the node (their
timestamps, to the millisecond, on the clock the kill is stamped with): the death seen by the
supervisor (the dead process's teardown, then the supervisor's wake-up), the restart (a fresh
process started, or the standby told and taking over), the node's ``running`` line (its buses
open), and the first frame (the integration REF, then its slot).

Before each kill the benchmark waits until the node sends again and, with standbys, until its
standby is ready, so every kill finds the rig whole.
"""

from __future__ import annotations

import datetime
import os
import re
import select
import signal
import tempfile
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from collections.abc import Sequence

from rig.bench.figures import pct, ratio
from rig.bench.configs import bench_run_root, raw_with_paths, write_config
from rig.bench.progress import Progress
from rig.bench.session import RigSession
from rig.errors import UsageError


# --------------------------------------------------------------------------- what to listen for
def dead_frames_s(cfg: Any, sched: Any) -> dict[str, float]:
    """node -> how long after a SIGKILL a frame the node handed to its bus before it died can
    still appear on the bus: a scheduled node's frames go out within their window (the widest of
    its windows), any other node's within one of its step periods (a frame waiting behind the
    others of its batch). A frame stamped within that of the kill is not the new process's: it
    would time a restart at 0 ms. ``sched``: ``cfg``'s schedule (None without one)."""
    out = {n: 1.0 / nc.rate_hz for n, nc in cfg.nodes.items()}
    if sched is not None:
        for n in out:
            widths = [w.width_s for w in sched.windows_of_node(n)]
            if widths:
                out[n] = max(widths)
    return out


def node_frames(cfg: Any) -> dict[str, set[tuple[str, int]]]:
    """node -> {(bus, frame id)} whose arrival says the node is back: a scheduled node's slot
    messages on the scheduled bus, any other node's messages by the DBC's senders."""
    from rig.dbc import load_dbc
    from rig.schedule import build_schedule

    sched = build_schedule(cfg)
    out: dict[str, set[tuple[str, int]]] = {n: set() for n in cfg.nodes}
    on_schedule = set()
    if sched is not None:
        for w in sched.windows:
            if w.kind == "exclusive" and w.owner in out:
                on_schedule.add(w.owner)
                out[w.owner].update((sched.bus, sl.frame_id) for sl in w.slots)
    for b, bc in cfg.bus.items():
        for m in load_dbc(bc.dbc_path).messages:
            for s in m.senders or ():
                if s in out and s not in on_schedule:
                    out[s].add((b, m.frame_id))
    return {n: ids for n, ids in out.items() if ids}


class Listener:
    """The timestamps of every frame on every bus of a running rig, by ``(bus, frame id)`` (the
    last 20,000 of each: 40 s of a 500 Hz message)."""

    def __init__(self, cfg: Any, rig: str):
        from rig.bus import open_bus

        self.frames: dict[tuple[str, int], deque[float]] = {}
        self._lock = threading.Lock()
        self._stop = False
        self._buses = {b: open_bus(b, cfg, rig=rig) for b in cfg.bus}
        self._threads = [threading.Thread(target=self._read, args=(b, bus), daemon=True)
                         for b, bus in self._buses.items()]
        for t in self._threads:
            t.start()

    def _read(self, b: str, bus: Any) -> None:
        while not self._stop:
            try:
                msg = bus.recv(0.1)
            except Exception:  # noqa: BLE001 - a bus going down at the end ends its reader
                return
            if msg is not None and not msg.is_error_frame:
                key = (b, msg.arbitration_id)
                with self._lock:
                    q = self.frames.get(key)
                    if q is None:
                        q = self.frames[key] = deque(maxlen=20_000)
                    q.append(msg.timestamp)

    def first_after(self, t: float, ids: set[tuple[str, int]]) -> float | None:
        """The first frame of ``ids`` stamped after ``t`` (None: none yet)."""
        with self._lock:
            hits = [next((x for x in self.frames.get(k, ()) if x > t), None) for k in ids]
        hits = [h for h in hits if h is not None]
        return min(hits) if hits else None

    def longest_gap(self, t0: float, t1: float, ident: tuple[str, int]) -> float:
        """The longest pause between two frames ``ident`` in [t0, t1]."""
        with self._lock:
            ts = [t for t in self.frames.get(ident, ()) if t0 <= t <= t1]
        return max((b - a for a, b in zip(ts, ts[1:])), default=0.0)

    def across(self, t: float, ident: tuple[str, int]) -> float | None:
        """The pause between the last frame ``ident`` stamped at or before ``t`` and the first one
        after it (None: not both seen)."""
        with self._lock:
            ts = list(self.frames.get(ident, ()))
        before = [x for x in ts if x <= t]
        after = next((x for x in ts if x > t), None)
        return after - before[-1] if before and after is not None else None

    def close(self) -> None:
        self._stop = True
        for t in self._threads:
            t.join(1.0)
        for bus in self._buses.values():
            bus.shutdown()


# --------------------------------------------------------------------------- where the time went
#: the phases of a restart, in order, as :func:`restart_phases` names them
PHASES = ("seen", "started", "running")
_STAMP = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) ")


def _stamp(line: str) -> float | None:
    m = _STAMP.match(line)
    if m is None:
        return None
    return datetime.datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()


def _lines(path: Path) -> list[str]:
    try:
        return path.read_text(errors="replace").splitlines()
    except OSError:
        return []


def _first(lines: Sequence[str], t: float, test) -> float | None:
    """The timestamp of the first of ``lines`` stamped at or after ``t`` that ``test`` accepts."""
    for line in lines:
        ts = _stamp(line)
        if ts is not None and ts >= t and test(line):
            return ts
    return None


def restart_phases(log_dir: Path, node: str, t_kill: float) -> dict[str, float] | None:
    """Seconds from ``t_kill`` (wall clock) to each phase of ``node``'s restart, from the logs in
    ``log_dir``: ``seen`` (the supervisor's line on the death), ``started`` (its line on the new
    process: a fresh start or the standby's takeover), ``running`` (the node's running line).
    None until all three are logged. The lines are stamped to the millisecond, so a phase can
    read up to 1 ms before the one it follows."""
    t0 = t_kill - 0.001  # (the kill's own millisecond)
    sup = _lines(log_dir / "supervisor.log")
    seen = _first(sup, t0, lambda ln: f" {node} killed by " in ln or f" {node} exited with code " in ln)
    if seen is None:
        return None
    started = _first(sup, seen - 0.001, lambda ln: f" started {node} pid " in ln)
    running = _first(_lines(log_dir / f"{node}.log"), seen - 0.001, lambda ln: f"{node}: running (" in ln)
    if started is None or running is None:
        return None
    return {"seen": seen - t_kill, "started": started - t_kill, "running": running - t_kill}


# --------------------------------------------------------------------------- one mode
@dataclass
class Mode:
    """The kills of one mode (``cold`` or ``standby``)."""

    name: str
    restart_ms: list[float] = field(default_factory=list)
    #: SIGKILL to the process's exit (its teardown: nothing can take its place before it)
    exit_ms: list[float] = field(default_factory=list)
    by_node: dict[str, list[float]] = field(default_factory=dict)
    ref_gap_cycles: list[float] = field(default_factory=list)
    #: a kill of the time master: its last REF before the kill to the first REF after it (the backup's)
    takeover_cycles: list[float] = field(default_factory=list)
    #: ms from the kill to each of :data:`PHASES` (from the logs), and to the first frame
    phases_ms: dict[str, list[float]] = field(default_factory=lambda: {k: [] for k in (*PHASES, "frame")})
    missed: list[str] = field(default_factory=list)
    #: the run directory, kept when a kill went wrong (its logs say why)
    run_dir: str | None = None


def variant(cfg: Any, standby: bool, directory: Path, kills: int = 0) -> Path:
    """The configuration of one mode; ``kills``: the crash-loop limit is raised to let that many
    kills of one node be restarted (the bench times restarts, not the supervisor's limit)."""
    raw = raw_with_paths(cfg)
    raw.setdefault("rig", {})["run_root"] = bench_run_root(cfg)
    sup = raw.setdefault("supervisor", {})
    sup["max_restarts"] = max(int(cfg.supervisor.max_restarts), kills + 1)
    for name, nc in raw.get("nodes", {}).items():
        nc["standby"] = bool(standby and cfg.nodes[name].restart)
    return write_config(raw, directory / f"restart-{'standby' if standby else 'cold'}.toml",
                        f"{Path(cfg.path).resolve()} with standby = {str(standby).lower()}")


def _pidfd(pid: int) -> int | None:
    """A pidfd of ``pid`` (Linux 5.3+), None where there is none."""
    try:
        return os.pidfd_open(pid)
    except (OSError, AttributeError):
        return None


def _exit_s(fd: int | None, t_kill: float, timeout_s: float = 5.0) -> float | None:
    """Seconds from ``t_kill`` until the process behind ``fd`` has exited (its pidfd readable:
    every thread gone, its memory freed); None without a pidfd or when it takes longer."""
    if fd is None:
        return None
    try:
        ready, _, _ = select.select([fd], [], [], timeout_s)
        return time.time() - t_kill if ready else None
    finally:
        os.close(fd)


def _wait(pred, timeout_s: float) -> Any:
    """Poll ``pred`` until it gives a true value, and return that value (False after ``timeout_s``)."""
    end = time.monotonic() + timeout_s
    while not (value := pred()):
        if time.monotonic() > end:
            return False
        time.sleep(0.05)
    return value


def _ready(sess: RigSession, node: str, standby: bool) -> bool:
    row = sess.status()["nodes"][node]
    if row.get("state") != "running" or not row.get("pid"):
        return False
    return not standby or bool((row.get("standby") or {}).get("ready"))


def run_mode(cfg: Any, config: Path, standby: bool, kills: int, nodes: Sequence[str], prog: Progress) -> Mode:
    ids = node_frames(cfg)
    from rig.schedule import build_schedule

    sched = build_schedule(cfg)
    hold = dead_frames_s(cfg, sched)
    ref_id = (sched.bus, sched.ref.frame_id) if sched is not None else None
    mode = Mode("standby" if standby else "cold")
    sess = RigSession(config, f"bench{os.getpid()}-{mode.name}")
    prog.start(f"{mode.name}: rig up")
    sess.up()
    listener = None
    try:
        listener = Listener(sess.cfg, sess.rig)
        prog.done(f"up in {sess.up_s} s")
        prog.start(f"{mode.name}: SIGKILL each node in turn")
        for i in range(kills):
            node = nodes[i % len(nodes)]
            if not _wait(lambda n=node: _ready(sess, n, standby), 90):
                mode.missed.append(f"{node}: not running{' with a ready standby' if standby else ''} within 90 s")
                prog.update(f"[{i + 1}/{kills}] {node}: {mode.missed[-1]}", force=True)
                continue
            if sched is not None and sched.masters and node == sched.masters[0]:
                # the primary master, restarted, takes the role back within a few cycles: kill it as
                # the master, so that each of its kills times the backup's takeover
                _wait(lambda n=node: sess.status().get("time_master") == n, 15)
            st = sess.status()
            pid, master = st["nodes"][node]["pid"], st.get("time_master")
            time.sleep(0.3)  # a few cycles of the whole rig before the kill
            fd = _pidfd(pid)
            t_kill = time.time()
            os.kill(pid, signal.SIGKILL)
            exit_s = _exit_s(fd, t_kill)
            if exit_s is not None:
                mode.exit_ms.append(exit_s * 1e3)
            end = time.monotonic() + 30.0
            back = None
            while back is None and time.monotonic() < end:
                time.sleep(0.02)
                back = listener.first_after(t_kill + hold[node], ids[node])
            if back is None:
                mode.missed.append(f"{node}: no frame in its slot within 30 s of the kill")
            else:
                ms = (back - t_kill) * 1e3
                mode.restart_ms.append(ms)
                mode.by_node.setdefault(node, []).append(ms)
                logs = sess.run_dir / "logs"
                # (a node's log lines pass through its writer process: its running line may lag)
                ph = _wait(lambda d=logs, n=node, t=t_kill: restart_phases(d, n, t), 2.0)
                if ph:
                    for k, v in ph.items():
                        mode.phases_ms[k].append(v * 1e3)
                    mode.phases_ms["frame"].append(ms)
                if node == master and ref_id is not None:
                    gap = listener.longest_gap(t_kill - 0.1, back + 0.2, ref_id)
                    mode.ref_gap_cycles.append(gap / sched.cycle_s)
                    took = listener.across(t_kill, ref_id)
                    if took is not None:
                        mode.takeover_cycles.append(took / sched.cycle_s)
            prog.update(f"[{i + 1}/{kills}] {node}: {'not back in 30 s' if back is None else f'{ms:.0f} ms'}", force=True)
        prog.done(f"{len(mode.restart_ms)} of {kills} back")
    finally:
        if listener is not None:
            listener.close()
        sess.down()
    if mode.missed:  # the logs say why
        mode.run_dir = str(sess.run_dir)
    else:
        sess.remove()
    return mode


# --------------------------------------------------------------------------- the benchmark
def run(kills: int = 20, config: str | None = None, quiet: bool = False,
        only: Sequence[str] = ()) -> dict[str, Any]:
    """Both modes' figures; ``only``: kill just these nodes (in turn), e.g. the time master 20 times
    for its backup's takeover."""
    from rig.config import load_config

    if kills < 1:
        raise UsageError(f"rig bench restart: --kills must be at least 1, got {kills}")
    cfg = load_config(config)
    nodes = [n for n, nc in cfg.nodes.items() if nc.restart and nc.autostart and n in node_frames(cfg)]
    if not nodes:
        raise UsageError(f"rig bench restart: {cfg.path}: no restartable node that sends anything")
    for n in only:
        if n not in nodes:
            raise UsageError(f"rig bench restart: --node {n}: not a restartable node that sends anything in "
                             f"{cfg.path} (expected one of {', '.join(nodes)})")
    if only:
        nodes = list(dict.fromkeys(only))
    prog = Progress(quiet=quiet, prefix="restart ")
    res: dict[str, Any] = {"config": str(Path(cfg.path).resolve()), "kills": kills, "nodes": nodes}
    with tempfile.TemporaryDirectory(prefix="rigbench-restart-") as d:
        for standby in (False, True):
            m = run_mode(cfg, variant(cfg, standby, Path(d), kills), standby, kills, nodes, prog)
            res[m.name] = {"restart_ms": pct(m.restart_ms), "exit_ms": pct(m.exit_ms),
                           "ref_gap_cycles": pct(m.ref_gap_cycles), "takeover_cycles": pct(m.takeover_cycles),
                           "by_node": {n: pct(v) for n, v in m.by_node.items()}, "missed": m.missed,
                           "run_dir_kept": m.run_dir,
                           "samples_ms": [round(x, 1) for x in m.restart_ms],
                           "takeovers_within_2_cycles": sum(1 for g in m.takeover_cycles if g <= 2.0),
                           "phases_ms": {k: pct(v) for k, v in m.phases_ms.items()}}
    c, s = res["cold"]["restart_ms"]["p50"], res["standby"]["restart_ms"]["p50"]
    res["ratio_p50_cold_to_standby"] = ratio(c, s, 1)
    return res


def report(res: dict[str, Any]) -> str:
    lines = [f"rig bench restart: {res['kills']} SIGKILLs per mode over {', '.join(res['nodes'])} "
             f"({res['config']}); kill to the node's first frame in its slot (or on its bus)", "",
             f"{'mode':10s} {'p50 ms':>8s} {'p99 ms':>8s} {'max ms':>8s} {'n':>4s}  {'REF gap (cycles) max':>20s}  missed"]
    for mode, goal in (("cold", 3000.0), ("standby", 50.0)):
        r = res[mode]["restart_ms"]
        g = res[mode]["ref_gap_cycles"]
        lines.append(f"{mode:10s} {r['p50'] or 0:8.1f} {r['p99'] or 0:8.1f} {r['max'] or 0:8.1f} {r['n']:4d}  "
                     f"{(g['max'] if g['n'] else float('nan')):20.2f}  {len(res[mode]['missed'])}"
                     f"   goal max <= {goal:g} ms: {'met' if r['max'] is not None and r['max'] <= goal and not res[mode]['missed'] else 'NOT met'}")
    lines.append(f"ratio p50 cold / standby: {res['ratio_p50_cold_to_standby']}")
    for mode in ("cold", "standby"):
        t = res[mode]["takeover_cycles"]
        if t["n"]:
            lines.append(f"{mode}: the backup master's takeover (the dead master's last REF to the next REF) within "
                         f"2 basic cycles in {res[mode]['takeovers_within_2_cycles']} of {t['n']} (max {t['max']:.2f} "
                         f"cycles; the REF gap column also spans the restarted master's return)")
    for mode in ("cold", "standby"):
        ph = res[mode].get("phases_ms") or {}
        if (ph.get("frame") or {}).get("n"):
            def pm(k: str, ph: dict[str, Any] = ph) -> str:
                return f"{ph[k]['p50']:.1f} / {ph[k]['max']:.1f}"
            how = "a fresh process started" if mode == "cold" else "its standby told to take over"
            lines.append(f"{mode}: where the time went, from the kill (p50 / max ms, {ph['frame']['n']} kills): "
                         f"the death seen by the supervisor {pm('seen')}; restarted ({how}) {pm('started')}; "
                         f"running {pm('running')}; first frame in its slot {pm('frame')}")
    for mode in ("cold", "standby"):
        e = res[mode]["exit_ms"]
        if e["n"]:
            lines.append(f"{mode}: SIGKILL to the process's exit (its teardown, before which nothing can replace "
                         f"it) p50 {e['p50']:.1f} ms, max {e['max']:.1f} ms")
    for mode in ("cold", "standby"):
        for m in res[mode]["missed"]:
            lines.append(f"{mode}: {m}")
        if res[mode]["run_dir_kept"]:
            lines.append(f"{mode}: run directory kept for its logs: {res[mode]['run_dir_kept']}")
    lines.append("")
    lines.append(f"{'node':10s} {'cold p50':>9s} {'cold max':>9s} {'standby p50':>12s} {'standby max':>12s}")
    for n in res["nodes"]:
        a, b = res["cold"]["by_node"].get(n) or {}, res["standby"]["by_node"].get(n) or {}
        lines.append(f"{n:10s} {a.get('p50') or 0:9.1f} {a.get('max') or 0:9.1f} {b.get('p50') or 0:12.1f} {b.get('max') or 0:12.1f}")
    return "\n".join(lines)
