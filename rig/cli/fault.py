"""``rig fault list | inject | clear | status``: the fault catalogue and live fault injection.

    rig fault list [--json] [-v]                       the catalogue: faults, owners, targets, parameters
    rig fault inject FAULT TARGET [VALUE] [--value2 X] [--at S] [--for S] [--intermittent ON/OFF]
    rig fault clear FAULT TARGET | --all
    rig fault status [--json]                          faults in force, as the targets report them

Plant faults (actuator, sensor and wire faults) go to the plant as authenticated TEST_CMD frames
on the harness bus; silence, babble and slot_slip to the node's runtime as TEST_CMD frames on the
scheduled bus; kill and stop go through the supervisor; drop, corrupt, delay, error_frames and
bus_off through the embedded bus's broker (not available on SocketCAN). Every injection and
clearance is stamped into recordings (a TEST_CMD frame on the bus; a ``#`` comment line in .log
files).

VALUE may carry the parameter's unit (``5%``, ``20ms``). ``--at S`` waits S seconds first,
``--for S`` (``2``, ``2s``, ``500ms``) limits the fault's duration, ``--intermittent ON/OFF``
(milliseconds, 20 .. 60000 each) switches it on and off. Plant and node-runtime faults keep their
own time; a supervisor or bus fault with ``--for`` or ``--intermittent`` (and error_frames, and a
whole bus going bus-off) is held by ``rig fault inject`` in the foreground, with a status line:
it clears the fault on time, and Ctrl-C (or ``rig fault clear`` from another terminal) clears it
at once.

After an injection or clearance the command reads back what the target reports (PLANT_STATUS
FAULT_MASK, the plant's and nodes' metrics files, the process state, the broker's answer) and
prints it: exit 0 when confirmed, 1 when not, 2 with one ``error: ...`` line for bad input or a
rig that is not up.
"""

from __future__ import annotations

from rig.cli import _buses

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

from rig import profile
from rig.errors import RigError, UsageError
from rig.faults.report import CONFIRM_TIMEOUT_S
from rig.faults.args import (  # noqa: F401 - parse_* re-exported: their home was here
    build_request,
    catalogue_json,
    fault_targets,
    parse_intermittent,
    parse_quantity,
    parse_seconds,
    resolve,
)

def add_subparser(sub) -> None:
    p = sub.add_parser("fault", help="fault catalogue and live fault injection: list, inject, clear, status",
                       description=__doc__.split("\n\n")[0], epilog="\n\n".join(__doc__.split("\n\n")[1:]),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    s = p.add_subparsers(dest="what", metavar="COMMAND", required=True, parser_class=type(p))

    def rig_args(q) -> None:
        q.add_argument("--config", metavar="FILE",
                       help="rig configuration (default: the running rig's, else $RIG_CONFIG or config/rig.toml)")
        q.add_argument("--name", metavar="RIG", help="which rig (default: $RIG_NAME or [rig].name)")

    lp = s.add_parser("list", help="the fault catalogue: faults, owners, targets, parameters with units and ranges")
    lp.add_argument("--json", action="store_true", help="machine-readable, with each parameter's range per target")
    lp.add_argument("-v", "--verbose", action="store_true", help="also describe each fault and target")
    rig_args(lp)
    lp.set_defaults(func=run_list)

    ip = s.add_parser("inject", help="inject a fault: FAULT TARGET [VALUE] [--at S] [--for S] [--intermittent ON/OFF]")
    ip.add_argument("fault", metavar="FAULT")
    ip.add_argument("target", metavar="TARGET")
    ip.add_argument("value", metavar="VALUE", nargs="?", help="the fault's parameter, optionally with its unit (5%%)")
    ip.add_argument("--value2", metavar="X", help="the fault's second parameter")
    ip.add_argument("--at", dest="at_s", metavar="S", help="inject S seconds from now")
    ip.add_argument("--for", dest="for_s", metavar="S", help="the fault lasts S seconds (2, 2s, 500ms)")
    ip.add_argument("--intermittent", metavar="ON/OFF", help="on ON ms, off OFF ms, repeating (e.g. 100/400)")
    ip.add_argument("--timeout", type=float, default=CONFIRM_TIMEOUT_S, metavar="S",
                    help=f"wait at most this long for the target's confirmation (0: no wait; default {CONFIRM_TIMEOUT_S:g} s)")
    rig_args(ip)
    ip.set_defaults(func=run_inject)

    cp = s.add_parser("clear", help="clear a fault: FAULT TARGET, or --all")
    cp.add_argument("fault", metavar="FAULT", nargs="?")
    cp.add_argument("target", metavar="TARGET", nargs="?")
    cp.add_argument("--all", action="store_true", help="clear every fault of the rig")
    cp.add_argument("--timeout", type=float, default=CONFIRM_TIMEOUT_S, metavar="S",
                    help=f"wait at most this long for the target's confirmation (0: no wait; default {CONFIRM_TIMEOUT_S:g} s)")
    rig_args(cp)
    cp.set_defaults(func=run_clear)

    sp = s.add_parser("status", help="the faults in force: plant, node runtimes, supervisor, brokers")
    sp.add_argument("--json", action="store_true", help="machine-readable")
    rig_args(sp)
    sp.set_defaults(func=run_status)


# --------------------------------------------------------------------------- helpers


def _command(name: str):
    """Prefix every RigError of a handler with ``rig fault NAME:`` (one line, exit 2)."""
    import functools

    def wrap(fn):
        @functools.wraps(fn)
        def run(args):
            try:
                return fn(args)
            except RigError as exc:
                text = str(exc).replace("\n", " ")
                if text.startswith("rig fault"):
                    raise
                raise RigError(f"rig fault {name}: {text}") from None
        return run
    return wrap


def context(args, *, need_rig: bool):
    """(cfg, rig name, run dir, up): the running rig's configuration unless --config is given."""
    from rig import paths
    from rig.config import load_config
    from rig.rundir import RunDir
    from rig.supervisor import NotUp, locate, not_up_message, supervisor_pid

    if args.config:
        cfg = load_config(args.config)
        rig = paths.rig_name(args.name or os.environ.get("RIG_NAME") or cfg.rig.name)
        run_dir = paths.run_dir(rig, cfg.rig.run_root, create=False)
    else:
        rig, run_dir = locate(args.name, None)
        state = RunDir(rig, run_dir).live_state()
        path = (state or {}).get("config")
        cfg = load_config(path if path and Path(path).is_file() else None)
    up = supervisor_pid(run_dir) is not None
    if need_rig and not up:
        raise NotUp(not_up_message(rig, run_dir))
    return cfg, rig, run_dir, up


def _confirm_line(conf) -> str:
    head = {True: "confirmed", False: "not confirmed", None: "unconfirmed"}[conf.ok]
    tail = f" ({conf.elapsed_s:.2f} s)" if conf.elapsed_s else ""
    return f"{head}: {conf.text}{tail}"


def _timeout(args) -> float:
    if not math.isfinite(args.timeout) or args.timeout < 0:
        raise UsageError(f"--timeout: expected seconds >= 0, got {args.timeout:g}")
    return args.timeout


class StatusLine:
    """A line rewritten in place on a terminal; nothing in between when not a terminal."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stdout
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.width = 0

    def show(self, text: str) -> None:
        if not self.tty:
            return
        pad = max(0, self.width - len(text))
        self.stream.write("\r" + text + " " * pad)
        self.stream.flush()
        self.width = len(text)

    def done(self) -> None:
        if self.tty and self.width:
            self.stream.write("\r" + " " * self.width + "\r")
            self.stream.flush()
            self.width = 0


# --------------------------------------------------------------------------- list


def _range_text(p, t=None) -> str:
    from rig.faults import fmt_number as _fmt

    if p.choices is not None:
        return "one of " + ", ".join(f"{c:+g}" if c else "0" for c in p.choices)
    unit = p.unit_for(t) if t is not None else p.unit.replace("{unit}", "<unit>")
    u = f" {unit}" if p.unit else ""
    if t is not None:
        lo, hi = p.bounds(t)
        return f"{_fmt(lo)} .. {_fmt(hi)}{u}"
    if p.scale == "target":
        return f"within the target's range, {unit}"
    if p.scale == "span":
        return f"{_fmt(p.lo)} .. {_fmt(p.hi)} x the target's span, {unit}"
    return f"{_fmt(p.lo)} .. {_fmt(p.hi)}{u}"


def _param_text(p) -> str:
    from rig.faults import fmt_number as _fmt

    extra = "required" if p.required else (f"default {_fmt(p.default)}" if p.default is not None else "optional")
    return f"{p.name}: {p.doc}, {_range_text(p)} ({extra})"


def catalogue_rows(cat) -> list[tuple[str, str, str, str, str]]:
    """(fault, code, owner, targets, parameters) per fault type, in code order."""
    rows = []
    for f in cat.faults():
        targets = ", ".join(t.name for t in fault_targets(cat, f)) or "-"
        params = "; ".join(_param_text(p) for p in f.params)
        if not f.timed:
            params = (params + "; " if params else "") + "one-shot"
        rows.append((f.name, str(f.code), f.owner, targets, params or "-"))
    return rows


def format_list(cat, verbose: bool = False) -> str:
    """The text of ``rig fault list``."""
    from rig.faults import BURST_MAX_MS, BURST_MIN_MS, DURATION_MAX_MS
    from rig.faults import fmt_number as _fmt

    rows = catalogue_rows(cat)
    w = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(("FAULT", "CODE", "OWNER", "TARGETS"))]
    lines = [f"{'FAULT':<{w[0]}}  {'CODE':>{w[1]}}  {'OWNER':<{w[2]}}  {'TARGETS':<{w[3]}}  PARAMETERS"]
    for f, r in zip(cat.faults(), rows):
        lines.append(f"{r[0]:<{w[0]}}  {r[1]:>{w[1]}}  {r[2]:<{w[2]}}  {r[3]:<{w[3]}}  {r[4]}".rstrip())
        if verbose:
            lines.append(f"{'':<{w[0]}}  {f.doc}")
    lines.append("")
    trows = []
    for t in cat.targets():
        rng = f"{_fmt(t.lo)} .. {_fmt(t.hi)}" if t.span else "-"
        trows.append((t.name, str(t.code), t.kind, t.unit or "-", rng, t.doc))
    tw = [max(len(h), *(len(r[i]) for r in trows)) for i, h in enumerate(("TARGET", "CODE", "KIND", "UNIT", "RANGE"))]
    head = f"{'TARGET':<{tw[0]}}  {'CODE':>{tw[1]}}  {'KIND':<{tw[2]}}  {'UNIT':<{tw[3]}}  {'RANGE':<{tw[4]}}"
    lines.append((head + ("  DESCRIPTION" if verbose else "")).rstrip())
    for r in trows:
        line = f"{r[0]:<{tw[0]}}  {r[1]:>{tw[1]}}  {r[2]:<{tw[2]}}  {r[3]:<{tw[3]}}  {r[4]:<{tw[4]}}"
        lines.append((line + ("  " + r[5] if verbose else "")).rstrip())
    lines.append("")
    lines.append(f"timing: --for S up to {_fmt(DURATION_MAX_MS / 1000.0)} s (without it: until cleared); "
                 f"--intermittent ON/OFF, {_fmt(BURST_MIN_MS)} .. {_fmt(BURST_MAX_MS)} ms each; "
                 "--at S: S seconds from now; <unit> is the target's unit")
    lines.append("owners: plant = TEST_CMD to the plant (harness bus); node = the node's runtime (TEST_CMD on the "
                 "scheduled bus) or, for kill and stop, the supervisor; bus = the embedded bus's broker (rigbus only)")
    return "\n".join(lines)


@_command("list")
def run_list(args) -> int:
    from rig.faults import catalogue_for_config

    cfg, _rig, _run_dir, _up = context(args, need_rig=False)
    cat = catalogue_for_config(cfg)
    if args.json:
        print(json.dumps(catalogue_json(cat), indent=1))
    else:
        print(format_list(cat, args.verbose))
    return 0


# --------------------------------------------------------------------------- inject


def _countdown(desc: str, at_s: float, line: StatusLine) -> None:
    print(f"{desc}: in {at_s:g} s (Ctrl-C cancels)", flush=True)
    end = time.monotonic() + at_s
    while True:
        left = end - time.monotonic()
        if left <= 0:
            break
        line.show(f"{desc}: in {left:.1f} s")
        time.sleep(min(left, 0.1))
    line.done()


def _hold(inj, req, line: StatusLine) -> tuple[int, str]:
    """Stay in the foreground while ``inj`` holds ``req``; (exit code, final line)."""
    held = inj.holding(req.fault, req.target)
    if not held:
        return 0, ""
    h = held[0]
    t0 = h.state().t_start
    fault, target = req.fault.name, req.target.name
    print(f"holding it in the foreground: Ctrl-C or `rig fault clear {fault} {target}` clears it", flush=True)
    while not inj.wait_held(req.fault, req.target, 0.2):
        st = h.state()
        el = time.monotonic() - t0
        parts = [f"{fault} on {target}: {'on' if st.on else 'off'}", f"{el:.1f} s"]
        if req.duration_ms:
            parts[-1] += f" of {req.duration_ms / 1000.0:g} s"
        if req.intermittent:
            parts.append(f"{st.toggles} switches")
        if st.error_frames is not None:
            parts.append(f"{st.error_frames} error frames")
        line.show(", ".join(parts))
    line.done()
    el = time.monotonic() - t0
    st = h.state()
    if st.error:
        return 1, f"ended by an error after {el:.1f} s: {st.error}"
    why = {"time": f"cleared after {el:.1f} s", "elsewhere": f"cleared by another command after {el:.1f} s",
           "replaced": f"injected again by another command after {el:.1f} s; that one holds it now"}
    return 0, f"{fault} on {target}: {why.get(st.ended, f'ended after {el:.1f} s')}"


@_command("inject")
def run_inject(args) -> int:
    from rig.faults import catalogue_for_config
    from rig.faults.injector import LiveInjector

    timeout = _timeout(args)
    cfg, rig, _run_dir, _up = context(args, need_rig=False)
    cat = catalogue_for_config(cfg)
    req = build_request(cat, args)
    at_s = parse_seconds(args.at_s, "--at", allow_zero=True) if args.at_s is not None else 0.0
    inj = LiveInjector(cfg, rig, read_back=timeout > 0)
    inj.check(req)  # what the rig's configuration cannot do, before asking for the rig
    context(args, need_rig=True)
    line = StatusLine()
    code = 0
    with _buses.Signals() as sig:
        try:
            if at_s > 0:
                try:
                    _countdown(req.describe(), at_s, line)
                except KeyboardInterrupt:
                    line.done()
                    print("interrupted: nothing injected", file=sys.stderr)
                    return 130
            try:
                print(inj.inject(req), flush=True)
                if timeout > 0:
                    conf = inj.confirm_inject(req, timeout)
                    print(_confirm_line(conf), flush=True)
                    if conf.ok is False:
                        code = 1
                c2, last = _hold(inj, req, line)
            except KeyboardInterrupt:
                sig.quiet()
                line.done()
                if inj.holding(req.fault, req.target):
                    print(f"interrupted: {inj.clear(req.fault, req.target)}", file=sys.stderr)
                else:
                    print("interrupted", file=sys.stderr)
                return 130
            if last:
                print(last)
            return max(code, c2)
        finally:
            sig.quiet()
            line.done()
            inj.close()


# --------------------------------------------------------------------------- clear


@_command("clear")
def run_clear(args) -> int:
    from rig.faults import FaultRequest, catalogue_for_config
    from rig.faults.injector import LiveInjector

    timeout = _timeout(args)
    if args.all and (args.fault or args.target):
        raise UsageError("give FAULT TARGET or --all, not both")
    if not args.all and not (args.fault and args.target):
        raise UsageError("expected FAULT TARGET (e.g. `rig fault clear lock a8`) or --all")
    cfg, rig, _run_dir, _up = context(args, need_rig=False)
    cat = catalogue_for_config(cfg)
    spec = target = None
    if not args.all:
        spec, target = resolve(cat, args.fault, args.target)
        if spec.name == "kill":
            raise UsageError(f"kill on {target.name}: a one-shot fault, nothing to clear")
    inj = LiveInjector(cfg, rig, read_back=timeout > 0)
    if not args.all:
        inj.check(FaultRequest(spec, target))
    context(args, need_rig=True)
    try:
        if args.all:
            print(inj.clear_all(), flush=True)
            conf = inj.confirm_clear_all(timeout) if timeout > 0 else None
        else:
            print(inj.clear(spec, target), flush=True)
            conf = inj.confirm_clear(spec, target, timeout) if timeout > 0 else None
        if conf is not None:
            print(_confirm_line(conf))
            return 1 if conf.ok is False else 0
        return 0
    finally:
        inj.close()


# --------------------------------------------------------------------------- status


def _ago(t: Any, now: float) -> str:
    if not isinstance(t, (int, float)):
        return "-"
    d = now - float(t)
    return f"{d:.1f} s ago" if d >= 0 else f"in {-d:.1f} s"


def _until(t: Any, now: float) -> str:
    if not isinstance(t, (int, float)):
        return "when cleared"
    d = float(t) - now
    return f"in {d:.1f} s" if d >= 0 else "over"


def format_status(rows: list[dict[str, Any]], plant: dict[str, Any] | None, rig: str, cat, now: float) -> str:
    """The text of ``rig fault status``."""
    from rig.faults import fmt_number as _fmt

    lines = []
    if not rows:
        lines.append(f'no faults in force (rig "{rig}")')
    else:
        table = []
        for r in rows:
            params = []
            spec = None
            try:
                t = cat.target(r["target"]) if r.get("target") in cat.target_names() else None
                spec = cat.fault(r["fault"], t) if r.get("fault") in cat.fault_names() else None
            except RigError:
                t = None
            for pname in ("value", "value2"):
                v = r.get(pname)
                if v is None:
                    continue
                p = spec.param(pname) if spec else None
                unit = p.unit_for(t) if (p and p.unit) else ""
                params.append(f"{pname}={_fmt(v)}{(' ' + unit) if unit else ''}")
            if r.get("on_ms") is not None:
                params.append(f"intermittent {_fmt(r['on_ms'])}/{_fmt(r['off_ms'])} ms")
            state = "active" if r.get("active") else "off"
            if r.get("stale"):
                state += " (stale)"
            held = f"pid {r['held_by']}" if r.get("held_by") else "-"
            table.append((str(r.get("fault")), str(r.get("target")), str(r.get("owner")), str(r.get("source")),
                          state, ", ".join(params) or "-", _ago(r.get("since"), now), _until(r.get("until"), now),
                          held, str(r.get("detail") or "")))
        heads = ("FAULT", "TARGET", "OWNER", "SOURCE", "STATE", "PARAMETERS", "SINCE", "ENDS", "HELD BY", "DETAIL")
        w = [max(len(h), *(len(x[i]) for x in table)) for i, h in enumerate(heads)]
        lines.append("  ".join(f"{h:<{w[i]}}" for i, h in enumerate(heads)).rstrip())
        for x in table:
            lines.append("  ".join(f"{v:<{w[i]}}" for i, v in enumerate(x)).rstrip())
    fs = profile.load().fault_status
    if plant is not None and fs is not None:
        names = ", ".join(plant["faults"]) or "none"
        lines.append(f"{fs.message}: {fs.mask} 0x{plant['fault_mask']:08X} ({names}), "
                     f"{fs.active} {plant['active_faults']}")
    return "\n".join(lines)


@_command("status")
def run_status(args) -> int:
    from rig.faults.injector import LiveInjector

    cfg, rig, _run_dir, _up = context(args, need_rig=True)
    inj = LiveInjector(cfg, rig)
    try:
        rows = inj.active()
        plant = inj.plant_status(0.3)
    finally:
        inj.close()
    if args.json:
        print(json.dumps({"rig": rig, "t": time.time(), "faults": rows, "plant_status": plant}, indent=1, default=str))
    else:
        print(format_status(rows, plant, rig, inj.catalogue, time.time()))
    return 0
