"""The process entry point of a node: ``python -m rig.runtime --config PATH --name RIG --node NODE``."""

from __future__ import annotations

import argparse
import gc
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path
from collections.abc import Callable, Sequence

import can

from rig.errors import RigError, UsageError
from rig.metrics import WriterProcess
from rig.runtime.osrt import (background, deferred_realtime, request_cpu_latency, set_realtime, set_timer_slack,
                              startup_account)
from rig.runtime.realtime import RealTimeRunner
from rig.runtime.shell import NodeShell
from rig.schedule import build_schedule

log = logging.getLogger("rig.runtime")

class _PipeLogHandler(logging.Handler):
    """Log records go to the writer process (a write to a log file on a busy disk can block for
    milliseconds, and the loop must never wait for one)."""

    def __init__(self, writer: WriterProcess):
        super().__init__()
        self.writer = writer
        self.setFormatter(logging.Formatter(LOG_FORMAT))

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.writer.log_line(self.format(record) + "\n")
        except Exception:  # noqa: BLE001 - logging must never raise into the loop
            self.handleError(record)


LOG_FORMAT = "%(asctime)s %(name)s %(levelname)s: %(message)s"


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m rig.runtime", description="Run one node of the rig.")
    p.add_argument("--config", help="rig configuration (default: config/rig.toml)")
    p.add_argument("--name", help="rig name (default: $RIG_NAME or [rig].name)")
    p.add_argument("--node", required=True, help="node name ([nodes.NAME])")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--log-level", default=os.environ.get("RIG_LOG_LEVEL", "INFO"))
    p.add_argument("--standby", action="store_true",
                   help="a warm standby: initialise, then wait for the supervisor's word on standard input (rig.standby)")
    return p.parse_args(argv)


def _renice(node: str, nice: int) -> None:
    """The node's configured niceness ([nodes.*].nice, relative to the supervisor's, which runs
    at 0), set once its start-up is done (it may have started at rig.rtprio.START_NICE)."""
    try:
        if os.getpriority(os.PRIO_PROCESS, 0) != nice:
            os.setpriority(os.PRIO_PROCESS, 0, nice)
    except OSError as exc:
        log.info("%s: nice %+d refused: %s", node, nice, exc)


def _settle(runner: RealTimeRunner, rt_prio: int, cpu_latency_us: int) -> str:
    """Make the process ready to run: the collector off automatic, the SCHED_FIFO priority it
    was started with taken back, and then a CPU latency request. Returns the log's note on it."""
    # everything built so far lives as long as the process: keep it out of the collector's
    # full passes (which would otherwise stall the loop for milliseconds)
    gc.collect()
    gc.freeze()
    runner.manual_gc()
    if rt_prio:
        set_realtime(rt_prio)
        runner.read_priority()
    if runner.rt_priority <= 0:
        return ""
    qos = ""
    if cpu_latency_us >= 0:
        qos_fd, why = request_cpu_latency(cpu_latency_us)
        qos = f", CPU latency request {cpu_latency_us} us" if qos_fd is not None else \
            f", no CPU latency request ({why})"
    return f", SCHED_FIFO {runner.rt_priority}{qos}"


def _load(args: argparse.Namespace):
    """The configuration under the rig's name, and the rig's name; a node not in it is a UsageError."""
    from rig.config import load_config
    from rig.paths import rig_name

    cfg = load_config(args.config)
    rig = rig_name(args.name or os.environ.get("RIG_NAME") or cfg.rig.name)
    cfg = cfg.with_name(rig)
    if args.node not in cfg.nodes:
        raise UsageError(f"node {args.node!r}: not in [nodes] (expected one of {', '.join(sorted(cfg.nodes))})")
    return cfg, rig


def _open_all(names: Sequence[str], opener: Callable[[str], can.BusABC]) -> dict[str, can.BusABC]:
    """Open the node's buses at once, each in a thread of its own: an open mostly waits for its
    broker's welcome (2-12 ms each on a busy machine), and a restarted node's first frame waits
    for all of them. Raises the first error, once every open has ended (the ones that succeeded
    are shut down)."""
    if len(names) < 2:
        return {b: opener(b) for b in names}
    done: dict[str, can.BusABC] = {}
    errors: list[BaseException] = []

    def one(b: str) -> None:
        try:
            done[b] = opener(b)
        except BaseException as exc:  # noqa: BLE001 - handed to the caller below
            errors.append(exc)

    threads = [threading.Thread(target=one, args=(b,), name=f"open-{b}") for b in names]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        for bus in done.values():
            try:
                bus.shutdown()
            except Exception:  # noqa: BLE001 - best effort before the error is raised
                pass
        raise errors[0]
    return {b: done[b] for b in names}


def _handle_signals(runner: RealTimeRunner, shell: NodeShell, rd: Path) -> None:
    """SIGTERM and SIGINT end the loop; SIGUSR2 is `rig trace` asking for the node's own events
    in the kernel's trace (:mod:`rig.runtime.tracemark`)."""
    signal.signal(signal.SIGTERM, runner.request_stop)
    signal.signal(signal.SIGINT, runner.request_stop)
    shell.marks.run_dir = rd
    signal.signal(signal.SIGUSR2, shell.marks.refresh)
    shell.marks.refresh()


#: what :func:`_await_takeover` returns when the supervisor lets its standby go unused
_RELEASED = -1.0


def _await_takeover(node: str, rt_prio: int) -> float:
    """A warm standby, built: wait for the supervisor's word (:func:`rig.standby.await_takeover`).
    Returns the takeover's ``time.perf_counter()``, or :data:`_RELEASED` when told to exit."""
    from rig.standby import await_takeover

    gc.collect()  # (the settling after it then has only what the takeover builds to look at)
    gc.freeze()
    # (nothing is logged while it waits: the node's log is shared with the node it stands in
    # for, whose last line must stay its own; the supervisor's log says it is ready)
    # Built, it waits at the node's own priority: blocked, that costs nothing, and the word to
    # take over wakes it at once. Under SCHED_IDLE that wake-up waited behind every process that
    # wanted a CPU, a real-time rig's normal-priority tools included (1-15 ms after the word on
    # a 2-CPU machine with the rig up).
    realtime = bool(rt_prio) and set_realtime(rt_prio)
    if not await_takeover(node):
        return _RELEASED
    took_over = time.perf_counter()
    if not realtime:
        background(False)
    log.info("%s: standby pid %d takes over", node, os.getpid())
    return took_over


def _started() -> str:
    """The cold start's account for the "running" line: its CPU, and how long it waited for one."""
    a = startup_account()
    if a is None:
        return ""
    return (f", started in {a['wall_s']:.2f} s: {a['cpu_s']:.2f} s of CPU, "
            f"{a['wait_s']:.2f} s waiting for a CPU")


def _run_profiled(runner: RealTimeRunner, duration: float | None, node: str) -> None:
    """Run the loop, sampled by :mod:`rig.cpuprofile` when ``$RIG_CPU_PROFILE`` is set."""
    from rig import cpuprofile

    sampler = cpuprofile.from_env()
    try:
        runner.run(duration)
    finally:
        cpuprofile.finish(sampler, node)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m rig.runtime --config PATH --name RIG --node NODE``: exit 0 on SIGINT/SIGTERM,
    2 with one ``error: ...`` line for a configuration, DBC or schedule error."""
    args = _parse(argv)
    # until the trace marks' handler is in place, a `rig trace` that signals this node early
    # must not end it (SIGUSR2's default action)
    signal.signal(signal.SIGUSR2, signal.SIG_IGN)
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.INFO), stream=sys.stderr,
                        format=LOG_FORMAT)
    writer: WriterProcess | None = None
    from rig.node import build_node
    from rig.paths import run_dir
    from rig.secoc import load_or_create_key, next_freshness

    buses: dict[str, can.BusABC] = {}
    runner: RealTimeRunner | None = None
    # the priority to run at ($RIG_RT_PRIORITY from the supervisor): initialise at normal priority
    # (the imports, the DBC and the node's set-up take most of a second of CPU, which at a
    # real-time priority would hold up the running nodes on that CPU), then take it to run
    rt_prio = deferred_realtime()
    if args.standby:
        background(True)  # its start-up takes only the CPU nobody else wants
    try:
        cfg, rig = _load(args)
        nc = cfg.nodes[args.node]
        sched = build_schedule(cfg)
        rd = run_dir(rig, cfg.rig.run_root)
        key = load_or_create_key(rd)
        node = build_node(cfg, args.node)
        set_timer_slack(1)
        writer = WriterProcess(rt_priority=1 if rt_prio else 0)
        tt = sched.bus if sched is not None and sched.bus in nc.buses else None
        # (built before a standby waits, 8-10 ms less after its takeover: the shell reads no
        # clock, NodeShell.begin sets its time base when the loop starts)
        shell = NodeShell(node, cfg, schedule=sched, key=key, freshness=lambda now: next_freshness(rd),
                          t0=time.time(), echo={tt: True} if tt else {}, realtime=True)
        import rig.bus as rigbus_layer
        from rig.bus.rigbus import RigBus  # noqa: F401 - imported now (after a takeover: ~20 ms of CPU)

        took_over = _await_takeover(args.node, rt_prio) if args.standby else None
        if took_over is _RELEASED:
            return 0

        def opener(b: str) -> can.BusABC:
            return rigbus_layer.open_bus(b, cfg.bus[b], rig=rig, receive_own_messages=(b == tt),
                                         can_filters=shell.filters(b))

        buses.update(_open_all(nc.buses, opener))
        root = logging.getLogger()
        root.handlers[:] = [_PipeLogHandler(writer)]
        runner = RealTimeRunner(shell, buses, metrics_path=rd / "metrics" / f"{args.node}.json", opener=opener,
                                writer=writer, slot_priority=cfg.supervisor.slot_rt_priority)
        rt = _settle(runner, rt_prio, cfg.supervisor.cpu_latency_us)
        _renice(args.node, nc.nice)
        _handle_signals(runner, shell, rd)
        since = f", {(time.perf_counter() - took_over) * 1e3:.0f} ms after the takeover" if took_over else _started()
        log.info("%s: running (node id %d, %g Hz, buses %s%s%s%s)", args.node, nc.node_id, nc.rate_hz,
                 ", ".join(nc.buses), f", scheduled on {tt}" if tt else "", rt, since)
        _run_profiled(runner, args.duration, args.node)
        dump = os.environ.get("RIG_RUNTIME_DUMP")
        if dump:
            runner.dump_samples(Path(dump) / f"{args.node}.samples.json")
        return 0
    except RigError as exc:
        print(f"error: {str(exc).replace(chr(10), ' ')}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0
    finally:
        if runner is not None:
            runner.close()
            buses = runner.buses
        for b in buses.values():
            try:
                b.shutdown()
            except Exception:  # best effort at exit
                pass
        if writer is not None:
            logging.getLogger().handlers[:] = [logging.StreamHandler(sys.stderr)]
            writer.close()
