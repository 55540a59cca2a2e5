"""``rig cmd setpoint|law|fhat ...``: authenticated operator commands to the core (MON_CMD).

    rig cmd setpoint --pi-t +1.85% [--nh 0%]    setpoint changes from design, in %
    rig cmd law smc                              control law: lqr, smc, ca or asmc
    rig cmd fhat A8=0.4                          fix the effectiveness estimate of one actuator
    rig cmd fhat observer                        use the sliding-mode observer's estimate again

Each command is one MON_CMD frame signed with the rig's key (SecOC style: a freshness value and
a truncated MAC, see :mod:`rig.secoc`). The core answers in CORE_STATUS: CMD_SEQ is the low
4 bits of the freshness of the last command it processed, CMD_RESULT what it made of it. The
command prints ``accepted`` (exit 0) or ``refused: REASON`` (exit 1); no answer within
``--timeout`` is ``error: no answer from the core in 1.0 s (is the rig up?)`` (exit 2).
"""

from __future__ import annotations

import argparse
import difflib
import math
import sys
from dataclasses import dataclass
from typing import Any

from rig.cli import _buses
from rig.errors import NodeTimeout, UsageError

ACTUATORS = ("wf", "a8", "a125")


def add_subparser(sub) -> None:
    p = sub.add_parser("cmd", help="send an authenticated command to the core and report its answer",
                       description=__doc__.split("\n\n")[0], epilog="\n\n".join(__doc__.split("\n\n")[1:]),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    s = p.add_subparsers(dest="what", metavar="COMMAND", required=True, parser_class=type(p))

    def common(q):
        q.add_argument("--timeout", type=float, default=1.0, metavar="S", help="wait this long for the answer (default 1 s)")
        q.add_argument("--bus", metavar="BUS", help="bus to send on (default: the bus whose DBC has MON_CMD)")
        _buses.add_rig_args(q)
        q.set_defaults(func=run)

    sp = s.add_parser("setpoint", help="setpoint changes from design in %%: --pi-t +1.85%% --nh 0%%")
    sp.add_argument("--pi-t", dest="pi_t", metavar="PCT", help="turbine pressure ratio change, e.g. +1.85%%")
    sp.add_argument("--nh", dest="nh", metavar="PCT", help="high-pressure spool speed change, e.g. 0%%")
    common(sp)
    lp = s.add_parser("law", help="switch the control law: lqr, smc, ca, asmc")
    lp.add_argument("law", metavar="LAW")
    common(lp)
    fp = s.add_parser("fhat", help="effectiveness estimate: ACT=VALUE (wf, a8, a125) or 'observer'")
    fp.add_argument("spec", metavar="ACT=VALUE|observer")
    common(fp)


def _pct(text: str, opt: str) -> float:
    t = text.strip()
    if t.endswith("%"):
        t = t[:-1]
    try:
        v = float(t)
    except ValueError:
        raise UsageError(f"rig cmd setpoint: {opt}: expected a percentage like +1.85%, got {text!r}") from None
    if v != v or v in (float("inf"), float("-inf")):
        raise UsageError(f"rig cmd setpoint: {opt}: expected a finite percentage, got {text!r}")
    return v


def _in_range(msg, sig_name: str, v: float, what: str, unit: str = "") -> None:
    sig = msg.get_signal_by_name(sig_name)
    lo, hi = sig.minimum, sig.maximum
    if lo is not None and hi is not None and not lo - 1e-9 <= v <= hi + 1e-9:
        raise UsageError(f"rig cmd {what}: expected {lo:g} .. {hi:g}{unit}, got {v:g}{unit}")


def _choices(msg, sig_name: str) -> dict[str, int]:
    sig = msg.get_signal_by_name(sig_name)
    return {str(name): int(code) for code, name in (sig.choices or {}).items()}


def build_signals(args, msg) -> dict[str, float]:
    """MON_CMD signals for the parsed command (range-checked against the DBC)."""
    cmds = _choices(msg, "CMD")
    if args.what == "setpoint":
        if args.pi_t is None and args.nh is None:
            raise UsageError("rig cmd setpoint: give --pi-t and/or --nh (e.g. --pi-t +1.85%)")
        pi_t = _pct(args.pi_t, "--pi-t") if args.pi_t is not None else 0.0
        nh = _pct(args.nh, "--nh") if args.nh is not None else 0.0
        _in_range(msg, "SP_PI_T_DPCT", pi_t, "setpoint: --pi-t", " %")
        _in_range(msg, "SP_NH_DPCT", nh, "setpoint: --nh", " %")
        return {"CMD": cmds["setpoint"], "SP_PI_T_DPCT": pi_t, "SP_NH_DPCT": nh}
    if args.what == "law":
        laws = _choices(msg, "LAW")
        name = args.law.strip().lower()
        if name not in laws:
            close = difflib.get_close_matches(name, list(laws), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise UsageError(f"rig cmd law: unknown law {args.law!r}; expected one of {', '.join(sorted(laws))}{hint}")
        return {"CMD": cmds["law"], "LAW": laws[name]}
    # fhat
    spec = args.spec.strip()
    acts = _choices(msg, "FHAT_ACT")
    if spec.lower() == "observer":
        return {"CMD": cmds["fhat"], "FHAT_OBSERVER": 1, "FHAT_ACT": 0, "FHAT_VALUE": 0.0}
    act, sep, val = spec.partition("=")
    act = act.strip().lower()
    if not sep:
        close = difflib.get_close_matches(spec.lower(), ["observer"] + [f"{a}=" for a in acts], n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise UsageError(f"rig cmd fhat: expected ACT=VALUE ({', '.join(acts)}) or 'observer', got {spec!r}{hint}")
    if act not in acts:
        close = difflib.get_close_matches(act, list(acts), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise UsageError(f"rig cmd fhat: unknown actuator {act!r}; expected one of {', '.join(acts)}{hint}")
    try:
        v = float(val)
    except ValueError:
        raise UsageError(f"rig cmd fhat: {act}: expected an effectiveness like 0.4, got {val!r}") from None
    _in_range(msg, "FHAT_VALUE", v, f"fhat: {act}")
    return {"CMD": cmds["fhat"], "FHAT_OBSERVER": 0, "FHAT_ACT": acts[act], "FHAT_VALUE": v}


def run(args) -> int:
    return _buses.command(f"rig cmd {args.what}")(_run)(args)


@dataclass(frozen=True)
class _Command:
    """The command ready to send: the bus, its codec and the signals."""

    target: Any
    codec: Any
    signals: dict[str, float]


def _check_timeout(args) -> None:
    if not (args.timeout > 0 and math.isfinite(args.timeout) and args.timeout <= 3600):
        raise UsageError(f"rig cmd {args.what}: --timeout: expected seconds > 0 (at most 3600), got {args.timeout:g}")


def _find_target(args, cfg, rig):
    """The bus given with --bus, else the first configured bus whose DBC has MON_CMD."""
    from rig.dbc import Codec

    if args.bus:
        target = _buses.resolve(args.bus, cfg, rig)
    else:
        target = None
        for name, b in cfg.bus.items():
            if Codec(b.dbc_path, name).has("MON_CMD"):
                target = _buses.resolve(name, cfg, rig)
                break
        if target is None:
            raise UsageError(f"rig cmd {args.what}: no configured bus has MON_CMD in its DBC")
    if target.dbc_path is None:
        raise UsageError(f"rig cmd {args.what}: no DBC for {target.shown}")
    return target


def _prepare(args, cfg, rig) -> _Command:
    """Resolve the bus, build and check the signals, check the rig is up."""
    from rig.dbc import Codec

    target = _find_target(args, cfg, rig)
    codec = Codec(target.dbc_path, target.bus)
    signals = build_signals(args, codec.message("MON_CMD"))
    codec.encoder("MON_CMD", signals)  # check the signal names now
    _buses.check_up(target, cfg.rig.run_root)
    return _Command(target=target, codec=codec, signals=signals)


def _run(args) -> int:
    """Send through :class:`rig.opcmd.CommandChannel` (what the live console sends through too)."""
    from rig import paths
    from rig import profile as _profile
    from rig.opcmd import CommandChannel, SendFailed, answer_filters

    _check_timeout(args)
    cfg, rig = _buses.load(args)
    cmd = _prepare(args, cfg, rig)
    run_dir = paths.run_dir(rig, cfg.rig.run_root)
    answer = _profile.load().commands.answer
    bus = _buses.open_target(cmd.target, can_filters=answer_filters(cmd.codec, answer))
    try:
        with CommandChannel(cmd.codec, bus, run_dir, "MON_CMD", answer) as ch:
            got = ch.send(cmd.signals, args.timeout)
    except SendFailed as exc:
        from rig.errors import BusError

        raise BusError(f"rig cmd {args.what}: {cmd.target.describe()}: MON_CMD not sent: {exc.reason}") from None
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    finally:
        _buses.close_all([bus])
    if got is None:
        raise NodeTimeout(f"no answer from the core in {args.timeout:.1f} s (is the rig up?)")
    if got.accepted:
        print("accepted")
        return 0
    print(f"refused: {got.name}")
    return 1
