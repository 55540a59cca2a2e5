"""Benchmark of the embedded bus: ping-pong latency and lossless fan-out throughput.

``rig bench bus`` runs :func:`run` and prints :func:`report`. Every measurement uses real
processes: the workers are ``python -m rig.bus.bench ROLE ...`` and speak one JSON line per
event on stdout.

Phases
------
1. raw Unix-socket ping-pong between two processes with 88-byte records (the floor), and the
   same through a relay process (the floor of any broker: four hops per round trip);
2. rigbus ping-pong (send, the other process echoes, receive), bit timing off;
3. the same with bit timing on (500 kbit/s: the round trip includes two frame times);
4. lossless throughput from one sender to 3 receiver processes, bit timing off: every
   receiver checks that it got every frame, in order;
5. the same with bit timing on, against the bus's theoretical capacity.

Latencies are round trips (one-way is about half).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import time

from rig.bus import bits, wire

PING_ID, PONG_ID, STOP_ID, TP_ID = 0x100, 0x101, 0x7FF, 0x200
BITRATE = 500_000

#: Goals of issue 2 (bit timing off).
GOAL_P50_US = 150.0
GOAL_FPS = 20_000.0


def _pct(sorted_us: list[float], p: float) -> float:
    if not sorted_us:
        return float("nan")
    k = min(len(sorted_us) - 1, max(0, int(round(p / 100.0 * (len(sorted_us) - 1)))))
    return sorted_us[k]


def summarize(samples_s: list[float]) -> dict:
    """p50/p99/max/mean of round-trip samples (seconds) in microseconds."""
    us = sorted(x * 1e6 for x in samples_s)
    return {"n": len(us), "p50_us": _pct(us, 50), "p99_us": _pct(us, 99), "max_us": us[-1] if us else float("nan"),
            "mean_us": sum(us) / len(us) if us else float("nan")}


class Progress:
    """A live status line on stderr (plain lines when stderr is not a terminal)."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.last = 0.0
        self.phase = ""

    def start(self, phase: str) -> None:
        self.phase = phase
        self.last = 0.0
        if not self.tty:
            self.stream.write(f"bench: {phase} ...\n")
            self.stream.flush()
        else:
            self.update("")

    def update(self, what: str, force: bool = False) -> None:
        if not self.tty:
            return
        now = time.monotonic()
        if not force and now - self.last < 0.1:
            return
        self.last = now
        self.stream.write(f"\r\x1b[K{self.phase} {what}")
        self.stream.flush()

    def done(self, what: str) -> None:
        if self.tty:
            self.stream.write(f"\r\x1b[K{self.phase}: {what}\n")
        else:
            self.stream.write(f"bench: {self.phase}: {what}\n")
        self.stream.flush()


# ---------------------------------------------------------------------------- workers
def _emit(obj: dict) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def _worker_raw_echo(path: str, mode: str = "listen") -> int:
    if mode == "connect":
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(path)
        s.sendall(b"B")
        _emit({"ready": True})
    else:
        ls = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        ls.bind(path)
        ls.listen(1)
        _emit({"ready": True})
        s, _ = ls.accept()
        ls.close()
    buf = b""
    while True:
        data = s.recv(65536)
        if not data:
            return 0
        buf += data
        while len(buf) >= wire.RECORD:
            rec, buf = buf[: wire.RECORD], buf[wire.RECORD :]
            s.sendall(rec)


def _worker_raw_relay(path: str) -> int:
    """Forward bytes between two connections: the broker's topology with no bus logic."""
    import select as _sel

    ls = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    ls.bind(path)
    ls.listen(2)
    _emit({"ready": True})
    peers = {}
    while len(peers) < 2:
        c, _ = ls.accept()
        peers[c.recv(1)] = c
    ls.close()
    a, b = peers[b"A"], peers[b"B"]
    other = {a.fileno(): b, b.fileno(): a}
    socks = [a, b]
    while True:
        r, _, _ = _sel.select(socks, [], [])
        for s in r:
            data = s.recv(65536)
            if not data:
                return 0
            other[s.fileno()].sendall(data)


def _worker_echo(channel: str) -> int:
    import can

    with can.Bus(interface="rigbus", channel=channel, client_name="bench-echo",
                 can_filters=[{"can_id": PING_ID, "can_mask": 0x7FF, "extended": False},
                              {"can_id": STOP_ID, "can_mask": 0x7FF, "extended": False}]) as bus:
        _emit({"ready": True})
        pong = can.Message(arbitration_id=PONG_ID, is_extended_id=False, data=bytes(8))
        while True:
            m = bus.recv(10.0)
            if m is None or m.arbitration_id == STOP_ID:
                return 0
            pong.data = m.data
            bus.send(pong)


def _worker_count(channel: str, n: int) -> int:
    import can

    with can.Bus(interface="rigbus", channel=channel, client_name="bench-count",
                 can_filters=[{"can_id": TP_ID, "can_mask": 0x7FF, "extended": False}]) as bus:
        _emit({"ready": True})
        got = 0
        in_order = True
        expect = 0
        t_first = t_last = None
        stamps_monotonic = True
        last_ts = 0.0
        while got < n:
            m = bus.recv(5.0)
            if m is None:
                break
            k = struct.unpack_from("<I", m.data)[0]
            if k != expect:
                in_order = False
            expect = k + 1
            if m.timestamp < last_ts:
                stamps_monotonic = False
            last_ts = m.timestamp
            if t_first is None:
                t_first = m.timestamp
            t_last = m.timestamp
            got += 1
        _emit({"got": got, "in_order": in_order, "t_first": t_first, "t_last": t_last, "t_done": time.time(),
               "stamps_monotonic": stamps_monotonic, "reconnects": bus.reconnects, "rx_overflows": bus.rx_overflows})
    return 0


# ---------------------------------------------------------------------------- orchestration
class _Worker:
    def __init__(self, *args: str, env: dict | None = None):
        self.p = subprocess.Popen([sys.executable, "-m", "rig.bus.bench", *args], stdout=subprocess.PIPE,
                                  stdin=subprocess.DEVNULL, text=True, env=env)

    def line(self, timeout: float = 20.0) -> dict:
        import select as _sel

        r, _, _ = _sel.select([self.p.stdout], [], [], timeout)
        if not r:
            raise TimeoutError(f"bench worker {self.p.args[3:]} said nothing for {timeout:g} s")
        s = self.p.stdout.readline()
        if not s:
            raise RuntimeError(f"bench worker {self.p.args[3:]} exited (code {self.p.wait()})")
        return json.loads(s)

    def close(self, timeout: float = 10.0) -> None:
        try:
            self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()
        if self.p.stdout:
            self.p.stdout.close()


def _stop_broker(rig: str, bus: str) -> None:
    from rig.bus.control import broker_pid, rigbus_control
    from rig.errors import BusError

    pid = broker_pid(rig, bus)
    try:
        rigbus_control(rig, bus, {"op": "stop"})
    except BusError:
        pass
    deadline = time.monotonic() + 5.0
    while pid is not None and time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except OSError:
            return
        time.sleep(0.01)


def raw_pingpong(n: int, prog: Progress, relay: bool = False) -> dict:
    """Round trips of 88-byte records to an echo process (``relay``: through a relay process)."""
    d = tempfile.mkdtemp(prefix="rigbench-")
    path = os.path.join(d, "raw.sock")
    ws = [_Worker("raw-relay", path)] if relay else [_Worker("raw-echo", path)]
    try:
        ws[0].line()
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(path)
        if relay:
            s.sendall(b"A")
            ws.append(_Worker("raw-echo", path, "connect"))
            ws[1].line()
        rec = wire.frame_record(PING_ID, 0, 8, bytes(8))
        samples = []
        for i in range(n + n // 10):
            t0 = time.perf_counter()
            s.sendall(rec)
            got = 0
            while got < wire.RECORD:
                got += len(s.recv(wire.RECORD - got))
            if i >= n // 10:  # the first tenth warms up
                samples.append(time.perf_counter() - t0)
            prog.update(f"{i + 1}/{n + n // 10}")
        s.close()
    finally:
        for w in ws:
            w.close()
        shutil.rmtree(d, ignore_errors=True)
    return summarize(samples)


def rigbus_pingpong(rig: str, bus: str, n: int, bit_timing: bool, prog: Progress) -> dict:
    import can

    channel = f"{rig}/{bus}"
    with can.Bus(interface="rigbus", channel=channel, bitrate=BITRATE, bit_timing=bit_timing, client_name="bench",
                 can_filters=[{"can_id": PONG_ID, "can_mask": 0x7FF, "extended": False}]) as b:
        w = _Worker("echo", channel)
        try:
            w.line()
            samples = []
            ping = can.Message(arbitration_id=PING_ID, is_extended_id=False, data=bytes(8))
            warm = n // 10
            for i in range(n + warm):
                ping.data = struct.pack("<Q", i)
                t0 = time.perf_counter()
                b.send(ping)
                while True:
                    m = b.recv(5.0)
                    if m is None:
                        raise TimeoutError(f"ping-pong on {channel}: no answer to ping {i}")
                    if m.arbitration_id == PONG_ID and bytes(m.data) == ping.data:
                        break
                if i >= warm:
                    samples.append(time.perf_counter() - t0)
                prog.update(f"{i + 1}/{n + warm}")
            b.send(can.Message(arbitration_id=STOP_ID, is_extended_id=False))
        finally:
            w.close()
    _stop_broker(rig, bus)
    return summarize(samples)


def throughput(rig: str, bus: str, n: int, bit_timing: bool, prog: Progress, receivers: int = 3) -> dict:
    import can

    channel = f"{rig}/{bus}"
    with can.Bus(interface="rigbus", channel=channel, bitrate=BITRATE, bit_timing=bit_timing, client_name="bench-send",
                 receive=False) as b:
        ws = [_Worker("count", channel, str(n)) for _ in range(receivers)]
        try:
            for w in ws:
                w.line()
            msg = can.Message(arbitration_id=TP_ID, is_extended_id=False, data=bytes(8))
            pack = struct.Struct("<II").pack
            t0 = time.time()
            for i in range(n):
                msg.data = pack(i, ~i & 0xFFFFFFFF)
                b.send(msg)
                if not i & 1023:
                    prog.update(f"sent {i}/{n}")
            t_sent = time.time()
            prog.update(f"sent {n}/{n}, waiting for the receivers", force=True)
            res = [w.line(timeout=60.0) for w in ws]
        finally:
            for w in ws:
                w.close()
        stats = b.stats()
    _stop_broker(rig, bus)
    t_done = max(r["t_done"] for r in res)
    t_last = max((r["t_last"] or t0) for r in res)
    lossless = all(r["got"] == n and r["in_order"] for r in res)
    out = {
        "frames": n, "receivers": receivers, "lossless": lossless,
        "frames_per_s": n / (t_last - t0) if t_last > t0 else float("nan"),
        "frames_per_s_to_done": n / (t_done - t0) if t_done > t0 else float("nan"),
        "send_rate_fps": n / (t_sent - t0) if t_sent > t0 else float("nan"),
        "got": [r["got"] for r in res], "in_order": all(r["in_order"] for r in res),
        "stamps_monotonic": all(r["stamps_monotonic"] for r in res),
        "backpressure_events": stats["backpressure"]["events"], "bus_load_avg_pct": stats["bus_load_avg_pct"],
    }
    if bit_timing:
        # the frames differ in their counters, so their stuffing differs: use the exact mean
        frame_s = sum(bits.bits_time_s(*bits.frame_bits(TP_ID, data=struct.pack("<II", i, ~i & 0xFFFFFFFF)), False,
                                       BITRATE, BITRATE)
                      for i in range(0, n, max(1, n // 2000))) / len(range(0, n, max(1, n // 2000)))
        out["bus_capacity_fps"] = 1.0 / frame_s
        out["pct_of_capacity"] = 100.0 * out["frames_per_s"] / out["bus_capacity_fps"]
    return out


def run(quick: bool = False, progress: Progress | None = None) -> dict:
    """Run all phases; return the figures (see :func:`report`)."""
    prog = progress or Progress()
    n_pp = 2000 if quick else 20000
    n_tp = 20000 if quick else 200000
    n_tp_on = 2000 if quick else 10000
    rig = f"bench-{os.getpid()}"
    t_start = time.time()
    res: dict = {"quick": quick, "rig": rig, "cpus": os.cpu_count(), "python": sys.version.split()[0],
                 "bitrate": BITRATE}
    phases = [
        ("raw", "raw Unix-socket ping-pong", lambda: raw_pingpong(n_pp, prog)),
        ("raw_relay", "raw Unix-socket ping-pong via a relay process", lambda: raw_pingpong(n_pp, prog, relay=True)),
        ("pingpong_off", "rigbus ping-pong, bit timing off", lambda: rigbus_pingpong(rig, "pp-off", n_pp, False, prog)),
        ("pingpong_on", "rigbus ping-pong, bit timing on", lambda: rigbus_pingpong(rig, "pp-on", n_pp // 4, True, prog)),
        ("throughput_off", "throughput to 3 receivers, bit timing off", lambda: throughput(rig, "tp-off", n_tp, False, prog)),
        ("throughput_on", "throughput to 3 receivers, bit timing on", lambda: throughput(rig, "tp-on", n_tp_on, True, prog)),
    ]
    try:
        for i, (key, title, fn) in enumerate(phases, 1):
            prog.start(f"[{i}/{len(phases)}] {title}")
            r = fn()
            res[key] = r
            if "p50_us" in r:
                prog.done(f"p50 {r['p50_us']:.1f} us, p99 {r['p99_us']:.1f} us, max {r['max_us']:.1f} us")
            else:
                prog.done(f"{r['frames_per_s']:,.0f} frames/s, lossless {'yes' if r['lossless'] else 'NO'}")
    finally:
        from rig import paths

        d = paths.run_dir(rig, create=False)
        shutil.rmtree(d, ignore_errors=True)
    raw = res["raw"]["p50_us"]
    res["ratios"] = {
        "pingpong_off_p50_vs_raw": res["pingpong_off"]["p50_us"] / raw,
        "pingpong_on_p50_vs_raw": res["pingpong_on"]["p50_us"] / raw,
        "pingpong_off_p99_vs_raw": res["pingpong_off"]["p99_us"] / res["raw"]["p99_us"],
        "pingpong_off_p50_vs_raw_relay": res["pingpong_off"]["p50_us"] / res["raw_relay"]["p50_us"],
    }
    res["goals"] = {
        "p50_us": GOAL_P50_US, "p50_met": res["pingpong_off"]["p50_us"] <= GOAL_P50_US,
        "frames_per_s": GOAL_FPS,
        "frames_per_s_met": res["throughput_off"]["lossless"] and res["throughput_off"]["frames_per_s"] >= GOAL_FPS,
    }
    res["elapsed_s"] = time.time() - t_start
    return res


def report(res: dict) -> str:
    """The figures as a table."""
    lines = [f"rig bench bus{' --quick' if res['quick'] else ''}: {res['cpus']} CPUs, Python {res['python']}, "
             f"{res['bitrate'] // 1000} kbit/s when bit timing is on ({res['elapsed_s']:.1f} s)", "",
             "ping-pong round trip            n      p50 us    p99 us    max us   p50/raw"]
    raw = res["raw"]["p50_us"]
    for key, title in (("raw", "raw Unix socket"), ("raw_relay", "raw, via a relay process"),
                       ("pingpong_off", "rigbus, bit timing off"), ("pingpong_on", "rigbus, bit timing on")):
        r = res[key]
        lines.append(f"{title:<26} {r['n']:>7} {r['p50_us']:>11.1f} {r['p99_us']:>9.1f} {r['max_us']:>9.1f} "
                     f"{r['p50_us'] / raw:>8.2f}x")
    lines += ["", "throughput, 1 sender -> 3 receivers      frames    frames/s   lossless   in order"]
    for key, title in (("throughput_off", "rigbus, bit timing off"), ("throughput_on", "rigbus, bit timing on")):
        r = res[key]
        extra = ""
        if "pct_of_capacity" in r:
            extra = f"   ({r['pct_of_capacity']:.1f} % of the bus's {r['bus_capacity_fps']:,.0f} frames/s)"
        lines.append(f"{title:<38} {r['frames']:>8} {r['frames_per_s']:>11,.0f} {'yes' if r['lossless'] else 'NO':>10} "
                     f"{'yes' if r['in_order'] else 'NO':>10}{extra}")
    g = res["goals"]
    lines += ["", f"goals (bit timing off): p50 <= {g['p50_us']:.0f} us: {'met' if g['p50_met'] else 'NOT met'}; "
              f">= {g['frames_per_s']:,.0f} frames/s lossless to 3 receivers: {'met' if g['frames_per_s_met'] else 'NOT met'}"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv:
        print("usage: python -m rig.bus.bench {raw-echo PATH [connect] | raw-relay PATH | echo CHANNEL | count CHANNEL N}",
              file=sys.stderr)
        return 2
    role, args = argv[0], argv[1:]
    if role == "raw-echo":
        return _worker_raw_echo(*args[:2])
    if role == "raw-relay":
        return _worker_raw_relay(args[0])
    if role == "echo":
        return _worker_echo(args[0])
    if role == "count":
        return _worker_count(args[0], int(args[1]))
    print(f"error: unknown bench worker role {role!r}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())

