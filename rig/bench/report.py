"""The benchmark's figures as text: the table ``rig bench`` prints, and a Markdown table."""

from __future__ import annotations

from typing import Any
from collections.abc import Callable

from rig.bench.figures import (GOAL_CPU_PCT, GOAL_LATENCY_P99_MS, GOAL_LOCKSTEP_X, GOAL_RATIO_P99, GOAL_SLOT_P99_US,
                               goals)


def _f(v: Any, nd: int = 1) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def _met(g: dict[str, Any]) -> str:
    return {True: "met", False: "NOT met", None: "not checked"}[g["met"]]


def report(res: dict[str, Any]) -> str:
    """The figures as a table, each goal with met / NOT met beside it."""
    g = res.get("goals") or goals(res)
    return "\n".join(_head(res) + _figures(res, g) + _node_table(res) + _totals(res, g) + _cycles(res))


def _head(res: dict[str, Any]) -> list[str]:
    mc = res["machine"]
    kind = f"soak of {res['window_s']:g} s" if res.get("soak") else ("--quick" if res.get("quick") else "full")
    return [f"rig bench ({kind}): {mc['date']}, {mc['nproc']} cores ({mc['arch']}), Python {mc['python']}, "
             f"load average {' '.join(map(str, mc['loadavg'] or []))} at the start, "
             f"{' '.join(map(str, mc.get('loadavg_end') or []))} at the end; {res['elapsed_s']:g} s",
             f"rig: {len(res['nodes'])} node processes, basic cycle {res['basic_cycle_ms']:g} ms, measured "
             f"{res['window_s']:g} s after {res['settle_s']:g} s settling"
             f"{', SCHED_FIFO' if res.get('realtime') else ''}", ""]


def _latency_line(res: dict[str, Any]) -> str:
    lat = res["latency_ms"]
    c = lat.get("chain")
    if c is None:
        return "latency: not measured (the profile gives no latency probe)"
    return (f"latency: {c['sample']} ({c['sample_bus']}) -> {c['daq']} -> next {c['demand']} ({c['demand_bus']}), "
            f"broker timestamps; {lat.get('matched')} matched, {lat.get('unmatched')} unmatched; the schedule alone: "
            f"{_f(res.get('latency_floor_ms'), 2)} ms for a sample just before the DAQ's step")


def _figures(res: dict[str, Any], g: dict[str, Any]) -> list[str]:
    lines = [f"{'figure':<36}{'p50':>9}{'p99':>9}{'max':>10}{'n':>8}   goal"]
    rows = [("slot offset error, all nodes (us)", res["slot_offset_us"],
             f"p99 <= {GOAL_SLOT_P99_US:g} us: {_met(g['slot_p99_us'])}"),
            ("bare loop wake-up error (us)", res["baseline_wake_us"], ""),
            ("REF jitter (us)", res["ref_jitter_us"], ""),
            ("sensor-to-demand latency (ms)", res["latency_ms"],
             f"p99 <= {GOAL_LATENCY_P99_MS:g} ms: {_met(g['latency_p99_ms'])}"),
            ("plant TET (us)", res["plant_tet_us"], "")]
    for title, d, goal in rows:
        note = "" if d.get("exact", True) else " *"
        lines.append(f"{title:<36}{_f(d['p50']):>9}{_f(d['p99']):>9}{_f(d['max']):>10}{d['n']:>8}{note}  {goal}")
    lines.append(f"ratio slot p99 / bare loop p99: {_f(res['ratio_p99'], 2)} (p50 {_f(res.get('ratio_p50'), 2)})   "
                 f"goal <= {GOAL_RATIO_P99:g}: {_met(g['ratio_p99'])}")
    lines.append(_latency_line(res))
    partial = [res[k] for k in ("slot_offset_us", "ref_jitter_us", "plant_tet_us") if not res[k].get("exact", True)]
    if partial:
        spans = [p.get("exact_s") for p in res["nodes"].values() for p in p.values()
                 if isinstance(p, dict) and p.get("exact") is False and p.get("exact_s")]
        note = (f"* the nodes keep their last 16384 samples of each kind: raw samples of the last "
                f"{min(spans):.0f} s or more" if spans else "* not from raw samples")
        if any(p.get("windows") for p in partial):
            note += ", merged with one-minute windows of the metrics files before (max exact, p99 the worst " \
                    "window's, an upper bound; p50 the median window's)"
        lines.append(note)
    return lines


def _node_table(res: dict[str, Any]) -> list[str]:
    lines = ["", f"{'node':<10}{'slot p50':>9}{'p99':>8}{'max':>9}{'REF jit p99':>12}{'TET p99':>9}{'TET max':>9}"
                  f"{'lost':>6}{'late':>6}{'overr':>7}{'CPU %':>7}"]
    for n, p in res["nodes"].items():
        so = p.get("slot_offset_us") or {}
        rj = p.get("ref_jitter_us") or {}
        lines.append(f"{n:<10}{_f(so.get('p50')):>9}{_f(so.get('p99')):>8}{_f(so.get('max')):>9}"
                     f"{_f(rj.get('p99')):>12}{_f(p['tet_us']['p99']):>9}{_f(p['tet_us']['max']):>9}"
                     f"{_f(p['lost_slots']):>6}{_f(p['late_steps']):>6}{_f(p['overruns']):>7}"
                     f"{_f(res['cpu_pct'].get(n)):>7}")
    return lines


def _totals(res: dict[str, Any], g: dict[str, Any]) -> list[str]:
    cpu = res["cpu_pct"]
    others = ", ".join(f"{k} {_f(v)}" for k, v in cpu.items() if k not in res["nodes"] and k != "total")
    lines = ["", f"CPU (% of one core): total {_f(cpu.get('total'))}   goal <= {GOAL_CPU_PCT:g}: "
                  f"{_met(g['cpu_total_pct'])}   ({others}; bench's own monitor "
                  f"{_f(res['cpu_pct_bench'].get('monitor'))}, bare loop {_f(res['cpu_pct_bench'].get('bare_loop'))})"]
    lines.append(f"machine during the window: {_f(res.get('cpu_pct_machine'))} % of one core busy in all, "
                 f"{_f(res.get('cpu_pct_others'))} % by other work ({_f(res.get('foreign_realtime_processes'))} "
                 f"other SCHED_FIFO/RR processes), {_f(res.get('cpu_pct_steal'))} % taken by the hypervisor "
                 f"(/proc/stat steal)")
    lines.append("bus load: " + ", ".join(f"{b} {_f(v, 2)} %" for b, v in res["bus_load_pct"].items())
                 + f" (schedule: {_f(res.get('schedule_load_pct'))} % worst case on the scheduled bus)")
    ov = g["plant_overruns_10min"]
    lines.append(f"plant: {_f(res['plant_overruns'])} overruns, {_f(res.get('plant_lost_steps'))} lost steps in "
                 f"{res['window_s']:g} s   goal 0 in 10 min: "
                 + (_met(ov) if ov["met"] is not None else "not checked (only in a soak of >= 600 s)"))
    lines.append(f"lost slots {_f(res['lost_slots'])}, late steps {_f(res['late_steps'])}, restarts "
                 f"{res['restarts'] or 'none'}")
    ls = res["lockstep"]
    lines.append(f"lockstep: {_f(res['lockstep_x_realtime'], 2)}x real time ({ls['x_cpu']}x per CPU second, "
                 f"{ls['sim_s']:g} simulated s)   goal >= {GOAL_LOCKSTEP_X:g}x: {_met(g['lockstep_x_realtime'])}")
    b = res.get("broker")
    if b:
        lines.append(f"broker: ping-pong p50 {_f(b['pingpong_off_us']['p50'])} us, p99 "
                     f"{_f(b['pingpong_off_us']['p99'])} us (bit timing off; raw socket p50 "
                     f"{_f(b['raw_socket_us']['p50'])} us), on {_f(b['pingpong_on_us']['p50'])} us; "
                     f"{_f(b['throughput_off_fps'], 0)} frames/s lossless to 3 receivers "
                     f"({_f(b['throughput_on_fps'], 0)} with bit timing)")
    return lines


def _cycles(res: dict[str, Any]) -> list[str]:
    lines = [f"minimum basic cycle: bus limit {_f(res['min_cycle_ms_bus_limit'], 3)} ms (frames back to back; "
                 f"{_f(res.get('min_cycle_ms_layout'), 3)} ms with the layout's Tx enable), held without lost "
                 f"slots: {_f(res['min_cycle_ms_held'], 3) if res['min_cycle_ms_held'] is not None else 'none'}"
                 f"{' ms' if res['min_cycle_ms_held'] is not None else ''}"]
    for c in res.get("cycles") or []:
        lines.append(f"  {c['cycle_ms']:g} ms: {'held' if c['held'] else 'NOT held'}"
                     + (f" for {c['hold_s']:g} s" if c.get("hold_s") else "")
                     + (f", lost slots {c['lost_slots']}" if c.get("lost_slots") is not None else "")
                     + (f", worst node slot p99 {_f(c.get('slot_p99_us_worst_node'))} us"
                        if c.get("slot_p99_us_worst_node") is not None else "")
                     + (f" ({c['reason']})" if c.get("reason") else ""))
    return lines


def markdown(res: dict[str, Any]) -> str:
    """The figures as a Markdown table (figure | value | goal | met), for a README."""
    g = res.get("goals") or goals(res)

    def met(key: str) -> str:
        return {True: "met", False: "**not met**", None: "not checked"}[g[key]["met"]]

    rows = _md_run_rows(res, met) + _md_rig_rows(res, met) + _md_broker_rows(res) + _md_cycle_rows(res, met)
    out = ["| figure | value | goal | |", "|---|---|---|---|"]
    out += [f"| {a} | {b_} | {c} | {d} |" for a, b_, c, d in rows]
    if any(not res[k].get("exact", True) for k in ("slot_offset_us", "ref_jitter_us", "plant_tet_us")):
        out.append("")
        out.append("\\* not all raw samples: the nodes keep their last 16384 samples of each kind; over the rest of "
                   "the window the figures merge one-minute windows of the metrics files (max exact, p99 the worst "
                   "window's, an upper bound)")
    return "\n".join(out)


def _trio(d: dict[str, Any], unit: str) -> str:
    return f"p50 {_f(d['p50'])}, p99 {_f(d['p99'])}, max {_f(d['max'])} {unit}" + ("" if d.get("exact", True) else " *")


Row = tuple[str, str, str, str]


def _md_run_rows(res: dict[str, Any], met: Callable[[str], str]) -> list[Row]:
    mc = res["machine"]
    kind = f"soak, {res['window_s']:g} s" if res.get("soak") else ("quick" if res.get("quick") else "full")
    rows = [
        ("run", f"`rig bench{' --quick' if res.get('quick') else ''}"
                f"{' --soak ' + format(res['plan']['measure_s'], 'g') if res.get('soak') else ''}` ({kind}), "
                f"{mc['date']}, {res['elapsed_s']:g} s in all", "", ""),
        ("machine", f"{mc['nproc']} cores, {mc['arch']}, Linux {mc['kernel']}, Python {mc['python']}", "", ""),
        ("load average (1, 5, 15 min)", f"{' '.join(map(str, mc['loadavg'] or []))} at the start, "
                                        f"{' '.join(map(str, mc.get('loadavg_end') or []))} at the end", "", ""),
        ("rig", f"{len(res['nodes'])} node processes, basic cycle {res['basic_cycle_ms']:g} ms, "
                f"{'SCHED_FIFO' if res.get('realtime') else 'normal scheduling'}, measured {res['window_s']:g} s", "", ""),
        ("slot offset error, all nodes", _trio(res["slot_offset_us"], "us"), f"p99 <= {GOAL_SLOT_P99_US:g} us",
         met("slot_p99_us")),
        ("bare absolute-deadline loop, wake-up error", _trio(res["baseline_wake_us"], "us"), "", ""),
        ("ratio of the p99s", _f(res["ratio_p99"], 2), f"<= {GOAL_RATIO_P99:g}", met("ratio_p99")),
    ]
    for n in res.get("scheduled_nodes") or []:
        p = res["nodes"][n]
        rows.append((f"slot offset error, {n}", _trio(p["slot_offset_us"], "us") + f"; lost slots {_f(p['lost_slots'])}",
                     "", ""))
    return rows


def _md_rig_rows(res: dict[str, Any], met: Callable[[str], str]) -> list[Row]:
    return [
        ("REF jitter", _trio(res["ref_jitter_us"], "us"), "", ""),
        ("sensor-to-demand latency", _trio(res["latency_ms"], "ms") + f" (n {res['latency_ms']['n']}; the schedule "
         f"alone {_f(res.get('latency_floor_ms'), 2)} ms)", f"p99 <= {GOAL_LATENCY_P99_MS:g} ms", met("latency_p99_ms")),
        ("plant TET", _trio(res["plant_tet_us"], "us"), "", ""),
        ("plant overruns", f"{_f(res['plant_overruns'])} in {res['window_s']:g} s "
                           f"({_f(res.get('plant_lost_steps'))} lost steps)", "0 in 10 min", met("plant_overruns_10min")),
        ("lost slots / late steps", f"{_f(res['lost_slots'])} / {_f(res['late_steps'])}", "", ""),
        ("CPU, whole rig", f"{_f(res['cpu_pct'].get('total'))} % of one core", f"<= {GOAL_CPU_PCT:g} %",
         met("cpu_total_pct")),
        ("machine busy during the window", f"{_f(res.get('cpu_pct_machine'))} % of one core in all, "
                                           f"{_f(res.get('cpu_pct_others'))} % by other work "
                                           f"({_f(res.get('foreign_realtime_processes'))} other real-time processes), "
                                           f"{_f(res.get('cpu_pct_steal'))} % taken by the hypervisor",
         "", ""),
        ("CPU per process", ", ".join(f"{k} {_f(v)}" for k, v in res["cpu_pct"].items() if k != "total") + " %", "", ""),
        ("bus load", ", ".join(f"{b} {_f(v, 2)} %" for b, v in res["bus_load_pct"].items()), "", ""),
    ]


def _md_broker_rows(res: dict[str, Any]) -> list[Row]:
    b = res.get("broker")
    rows: list[Row] = []
    if b:
        rows.append(("broker ping-pong round trip (bit timing off)",
                     f"p50 {_f(b['pingpong_off_us']['p50'])}, p99 {_f(b['pingpong_off_us']['p99'])} us "
                     f"(raw Unix socket p50 {_f(b['raw_socket_us']['p50'])} us)", "", ""))
        rows.append(("broker throughput to 3 receivers, lossless",
                     f"{_f(b['throughput_off_fps'], 0)} frames/s (bit timing on: {_f(b['throughput_on_fps'], 0)})", "", ""))
    return rows


def _md_cycle_rows(res: dict[str, Any], met: Callable[[str], str]) -> list[Row]:
    return [
        ("lockstep speed", f"{_f(res['lockstep_x_realtime'], 2)}x real time ({res['lockstep']['x_cpu']}x per CPU s)",
         f">= {GOAL_LOCKSTEP_X:g}x", met("lockstep_x_realtime")),
        ("minimum basic cycle, bus limit", f"{_f(res['min_cycle_ms_bus_limit'], 3)} ms (with the layout's Tx enable "
                                           f"{_f(res.get('min_cycle_ms_layout'), 3)} ms)", "", ""),
        ("smallest cycle held without lost slots",
         (f"{_f(res['min_cycle_ms_held'], 3)} ms" if res["min_cycle_ms_held"] is not None else "none") + "; "
         + "; ".join(f"{c['cycle_ms']:g} ms {'held' if c['held'] else 'not held'}"
                     + (f" ({c['lost_slots']} lost)" if c.get("lost_slots") else "") for c in res.get("cycles") or []),
         "", ""),
    ]
