"""A short whole-rig run on real SocketCAN: DCS on vcan0, harness on vcan1.

``rig up --bus socketcan`` with the rig's whole time base slowed down for the VM (where Python is
about 15x slower): basic cycle, windows, DBC cycle times, step rates and the rig's own timeouts
all :data:`TIME_SCALE` times longer. It must reach full membership; a
``rig cmd setpoint --pi-t +1.85%`` step must then move the measured pressure ratio
(DAQ_GASPATH.PI_T on vcan0) towards the new setpoint, while harness frames flow on vcan1. The bounds are loose on purpose: this checks that the loop closes over real
SocketCAN, not how well (the system tests on the embedded bus do that).
"""

from __future__ import annotations

import json
import os
import re
import statistics
import subprocess
import time
import tomllib
from pathlib import Path

import cantools
import pytest

from vcanutil import open_vcan

VCAN1 = Path("/sys/class/net/vcan1")
STEP_FRACTION = 0.0185
#: The whole time base runs this much slower in the VM (``$RIG_VCAN_TIME_SCALE``): Python there
#: is about 15x slower, and eight processes share two emulated CPUs.
TIME_SCALE = float(os.environ.get("RIG_VCAN_TIME_SCALE", "20"))

#: The slowed rig is the same dynamical system on a time axis TIME_SCALE x longer: the plant's
#: physics as well as the rig's sampling. (Slowing only the sampling, as this test once did,
#: left a 200 ms basic cycle around an engine whose time constants are ~150 ms: the loop
#: limit-cycled by +-1.5 % of pi_t even in lockstep, and the VM's jitter made that a failure.)
#:
#: Durations (x TIME_SCALE): every key in ms, us or s, but these.
_NOT_DURATION = {"wf_design_kg_s",  # a design fuel flow (kg/s), not a time
                 "cpu_latency_us",  # a PM QoS request to the kernel
                 "spin_us"}  # CPU time spun before a send: the VM's CPUs are no faster when the rig is slower
_DURATION = re.compile(r"_(ms|us|s)$")
#: Rates (/ TIME_SCALE): per second in their unit (rate_hz, step_rate_hz, *_mm_s, flow_cm3_s,
#: max_rate_per_s, ki_ma_per_mm_s), but the speed pick-up's tone (n_h as a frequency).
_RATE = re.compile(r"(_hz|_per_s|_mm_s|_cm3_s)$")
_NOT_RATE = {"full_scale_hz", "noise_hz"}
#: Matrices and gains in 1/s (/ TIME_SCALE): the engine's eq. 45, the controller's model, sliding
#: surface, reaching law and adaptation rate, and the observer's.
_PER_SECOND = {"plant.engine": {"a", "b"}, "controller": {"model_a", "model_b", "s1", "phi", "gamma"},
               "controller.observer": {"a22s", "rho"}}
#: Wall-clock machinery, left as it is (slow_config sets what it needs there).
_AS_THEY_ARE = ("supervisor", "bus")


def missing_subcommands(names: list[str]) -> list[str]:
    from rig.cli.main import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return [n for n in names if n not in sub.choices]


def _times(v, factor: float):
    if isinstance(v, bool):
        return v
    if isinstance(v, int):
        return int(round(v * factor))
    if isinstance(v, float):
        return v * factor
    if isinstance(v, list):
        return [_times(x, factor) for x in v]
    return v


def _scale(node, factor: float, top: str = ""):
    """``node`` (the configuration's tables) on a time axis ``factor`` times longer."""
    if isinstance(node, list):
        return [_scale(v, factor, top) for v in node]
    if not isinstance(node, dict):
        return node
    out = {}
    for k, v in node.items():
        if isinstance(v, dict) or (isinstance(v, list) and v and isinstance(v[0], dict)):
            out[k] = _scale(v, factor, f"{top}.{k}" if top else k)
        elif (top or k).split(".")[0] in _AS_THEY_ARE:
            out[k] = v
        elif k in _PER_SECOND.get(top, ()):
            out[k] = _times(v, 1.0 / factor)
        elif _RATE.search(k) and k not in _NOT_RATE:  # (before durations: "_mm_s" ends in "_s")
            out[k] = _times(v, 1.0 / factor)
        elif _DURATION.search(k) and k not in _NOT_DURATION:
            out[k] = _times(v, factor)
        else:
            out[k] = v
    return out


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def _toml(data: dict, prefix: str = "") -> str:
    """A TOML document for ``data`` (tables and arrays of tables as sections)."""
    lines, subs = [], []
    for k, v in data.items():
        if isinstance(v, dict):
            subs.append((k, v, False))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v) and prefix:
            subs.append((k, v, True))
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    text = "\n".join(lines) + ("\n" if lines else "")
    for k, v, is_array in subs:
        name = f"{prefix}.{k}" if prefix else k
        if is_array:
            for item in v:
                text += f"\n[[{name}]]\n" + _toml(item, name)
        else:
            text += f"\n[{name}]\n" + _toml(v, name)
    return text


def scaled_dbc(src: Path, dst: Path, factor: float) -> Path:
    """A copy of ``src`` with every GenMsgCycleTime multiplied by ``factor``."""
    text = src.read_text()
    text = re.sub(r'(BA_ "GenMsgCycleTime" BO_ \d+ )(\d+);', lambda m: f"{m.group(1)}{int(round(int(m.group(2)) * factor))};", text)
    dst.write_text(text)
    return dst


def slow_config(project_root: Path, tmp_path: Path, factor: float = TIME_SCALE) -> Path:
    """config/rig.toml and its DBCs with the rig's whole time base ``factor`` times slower."""
    src = project_root / "config" / "rig.toml"
    data = tomllib.loads(src.read_text())
    data = _scale(data, factor)
    for name, bus in data.get("bus", {}).items():
        dbc = (src.parent / bus["dbc"]).resolve()
        bus["dbc"] = str(scaled_dbc(dbc, tmp_path / f"{name}.dbc", factor))
    sup = data.setdefault("supervisor", {})
    sup["up_timeout_s"] = 540.0
    sup["watchdog_s"] = max(float(sup.get("watchdog_s", 2.0)) * factor, 20.0)
    # SCHED_FIFO (we are root in the VM) would let the first nodes up starve the others' start
    # on two emulated CPUs
    sup["realtime"] = False
    out = tmp_path / "rig-vm.toml"
    out.write_text(_toml(data))
    return out


def run(argv, timeout_s=300.0):
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s)


def pi_t_samples(bus, msg, duration_s: float) -> list[float]:
    vals = []
    deadline = time.monotonic() + duration_s
    while (left := deadline - time.monotonic()) > 0:
        m = bus.recv(min(left, 1.0))
        if m is not None and m.arbitration_id == msg.frame_id:
            try:
                vals.append(float(msg.decode(bytes(m.data), decode_choices=False)["PI_T"]))
            except (ValueError, KeyError, cantools.database.errors.DecodeError):
                continue
    return vals


@pytest.mark.timeout(1200)
@pytest.mark.skipif(not VCAN1.exists(), reason="no vcan1 (the harness bus)")
def test_whole_rig_on_vcan_closes_the_loop(rig_cmd, project_root, tmp_path):
    missing = missing_subcommands(["up", "status", "down", "cmd"])
    if missing:
        pytest.skip(f"rig {', '.join(missing)} (issues 6 and 7) not there yet")
    cfg = slow_config(project_root, tmp_path)
    r = run(rig_cmd("config", "check", str(cfg)))
    assert r.returncode == 0, f"the configuration slowed {TIME_SCALE:g}x does not load: {r.stderr.strip()}"
    db = cantools.database.load_file(str(project_root / "dbc" / "dcs.dbc"))
    harness = cantools.database.load_file(str(project_root / "dbc" / "harness.dbc"))
    gaspath = db.get_message_by_name("DAQ_GASPATH")
    dcs = open_vcan("vcan0", can_filters=[{"can_id": gaspath.frame_id, "can_mask": 0x7FF, "extended": False}])
    hs = open_vcan("vcan1")
    up = None
    try:
        up = run(rig_cmd("up", "--config", str(cfg), "--bus", "socketcan"), timeout_s=600.0)
        assert up.returncode == 0, f"rig up failed: {up.stderr.strip()[-800:]}"
        # (the nodes of the slowed rig come up one by one on the VM's two emulated CPUs; the last
        # of them can need minutes to be heard in its slot)
        status, deadline = {}, time.monotonic() + 240.0
        while time.monotonic() < deadline:
            st = run(rig_cmd("status", "--json"), timeout_s=120.0)
            assert st.returncode == 0, st.stderr
            status = json.loads(st.stdout)
            if status.get("membership_full"):
                break
            # (each `rig status` is a Python start, seconds of CPU in the VM: ask every few seconds
            # so that the test does not starve the rig it watches)
            time.sleep(3.0)
        nodes = {n: (v.get("state"), v.get("restarts"), v.get("lost_slots")) for n, v in (status.get("nodes") or {}).items()}
        assert status.get("membership_full"), (f"membership not full within 240 s of rig up: {status.get('membership')}; "
                                               f"time master {status.get('time_master')}; "
                                               f"nodes (state, restarts, lost slots) {nodes}")
        hs_ids = {m.frame_id for m in harness.messages}
        seen_hs = set()
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and len(seen_hs) < 2:
            m = hs.recv(1.0)
            if m is not None and m.arbitration_id in hs_ids:
                seen_hs.add(m.arbitration_id)
        assert len(seen_hs) >= 2, f"harness traffic on vcan1: saw only {sorted(seen_hs)}"
        # the loop first holds the design point (pi_t within 0.5 % of it): the nodes come up one
        # by one over tens of seconds in the VM, and the engine drifts until the core runs
        # DAQ_GASPATH comes every 200 ms of the slowed rig, 40 frames in 8 s: a window with fewer
        # than 10 (daq2 lost most of its slots to the emulated CPUs for a while) gives no mean,
        # and three such windows in a row fail
        design = float(tomllib.loads(cfg.read_text())["plant"]["engine"]["pi_t_design"])
        base, means, counts, deadline = None, [], [], time.monotonic() + 240.0
        while time.monotonic() < deadline:
            window = pi_t_samples(dcs, gaspath, 8.0)
            counts.append(len(window))
            assert len(counts) < 3 or max(counts[-3:]) >= 10, f"DAQ_GASPATH on vcan0: {counts[-3:]} frames in three 8 s windows in a row"
            if len(window) < 10:
                continue
            means.append(statistics.mean(window))
            if abs(means[-1] / design - 1.0) < 0.005:
                base = means[-1]
                break
        assert base is not None, (f"pi_t not within 0.5 % of its design value {design:g} within 240 s of full "
                                  f"membership: 8 s means {[round(m, 4) for m in means]} (frames per window {counts})")
        cmd = run(rig_cmd("cmd", "setpoint", "--pi-t", "+1.85%", "--timeout", "30"), timeout_s=120.0)
        assert cmd.returncode == 0, f"rig cmd setpoint refused or failed: {cmd.stdout.strip()} {cmd.stderr.strip()}"
        target = design * (1 + STEP_FRACTION)  # the setpoint is +1.85 % of design
        reached = None
        last = None
        # the rig's whole time base runs TIME_SCALE x slower: 240 s here are 12 s of the rig's
        # time, several settling times of the pressure-ratio loop
        deadline = time.monotonic() + 240.0
        while time.monotonic() < deadline:
            window = pi_t_samples(dcs, gaspath, 3.0)
            if window:
                last = statistics.mean(window)
            if window and last >= base + 0.5 * (target - base):
                reached = last
                break
        if reached is None:
            st = run(rig_cmd("status", "--json"), timeout_s=120.0)
            info = json.loads(st.stdout) if st.returncode == 0 else {}
            mem, lost = info.get("membership"), {n: v.get("lost_slots") for n, v in (info.get("nodes") or {}).items()}
        assert reached is not None, (f"PI_T did not rise towards {target:.4f} from {base:.4f} within 240 s "
                                     f"(last 3 s mean {last}; membership {mem}; lost slots {lost})")
        assert reached <= design + 2.0 * (target - design), f"PI_T overshot: {reached:.4f} for a step from {base:.4f} to {target:.4f}"
        print(f"whole rig on vcan0/vcan1: PI_T {base:.4f} -> {reached:.4f} (target {target:.4f})")
    finally:
        dcs.shutdown()
        hs.shutdown()
        # also after a failed or timed-out `rig up`: its supervisor may still be starting nodes
        down = run(rig_cmd("down"), timeout_s=300.0)
        if up is not None and up.returncode == 0:
            assert down.returncode == 0, f"rig down failed: {down.stderr.strip()}"
