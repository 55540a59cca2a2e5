"""rig dump, send and cmd as separate processes on the embedded bus.

- ``rig send`` frames show up in ``rig dump -L`` exactly as candump -L writes them, and that
  output parses in python-can's log reader and in ``cantools decode``;
- ``rig dump --decode`` equals ``cantools decode`` of the plain dump;
- ``rig cmd`` against a small responder process (a core stand-in that verifies the MAC and
  answers CORE_STATUS): accepted, refused, and no answer.

Run as a script, this file is the responder: ``python test_dump_rigbus.py responder RESULT``.
"""

from __future__ import annotations

import io
import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

HERE = Path(__file__).resolve()
ROOT = HERE.parents[2]
pytestmark = pytest.mark.integration


# ============================================================================ responder process
def _responder(result: str) -> int:
    """Answer MON_CMD like the core: verify the MAC, report CMD_SEQ/CMD_RESULT in CORE_STATUS."""
    import can

    from rig import paths, secoc
    from rig.dbc import Codec

    codec = Codec(ROOT / "dbc" / "dcs.dbc", "dcs")
    sec = secoc.SecOC(secoc.load_or_create_key(paths.run_dir()))
    results = {str(v): int(k) for k, v in codec.message("CORE_STATUS").get_signal_by_name("CMD_RESULT").choices.items()}
    seq, res = 0, 0
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    with can.Bus(interface="rigbus", channel="dcs") as bus:
        print("ready", flush=True)
        next_t = time.monotonic()
        while not stop.is_set():
            m = bus.recv(max(0.0, next_t - time.monotonic()))
            if m is not None and m.arbitration_id == codec.message("MON_CMD").frame_id:
                d = codec.decode(m, sec, int(time.time() * 1000))
                seq = int(d.signals.get("FRESHNESS", 0)) & 0xF
                res = results[result] if d.status == "ok" else results["bad_mac"]
                print(f"cmd {d.status} {d.signals.get('CMD')}", flush=True)
            if time.monotonic() >= next_t:
                next_t += 0.01
                bus.send(codec.encode("CORE_STATUS", {"MODE": 1, "LAW": 1, "CMD_SEQ": seq, "CMD_RESULT": res}))
    return 0


if __name__ == "__main__":  # pragma: no cover - the worker
    sys.exit(_responder(*sys.argv[2:]) if sys.argv[1] == "responder" else 2)


# ============================================================================ helpers
def rig_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "rig.cli.main", *args]


class Proc:
    """A child process whose stdout lines arrive on a queue."""

    def __init__(self, argv, **kw):
        self.p = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True, cwd=ROOT, **kw)
        self.lines: queue.Queue = queue.Queue()
        self.t = threading.Thread(target=self._read, daemon=True)
        self.t.start()

    def _read(self):
        for line in self.p.stdout:
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def line(self, timeout=20.0):
        return self.lines.get(timeout=timeout)

    def stop(self):
        if self.p.poll() is None:
            try:
                self.p.stdin.close()
            except OSError:
                pass
            self.p.terminate()
        try:
            self.p.wait(10)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()
        err = self.p.stderr.read()
        self.p.stderr.close()
        self.t.join(5)
        return err


def clients(bus: str) -> int:
    from rig.bus import rigbus_control
    from rig.errors import BusError

    try:
        return int(rigbus_control(None, bus, {"op": "stats"})["stats"]["clients"])
    except BusError:
        return 0


def wait_clients(bus: str, n: int, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while clients(bus) < n:
        assert time.monotonic() < deadline, f"fewer than {n} clients on {bus}"
        time.sleep(0.05)


SENT = [
    ("dcs", "123#DEADBEEF", "123#DEADBEEF", "  123   [4]  DE AD BE EF"),
    ("harness", "1F334455#1122", "1F334455#1122", "  1F334455   [2]  11 22"),
    ("dcs", "010#0310007E00", "010#0310007E00", "       010   [5]  03 10 00 7E 00"),
    ("dcs", "2AB#R3", "2AB#R3", "       2AB   [3]  remote request"),
    ("harness", "07A#", "07A#", "       07A   [0] "),
]


# ============================================================================ tests
def test_send_then_dump_log_and_screen_formats():
    dump_l = Proc(rig_cmd("dump", "--wait", "-L", "dcs", "harness", "-n", str(len(SENT))))
    dump_s = Proc(rig_cmd("dump", "--wait", "dcs", "harness", "-n", str(len(SENT))))
    try:
        wait_clients("dcs", 2)
        wait_clients("harness", 2)
        for bus, text, _, _ in SENT:
            r = subprocess.run(rig_cmd("send", text, bus), cwd=ROOT, capture_output=True, text=True, timeout=60)
            assert (r.returncode, r.stdout, r.stderr) == (0, "", "")
        log_lines = [dump_l.line() for _ in SENT]
        screen = [dump_s.line() for _ in SENT]
        assert dump_l.line() is None and dump_s.line() is None  # -n: exits after the last frame
    finally:
        err_l, err_s = dump_l.stop(), dump_s.stop()
    assert dump_l.p.returncode == 0 and dump_s.p.returncode == 0, err_l + err_s
    for (bus, _, short, long), lline, sline in zip(SENT, log_lines, screen):
        head, _, rest = lline.partition(") ")
        assert head.startswith("(") and len(head.partition(".")[2]) == 6
        assert rest == f"{bus.rjust(7)} {short}"
        assert sline == f"  {bus.rjust(7)}{long}"
    # python-can's reader and cantools parse the -L output
    import can

    back = list(can.CanutilsLogReader(io.StringIO("\n".join(log_lines) + "\n")))
    assert [m.channel for m in back] == [b for b, *_ in SENT]
    assert [m.arbitration_id for m in back] == [0x123, 0x1F334455, 0x010, 0x2AB, 0x07A]
    r = subprocess.run([str(Path(sys.executable).with_name("cantools")), "decode", "-s", str(ROOT / "dbc" / "dcs.dbc")],
                       input="\n".join(log_lines) + "\n", capture_output=True, text=True, timeout=120)
    assert r.returncode == 0
    decoded = r.stdout.splitlines()
    assert " :: REF(CRC: 3, COUNTER: 0, MASTER_ID: 1, CYCLE_COUNT: 0, GAP: 0, MEMBERSHIP: 126)" in decoded[2]


def test_dump_decode_equals_cantools_decode():
    import can

    from rig.dbc import Codec

    codec = Codec(ROOT / "dbc" / "dcs.dbc", "dcs")
    msgs = [codec.encode("CORE_STATUS", {"MODE": 1, "LAW": 3, "FHAT_A8": 0.4, "CMD_SEQ": 5, "CMD_RESULT": 1}),
            codec.encode("DAQ_GASPATH", {"PI_T": 2.5, "P_IN_KPA": 400.0, "T_GAS_K": 900.0, "PI_T_VALID": 1}),
            codec.encode("ACT_A8_STATUS", {"POSITION": 0.09712, "DEMAND": 0.09712, "DRIVE_MA": -1.5})]
    dec = Proc(rig_cmd("dump", "--wait", "dcs", "--decode", "-n", "3"))
    plain = Proc(rig_cmd("dump", "--wait", "dcs", "-n", "3"))
    try:
        wait_clients("dcs", 2)
        with can.Bus(interface="rigbus", channel="dcs", receive=False) as bus:
            for m in msgs:
                bus.send(m)
        ours = [dec.line() for _ in msgs]
        raw = [plain.line() for _ in msgs]
    finally:
        dec.stop()
        plain.stop()
    r = subprocess.run([str(Path(sys.executable).with_name("cantools")), "decode", "-s", str(ROOT / "dbc" / "dcs.dbc")],
                       input="\n".join(raw) + "\n", capture_output=True, text=True, timeout=120)
    assert ours == r.stdout.splitlines()
    assert "CORE_STATUS(CRC: " in ours[0] and "LAW: asmc" in ours[0] and "FHAT_A8: 0.4" in ours[0]


@pytest.mark.parametrize("argv, result, out, rc", [
    (["setpoint", "--pi-t", "+1.85%"], "accepted", "accepted", 0),
    (["law", "ca"], "envelope", "refused: envelope", 1),
])
def test_cmd_against_a_responder_process(argv, result, out, rc):
    resp = Proc([sys.executable, str(HERE), "responder", result])
    try:
        assert resp.line() == "ready"
        r = subprocess.run(rig_cmd("cmd", *argv), cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert (r.returncode, r.stdout.strip(), r.stderr) == (rc, out, "")
        assert resp.line(5).startswith("cmd ok ")  # the responder verified the MAC
    finally:
        resp.stop()


def test_cmd_with_a_wrong_key_is_refused_bad_mac(tmp_path):
    from rig import paths

    resp = Proc([sys.executable, str(HERE), "responder", "accepted"])
    try:
        assert resp.line() == "ready"
        # a second rig directory with another key: the command is signed with the wrong key
        other = paths.run_dir("elsewhere")
        assert other.exists()
        env = {**os.environ, "RIG_NAME": "elsewhere"}
        # same bus (this rig's), other rig's key: address the bus as RIG/dcs
        rig = os.environ["RIG_NAME"]
        r = subprocess.run(rig_cmd("cmd", "law", "smc", "--name", "elsewhere", "--bus", f"{rig}/dcs"), cwd=ROOT,
                           capture_output=True, text=True, timeout=60, env=env)
        assert (r.returncode, r.stdout.strip(), r.stderr) == (1, "refused: bad_mac", "")
        assert resp.line(5).startswith("cmd auth ")
    finally:
        resp.stop()


def test_dump_send_record_of_a_rig_that_is_not_up_are_one_line_exit_2(tmp_path):
    rig = os.environ["RIG_NAME"]
    run_dir = Path(os.environ["RIG_RUN_ROOT"]) / rig
    for argv, hint in ((["dump", "dcs"], ", or add --wait to watch it come up"),
                       (["record", str(tmp_path / "x.log"), "harness"], ", or add --wait to record it coming up"),
                       (["send", "123#11", "dcs"], "")):
        bus = "harness" if "harness" in argv else "dcs"
        r = subprocess.run(rig_cmd(*argv), cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert (r.returncode, r.stdout, r.stderr) == (
            2, "", f'error: rig {argv[0]}: rig "{rig}" is not up: no supervisor and no broker for bus {bus} in '
                   f'{run_dir} (start it with "rig up"{hint})\n')


def test_cmd_without_a_rig_is_one_line_exit_2():
    r = subprocess.run(rig_cmd("cmd", "law", "smc", "--timeout", "0.5"), cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    # no rig, no broker: refused before anything is sent (it would start a broker for nothing)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.startswith('error: rig cmd law: rig "') and "is not up" in r.stderr, r.stderr
    assert r.stderr.count("\n") == 1
