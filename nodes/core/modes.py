"""``[core]`` of config/rig.toml and the core node's command gate and mode logic.

The core control node takes operator commands from MON_CMD (authenticated, event-triggered).
Before a command changes anything it passes the gate, in this order:

1. **Authentication** (checked by the runtime, :mod:`rig.secoc`): ``Rx.status`` "auth" is
   answered ``bad_mac``, "replay" ``replay``, "stale" ``stale``.
2. **Kind**: CMD must be 1 setpoint, 2 law or 3 fhat, else ``unknown``.
3. **Value**: a law code outside the VAL_ table, an F-hat for an actuator that does not exist,
   the observer for an actuator it does not reconstruct, an F-hat value outside
   [fhat_min, 1], or a value the controller refuses when it is applied (F-hat 0 where the
   allocation needs F-hat^-1) is ``bad_value``.
4. **Mode**: a law or F-hat change while the core holds its demand (``degraded_hold``) is
   ``busy``: the change could not be made bumpless against a frozen controller.
5. **Envelope**: a setpoint outside ``[core].sp_*_dpct_range`` is ``envelope``.
6. **Rate**: a setpoint that moves either value by more than ``max_sp_step_dpct`` in one
   command, or any command that follows the last accepted one of its kind by less than
   ``min_cmd_interval_ms``, is ``rate_limited``.

Otherwise it is ``accepted``. Every processed command is answered in CORE_STATUS with
``CMD_SEQ`` (the low 4 bits of its FRESHNESS) and ``CMD_RESULT`` (the DBC VAL_ table); each
refusal counts in ``REFUSALS`` (modulo 256 on the wire). Answers queue: each one stays in
CORE_STATUS at least ``answer_hold_ms`` so that every answer is transmitted at least once even
when several commands arrive within one CORE_STATUS period.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any
from collections.abc import Callable, Mapping, Sequence

from rig.config import POSITIVE, num
from rig.errors import DbcError, RigError


def _range_ok(v) -> bool:
    return len(v) == 2 and all(math.isfinite(x) for x in v) and v[0] <= 0.0 <= v[1]


@dataclass(frozen=True)
class CoreParams:
    """``[core]``: the core node's command envelope, rate limits and degraded-mode rules.

    Law, F-hat and the design model are in ``[controller]``; design values in ``[plant]``.
    """

    #: Allowed n_h setpoint, % change from design, [min, max] (must contain 0).
    sp_nh_dpct_range: list[float] = num([-2.0, 2.0], check=_range_ok, expect="[min, max] with min <= 0 <= max")
    #: Allowed pi_t setpoint, % change from design, [min, max] (must contain 0).
    sp_pi_t_dpct_range: list[float] = num([-5.0, 5.0], check=_range_ok, expect="[min, max] with min <= 0 <= max")
    #: Largest change of either setpoint in one command, % of design.
    max_sp_step_dpct: float = num(2.0, **POSITIVE)
    #: Shortest time between two accepted commands of one kind (setpoint, law, fhat), ms.
    min_cmd_interval_ms: float = num(200.0, check=lambda v: v >= 0, expect="a number >= 0")
    #: Each answer stays in CORE_STATUS at least this long, ms (>= one CORE_STATUS period).
    answer_hold_ms: float = num(20.0, **POSITIVE)
    #: Answers waiting beyond this many are dropped (oldest first) and counted.
    answer_queue: int = num(16, **POSITIVE)
    #: A DAQ message (DAQ_SPOOL, DAQ_GASPATH) not received intact for this long is missing, ms.
    sensor_timeout_ms: float = num(30.0, **POSITIVE)
    #: After invalid or missing sensor data, every needed value must be valid this long before
    #: the core leaves degraded_hold, ms.
    recover_ms: float = num(100.0, check=lambda v: v >= 0, expect="a number >= 0")
    #: An ACT_*_STATUS not received intact for this long is missing, ms. The core needs all three
    #: for its bumpless start.
    act_timeout_ms: float = num(50.0, **POSITIVE)
    #: After the start, an ACT_*_STATUS missing this long (a dead or stopped actuator node) puts
    #: the core in degraded_hold until it is back, ms. Longer than act_timeout_ms: the law does
    #: not need the positions, and a few slots lost on a loaded machine must not freeze it.
    act_hold_ms: float = num(250.0, **POSITIVE)
    #: Actuator health codes (DBC VAL_ names of ACT_*_STATUS.HEALTH) under which the core also
    #: holds its demand (empty: actuator faults are left to the fault-tolerant law).
    hold_on_health: list[str] = num([])
    #: Control law period, ms: the law runs every this many ms of node time (the node's step
    #: period is the finest); CORE_DEMAND carries the latest result.
    control_period_ms: float = num(2.0, **POSITIVE)
    #: Bumpless-transfer bound: the largest change of any demand, % of its design value, from one
    #: CORE_DEMAND to the next across a start (a restart after a crash included) or a return from
    #: degraded_hold. The core counts every control update within restart_watch_s of such a
    #: transition (until the next setpoint command) that moves a demand by more than this
    #: (status "bumps", "transfer_step_pct").
    max_restart_step_pct: float = num(1.0, **POSITIVE)
    #: How long after a start or a return from degraded_hold the demand steps are watched, s.
    restart_watch_s: float = num(2.0, **POSITIVE)

    def _check(self, where) -> None:
        if self.act_hold_ms < self.act_timeout_ms:
            raise where.child("act_hold_ms").error(f"at least act_timeout_ms = {self.act_timeout_ms:g}", self.act_hold_ms)
        known = ("tracking_error", "lock_in_place", "hard_over", "lvdt_fault", "demand_lost_hold", "safe_position")
        for i, h in enumerate(self.hold_on_health):
            if h not in known:
                raise where.child("hold_on_health").child(i).error("one of " + ", ".join(known), h)


def dbc_choices(codec, message: str, signal: str, required: Sequence[str] = ()) -> dict[str, int]:
    """A signal's VAL_ table as ``{name: code}``; DbcError when a required name is missing."""
    sig = codec.message(message).get_signal_by_name(signal)
    table = {str(v): int(k) for k, v in (sig.choices or {}).items()}
    missing = [r for r in required if r not in table]
    if missing:
        raise DbcError(f"{codec.path.name}: {message}.{signal}: VAL_ table lacks {', '.join(missing)}; has {', '.join(table)}")
    return table


CMD_RESULTS = ("none", "accepted", "rate_limited", "envelope", "bad_mac", "replay", "stale", "unknown",
               "bad_value", "busy")
MODES = ("init", "normal", "degraded_hold", "manual")
CMD_KINDS = {1: "setpoint", 2: "law", 3: "fhat"}
_AUTH_RESULT = {"auth": "bad_mac", "replay": "replay", "stale": "stale"}


@dataclass(frozen=True)
class Command:
    """An accepted MON_CMD: its kind and arguments."""

    kind: str  #: "setpoint" | "law" | "fhat"
    seq: int  #: low 4 bits of FRESHNESS
    sp_nh_dpct: float = 0.0
    sp_pi_t_dpct: float = 0.0
    law: str = ""
    actuator: int = -1  #: index into the controller inputs
    observer: bool = False
    fhat: float = 1.0


class CommandGate:
    """MON_CMD admission and the CORE_STATUS answer queue.

    Parameters
    ----------
    params : CoreParams
    laws : sequence of str
        Law names by MON_CMD LAW code (from the DBC VAL_ table).
    inputs : sequence of str
        Controller input names (``wf``, ``a8``, ``a125``) by FHAT_ACT code.
    observed : sequence of str
        Inputs whose effectiveness the observer reconstructs.
    fhat_min : float
        Smallest F-hat value a command may set.
    result_codes : mapping
        CMD_RESULT name -> code (DBC VAL_ table).

    Examples
    --------
    >>> from nodes.core.modes import CoreParams, CommandGate, CMD_RESULTS
    >>> g = CommandGate(CoreParams(), ["lqr", "smc", "ca", "asmc"], ["wf", "a8", "a125"], ["a8"], 0.05,
    ...                 {n: i for i, n in enumerate(CMD_RESULTS)})
    >>> res, cmd = g.admit(1.0, "ok", {"CMD": 1, "SP_NH_DPCT": 0.0, "SP_PI_T_DPCT": 1.85, "FRESHNESS": 0x27},
    ...                    mode="normal", sp=(0.0, 0.0))
    >>> res, cmd.sp_pi_t_dpct, cmd.seq
    ('accepted', 1.85, 7)
    >>> g.admit(1.05, "ok", {"CMD": 1, "SP_NH_DPCT": 0.0, "SP_PI_T_DPCT": 9.0, "FRESHNESS": 0x28},
    ...         mode="normal", sp=(0.0, 1.85))[0]
    'envelope'
    """

    def __init__(self, params: CoreParams, laws: Sequence[str], inputs: Sequence[str], observed: Sequence[str],
                 fhat_min: float, result_codes: Mapping[str, int]):
        self.p = params
        self.laws = {i: n for i, n in enumerate(laws)} if not isinstance(laws, Mapping) else dict(laws)
        self.inputs = list(inputs)
        self.observed = set(observed)
        self.fhat_min = float(fhat_min)
        self.codes = dict(result_codes)
        self.last_accepted_t: dict[str, float] = {}
        self.answers: deque[tuple[int, str]] = deque()
        self.shown: tuple[int, str] = (0, "none")
        self.shown_t = -math.inf
        self.refusals = 0
        self.dropped_answers = 0
        self.results = {r: 0 for r in CMD_RESULTS}
        self.last: dict[str, Any] = {}
        self.last_error = ""

    # ------------------------------------------------------------------ admission
    def admit(self, t: float, status: str, signals: Mapping[str, float], *, mode: str,
              sp: tuple[float, float], apply: Callable[[Command], None] | None = None) -> tuple[str, Command | None]:
        """Check one MON_CMD, carry it out with ``apply`` and queue its answer.

        ``apply(cmd)`` is called for an accepted command; if it raises :class:`rig.errors.RigError`
        (the controller refused the value) the answer is ``bad_value``. Never raises.
        Returns (result name, the accepted Command or None).
        """
        seq = int(signals.get("FRESHNESS", 0)) & 0xF
        result, cmd = self._check(t, status, signals, seq, mode, sp)
        if result == "accepted" and apply is not None:
            try:
                apply(cmd)
            except RigError as exc:
                result, cmd = "bad_value", None
                self.last_error = str(exc)
        if result == "accepted":
            self.last_accepted_t[cmd.kind] = t
        else:
            self.refusals += 1
        self.results[result] = self.results.get(result, 0) + 1
        self.last = {"t": t, "seq": seq, "result": result, "kind": CMD_KINDS.get(int(signals.get("CMD", 0)), "unknown")}
        if len(self.answers) >= self.p.answer_queue:
            self.answers.popleft()
            self.dropped_answers += 1
        self.answers.append((seq, result))
        return result, cmd

    def _check(self, t, status, s, seq, mode, sp) -> tuple[str, Command | None]:
        if status in _AUTH_RESULT:
            return _AUTH_RESULT[status], None
        if status != "ok":
            return "unknown", None
        kind = CMD_KINDS.get(int(s.get("CMD", 0)))
        if kind is None:
            return "unknown", None
        if kind == "setpoint":
            nh = float(s.get("SP_NH_DPCT", math.nan))
            pit = float(s.get("SP_PI_T_DPCT", math.nan))
            if not (math.isfinite(nh) and math.isfinite(pit)):
                return "bad_value", None
            lo, hi = self.p.sp_nh_dpct_range
            lo2, hi2 = self.p.sp_pi_t_dpct_range
            if not (lo <= nh <= hi and lo2 <= pit <= hi2):
                return "envelope", None
            step = self.p.max_sp_step_dpct + 1e-9
            if abs(nh - sp[0]) > step or abs(pit - sp[1]) > step:
                return "rate_limited", None
            cmd = Command("setpoint", seq, sp_nh_dpct=nh, sp_pi_t_dpct=pit)
        elif kind == "law":
            law = self.laws.get(int(s.get("LAW", -1)))
            if law is None:
                return "bad_value", None
            if mode == "degraded_hold":
                return "busy", None
            cmd = Command("law", seq, law=law)
        else:
            act = int(s.get("FHAT_ACT", -1))
            if not 0 <= act < len(self.inputs):
                return "bad_value", None
            obs = bool(int(s.get("FHAT_OBSERVER", 0)))
            value = float(s.get("FHAT_VALUE", math.nan))
            if obs:
                if self.inputs[act] not in self.observed:
                    return "bad_value", None
            elif not (math.isfinite(value) and self.fhat_min - 1e-9 <= value <= 1.0 + 1e-9):
                return "bad_value", None
            if mode == "degraded_hold":
                return "busy", None
            cmd = Command("fhat", seq, actuator=act, observer=obs, fhat=min(max(value, self.fhat_min), 1.0))
        last = self.last_accepted_t.get(kind)
        if last is not None and (t - last) * 1000.0 < self.p.min_cmd_interval_ms - 1e-9:
            return "rate_limited", None
        return "accepted", cmd

    # ------------------------------------------------------------------ answers
    def answer(self, t: float) -> tuple[int, int]:
        """(CMD_SEQ, CMD_RESULT code) to put in CORE_STATUS at time ``t``."""
        if self.answers and (t - self.shown_t) * 1000.0 >= self.p.answer_hold_ms - 1e-9:
            self.shown = self.answers.popleft()
            self.shown_t = t
        seq, result = self.shown
        return seq, self.codes.get(result, 0)

    def status(self) -> dict[str, Any]:
        return {"refusals": self.refusals, "results": {k: v for k, v in self.results.items() if v},
                "last": dict(self.last), "answers_waiting": len(self.answers), "answers_dropped": self.dropped_answers,
                "last_error": self.last_error}
