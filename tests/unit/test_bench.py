"""rig bench: its statistics and report, checked on figures measured from a very short run.

One module fixture runs :func:`rig.bench.run` on the shipped rig for a few seconds (no broker
phase, a short lockstep) and keeps the raw recordings; the tests check the pairing, the
percentiles, the merge, the CPU accounting and the report against them. No figure is asserted
against a goal: timing is the benchmark's to measure.
"""

from __future__ import annotations

import bisect
import json
import math
import subprocess
import sys
import time

import cantools
import numpy as np
import pytest

from rig import bench
from rig.bench.machine import ProcCpu
from rig.cli.main import main as cli
from rig.config import load_config
from rig.errors import RigError, ScheduleError
from rig.schedule import build_schedule
from rig.supervisor import pid_alive

pytestmark = pytest.mark.timeout(240)


@pytest.fixture(scope="module")
def measured(tmp_path_factory):
    """A tiny benchmark run: 4 s of the rig after 1.5 s settling, cycles 10 then 8 ms for 2 s."""
    root = tmp_path_factory.mktemp("benchroot")
    out = root / "bench.json"
    plan = bench.Plan(measure_s=4.0, settle_s=1.5, hold_s=2.0, hold_settle_s=1.0, lockstep_sim_s=0.3,
                      broker=False, cycles_ms=(10, 8))
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RIG_RUN_ROOT", str(root / "run"))
        mp.setenv("RIG_NAME", "benchtest")
        try:
            res = bench.run(plan=plan, json_path=out, keep_raw=True, progress=bench.Progress(quiet=True))
        except RigError as exc:
            if "rig up" not in str(exc):
                raise
            # the rig did not come up on a machine loaded by other work: once more, then fail
            res = bench.run(plan=plan, json_path=out, keep_raw=True, progress=bench.Progress(quiet=True))
    return res, json.loads(out.read_text())


def _is_num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def test_json_has_every_key_with_numbers(measured):
    res, js = measured
    for k in bench.REQUIRED_KEYS:
        assert k in js, k
    for k in ("slot_offset_us", "baseline_wake_us", "ref_jitter_us", "plant_tet_us"):
        assert all(_is_num(js[k][s]) for s in ("p50", "p99", "max")), (k, js[k])
    assert all(_is_num(js["latency_ms"][s]) for s in ("p50", "p99")), js["latency_ms"]
    for k in ("ratio_p99", "plant_overruns", "lockstep_x_realtime", "min_cycle_ms_bus_limit"):
        assert _is_num(js[k]), (k, js[k])
    assert set(js["bus_load_pct"]) == {"dcs", "harness"} and all(_is_num(v) for v in js["bus_load_pct"].values())
    procs = set(js["nodes"]) | {"supervisor", "bus-dcs", "bus-harness"}
    assert set(js["cpu_pct"]) == procs | {"total"}
    assert all(_is_num(v) for v in js["cpu_pct"].values()), js["cpu_pct"]
    # the configured cycle is held exactly when the window lost no slot; then a number
    first = js["cycles"][0]
    assert first["cycle_ms"] == 10.0 and first["held"] == (js["lost_slots"] == 0 and not js["restarts"]
                                                            and js["membership_full"])
    if first["held"]:
        assert _is_num(js["min_cycle_ms_held"]) and js["min_cycle_ms_held"] <= 10.0
    else:
        assert js["min_cycle_ms_held"] is None and len(js["cycles"]) == 1
    assert set(js["goals"]) == {"slot_p99_us", "ratio_p99", "latency_p99_ms", "cpu_total_pct", "lockstep_x_realtime",
                                "plant_overruns_10min"}
    assert js["goals"]["plant_overruns_10min"]["met"] is None  # 4 s is no 10-minute soak


def test_no_process_left(measured):
    res, _ = measured
    left = {k: p for k, p in res["raw"]["pids"].items() if pid_alive(p)}
    assert not left


def _brute_latencies(rec, max_age_s=bench.MAX_SAMPLE_AGE_S):
    """The pairing by hand: for each DAQ frame, walk back to the sample with its COUNTER, then
    forward to the first demand."""
    pt, pk = list(rec["sample_t"]), list(rec["sample_k"])
    dt = sorted(rec["demand_t"])
    out = []
    for tg, seq in zip(rec["daq_t"], rec["daq_seq"]):
        ts = None
        for t, k in zip(reversed(pt), reversed(pk)):
            if t <= tg and k == seq:
                ts = t
                break
        if ts is None or tg - ts > max_age_s:
            continue
        j = bisect.bisect_right(dt, tg)
        if j < len(dt):
            out.append((tg, ts, dt[j]))
    return out


def test_latency_pairing_matches_brute_force(measured):
    res, _ = measured
    rec = res["raw"]["monitor"]
    assert rec["daq_t"].size > 100 and rec["sample_t"].size > 5 * rec["daq_t"].size // 2
    lat = bench.latencies(rec["sample_t"], rec["sample_k"], rec["daq_t"], rec["daq_seq"], rec["demand_t"])
    ref = _brute_latencies(rec)
    assert lat["matched"] == len(ref) > 0
    assert np.allclose(lat["daq_t"], [r[0] for r in ref], rtol=0, atol=1e-9)
    assert np.allclose(lat["sample_t"], [r[1] for r in ref], rtol=0, atol=1e-9)
    assert np.allclose(lat["demand_t"], [r[2] for r in ref], rtol=0, atol=1e-9)
    # a sample comes before its DAQ frame, which comes before the demand
    assert np.all(lat["sample_t"] <= lat["daq_t"]) and np.all(lat["daq_t"] < lat["demand_t"])
    assert np.all(lat["latency_s"] > 0)


def test_latency_figure_is_the_window_of_the_pairing(measured):
    res, _ = measured
    rec = res["raw"]["monitor"]
    lat = bench.latencies(rec["sample_t"], rec["sample_k"], rec["daq_t"], rec["daq_seq"], rec["demand_t"])
    sel = (lat["daq_t"] >= res["t0"]) & (lat["daq_t"] <= res["t1"])
    assert res["latency_ms"]["n"] == int(sel.sum())
    assert res["latency_ms"]["max"] == pytest.approx(float(lat["latency_s"][sel].max() * 1e3), abs=0.051)


def _slot_samples(res, node="core"):
    d = res["raw"]["dumps"][node]["slot_offset"]
    t, v = np.asarray(d["t"]), np.asarray(d["v"]) * 1e6
    return t, v


def test_percentiles_on_measured_samples(measured):
    res, _ = measured
    _, v = _slot_samples(res)
    p = bench.pct(v)
    s = np.sort(v)
    assert p["n"] == v.size and p["max"] == pytest.approx(s[-1], abs=0.051)
    # p99: at most 1 % of the samples above it, at least 1 % at or above it (up to one sample)
    assert np.mean(v > p["p99"] + 0.05) <= 0.01 + 1.0 / v.size
    assert np.mean(v >= p["p99"] - 0.05) >= 0.01 - 1.0 / v.size
    # p50: a median of samples with ties (offsets are quantised to the clock's float resolution):
    # at most half strictly below it and at least half at or below it, up to one sample
    assert np.mean(v < p["p50"] - 0.05) <= 0.5 + 1.0 / v.size
    assert np.mean(v <= p["p50"] + 0.05) >= 0.5 - 1.0 / v.size


def test_merge_of_windows_bounds_the_whole(measured):
    res, _ = measured
    t, v = _slot_samples(res)
    edges = np.linspace(t.min(), t.max() + 1e-9, 5)
    chunks = [v[(t >= a) & (t < b)] for a, b in zip(edges, edges[1:])]
    wins = [bench.pct(c) for c in chunks if c.size]
    whole = bench.pct(v)
    m = bench.merge_windows(np.zeros(0), False, wins)
    assert not m["exact"] and m["windows"] == len(wins)
    assert m["max"] == whole["max"]
    assert m["p99"] >= whole["p99"] - 0.1  # the worst window's p99 bounds the p99 of the whole
    assert min(w["p50"] for w in wins) <= m["p50"] <= max(w["p50"] for w in wins)
    exact = bench.merge_windows(v, True, wins)
    assert exact["exact"] and {k: exact[k] for k in ("p50", "p99", "max", "n")} == whole


def test_node_figures_are_the_window_of_their_samples(measured):
    res, _ = measured
    for n in res["scheduled_nodes"]:
        d = res["raw"]["dumps"][n]["slot_offset"]
        t, v = np.asarray(d["t"]), np.asarray(d["v"]) * 1e6
        sel = (t >= res["t0"]) & (t <= res["t1"])
        fig = res["nodes"][n]["slot_offset_us"]
        assert fig["exact"] and fig["n"] == int(sel.sum()) > 0
        assert fig["max"] == pytest.approx(v[sel].max(), abs=0.051)
    # the plant's step times too: raw samples of the window (the rig went down right after it)
    assert res["plant_tet_us"]["n"] > 0
    all_n = sum(res["nodes"][n]["slot_offset_us"]["n"] for n in res["scheduled_nodes"])
    assert res["slot_offset_us"]["n"] == all_n
    assert res["ratio_p99"] == pytest.approx(res["slot_offset_us"]["p99"] / res["baseline_wake_us"]["p99"], abs=0.006)
    # the bare loop ran its whole window at 10 ms
    assert res["baseline_wake_us"]["n"] >= int(0.9 * res["measure_s"] / 0.010)


def test_cpu_total_and_bench_processes(measured):
    res, _ = measured
    cpu = res["cpu_pct"]
    assert cpu["total"] == pytest.approx(sum(v for k, v in cpu.items() if k != "total"), abs=0.05 * len(cpu))
    assert all(v >= 0 for v in cpu.values())
    assert set(res["cpu_pct_bench"]) == {"monitor", "bare_loop"}
    # within what the machine's cores can give (on this VM /proc/stat's machine total reads
    # well below the sum of the processes' own counters, 84 against 122 % once: no cross-check)
    cores = res["machine"]["cpus"] or res["machine"]["nproc"]
    assert 0 < cpu["total"] <= 100.0 * cores + 5.0
    assert 0 <= res["cpu_pct_machine"] <= 100.0 * cores + 5.0 and res["cpu_pct_others"] >= 0
    # the hypervisor's steal, apart from other work (/proc/stat counts it in its busy time)
    assert res["cpu_pct_steal"] is not None and 0 <= res["cpu_pct_steal"] <= res["cpu_pct_machine"] + 1.0


def test_proc_cpu_reads_what_the_process_used():
    code = ("import time, sys\nt = time.process_time()\nx = 0\nwhile time.process_time() - t < 0.3:\n    x += 1\n"
            "print(time.process_time(), flush=True)\nsys.stdin.read()\n")
    p = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        used = float(p.stdout.readline())
        got = bench.proc_cpu_s(p.pid)
        assert got is not None and got.cpu_s == pytest.approx(used, abs=0.05)
        before = {"x": ProcCpu(0.0, got.start_ticks), "gone": ProcCpu(0.0, got.start_ticks)}
        # a restart: another start time
        after = {"x": got, "gone": ProcCpu(got.cpu_s, got.start_ticks + 1)}
        pct = bench.cpu_pct(before, after, 2.0)
        assert pct["x"] == pytest.approx(50.0 * got.cpu_s, abs=0.1) and pct["gone"] is None
    finally:
        p.stdin.close()
        p.wait(5)
    assert bench.proc_cpu_s(p.pid) is None


def test_report_shows_every_goal_as_in_the_json(measured):
    res, _ = measured
    text = bench.report(res)
    g = res["goals"]
    word = {True: "met", False: "NOT met", None: "not checked"}
    lines = {
        "slot_p99_us": "slot offset error", "latency_p99_ms": "sensor-to-demand latency",
        "ratio_p99": "ratio slot p99", "cpu_total_pct": "CPU (% of one core)", "lockstep_x_realtime": "lockstep:",
        "plant_overruns_10min": "plant:",
    }
    for key, start in lines.items():
        line = next(ln for ln in text.splitlines() if ln.startswith(start))
        assert word[g[key]["met"]] in line, (key, line)
        if g[key]["met"] is True:
            assert "NOT met" not in line
    for n in res["nodes"]:
        assert any(ln.startswith(n + " ") for ln in text.splitlines()), n
    md = bench.markdown(res)
    mdword = {True: "| met |", False: "| **not met** |", None: "| not checked |"}
    for key, start in (("slot_p99_us", "| slot offset error, all nodes |"), ("latency_p99_ms", "| sensor-to-demand"),
                       ("cpu_total_pct", "| CPU, whole rig |"), ("lockstep_x_realtime", "| lockstep speed |"),
                       ("plant_overruns_10min", "| plant overruns |"), ("ratio_p99", "| ratio of the p99s |")):
        line = next(ln for ln in md.splitlines() if ln.startswith(start))
        assert line.endswith(mdword[g[key]["met"]]), (key, line)


@pytest.mark.parametrize("cycle_ms", [8, 6, 5, 4])
def test_scaled_config_keeps_frames_and_fits(tmp_path, cycle_ms):
    cfg = load_config(None)
    src = build_schedule(cfg)
    path = bench.write_cycle_config(cfg, cycle_ms, tmp_path)
    new_cfg = load_config(path)
    s = build_schedule(new_cfg)  # the strict schedule check passes
    assert s.cycle_s == pytest.approx(cycle_ms * 1e-3)
    old = {w.name: w for w in src.windows}
    for w in s.windows:
        o = old[w.name]
        assert w.width_s <= o.width_s + 1e-12 and w.tx_enable_s <= o.tx_enable_s + 1e-12
        frames = max(sum(x.worst_s for x in w.slots_in(c)) for c in range(s.cycles)) if w.slots else 0.0
        assert w.width_s >= w.tx_enable_s + frames - 1e-12
    db = cantools.database.load_file(str(new_cfg.bus[s.bus].dbc_path))
    for w in s.exclusive:
        for sl in w.slots:
            assert db.get_message_by_name(sl.name).cycle_time == cycle_ms * sl.repeat
    # the source's files are untouched
    assert cantools.database.load_file(str(cfg.bus[src.bus].dbc_path)).get_message_by_name("REF").cycle_time == 10


def test_scaled_config_below_the_bus_limit_is_refused(tmp_path):
    cfg = load_config(None)
    frames_s, _ = build_schedule(cfg).min_cycle_s()
    with pytest.raises(ScheduleError, match="bus limit"):
        bench.write_cycle_config(cfg, math.floor(frames_s * 1e3) - 0.5 if frames_s > 1e-3 else 0.1, tmp_path)


@pytest.mark.parametrize("argv, text", [
    (["bench", "--soak", "-5"], "--soak"),
    (["bench", "--soak", "ten"], "--soak"),
    (["bench", "--json", "/nonexistent-dir/x.json"], "does not exist"),
    (["bench", "--cycles", "10,x"], "--cycles"),
    (["bench", "--markdown", "/nonexistent-dir/x.md"], "does not exist"),
    (["bench", "--quick", "--config", "/nonexistent.toml"], "nonexistent"),
])
def test_cli_errors_are_one_line(capsys, argv, text):
    t = time.monotonic()
    try:
        rc = cli(argv)
    except SystemExit as exc:  # argparse's own refusals exit through SystemExit
        rc = exc.code
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and text in err
    assert time.monotonic() - t < 30  # refused before any phase runs


def test_rig_bench_bus_is_still_a_sub_benchmark():
    from rig.cli.main import build_parser

    args = build_parser().parse_args(["bench", "bus", "--quick"])
    from rig.cli import bench as cli_bench

    assert args.func is cli_bench._bus_run and args.quick
    args = build_parser().parse_args(["bench", "--quick", "--soak", "600"])
    assert args.func is cli_bench._rig_run and args.soak == 600.0


def test_the_restart_bench_does_not_count_a_dead_nodes_last_frames_as_its_restart():
    """A frame the node handed to the bus just before its SIGKILL still goes out in its window:
    the restart bench skips that long after the kill (it timed act_a125's restart at 0.0 ms)."""
    from rig.bench.restart import dead_frames_s

    cfg = load_config("config/rig.toml")
    sched = build_schedule(cfg)
    hold = dead_frames_s(cfg, sched)
    for node in ("core", "daq1", "daq2", "act_wf", "act_a8", "act_a125"):
        assert hold[node] == max(w.width_s for w in sched.windows_of_node(node)) > 0, node
    assert hold["core"] == pytest.approx(1.7e-3) and hold["act_a125"] == pytest.approx(1e-3)
    assert hold["plant"] == pytest.approx(1.0 / cfg.nodes["plant"].rate_hz)
