"""The TEST_CMD frame (``dbc/dcs.dbc`` and ``dbc/harness.dbc``): the fault commands on the wire.

:func:`encode_request`, :func:`encode_clear`, :func:`encode_clear_all` give signal dictionaries
(without FRESHNESS and MAC, which the sender's codec fills), and :class:`TestCmdDecoder` is the
receive side, which never raises per frame.

The TEST_CMD layout is multiplexed on ``OP``:

======== ======================================= ==============================================
OP       signals                                 meaning
======== ======================================= ==============================================
1 param  PARAM, PARAM_EXP, PARAM_MANT            set one parameter of the next INJECT;
                                                 value = PARAM_MANT * 10^(PARAM_EXP - 8)
2 inject FAULT, TARGET                           insert fault code FAULT on target code TARGET
                                                 with the parameters set since the last INJECT
3 clear  CLR_FAULT, CLR_TARGET                   remove that fault from that target
4 clear_all                                      remove every fault of the receiver
======== ======================================= ==============================================

PARAM ids: 0 value, 1 duration_ms, 2 on_ms, 3 off_ms, 4 value2. The start of a fault commanded by
frame is the moment its INJECT is processed; scenario files and the Python API may give a start.

>>> from rig.faults.catalogue import BUS_FAULTS, BUS_TARGETS, FaultCatalogue
>>> req = FaultCatalogue(BUS_FAULTS, BUS_TARGETS).request("drop", "dcs", 0.4, duration_ms=2000)
>>> [f["OP"] for f in encode_request(req)]
[1, 1, 2]
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any
from collections.abc import Iterable, Mapping

from rig.faults.catalogue import FaultCatalogue, FaultRejected, FaultRequest, FaultSpec, Target, fmt_number
from rig.faults.catalogue import catalogue as default_catalogue

_fmt = fmt_number

#: TEST_CMD OP values (VAL_ table of the DBC).
OP_PARAM, OP_INJECT, OP_CLEAR, OP_CLEAR_ALL = 1, 2, 3, 4
OP_NAMES = {OP_PARAM: "param", OP_INJECT: "inject", OP_CLEAR: "clear", OP_CLEAR_ALL: "clear_all"}
#: TEST_CMD PARAM ids (VAL_ table of the DBC).
PARAM_IDS = {"value": 0, "duration_ms": 1, "on_ms": 2, "off_ms": 3, "value2": 4}
PARAM_NAMES = {v: k for k, v in PARAM_IDS.items()}
#: PARAM_MANT is a signed 12-bit integer, PARAM_EXP 4 bits: value = MANT * 10^(EXP - 8).
MANT_MAX = 2047
EXP_BIAS = 8
EXP_MAX = 15




def encode_param_value(x: float) -> tuple[int, int]:
    """``(PARAM_EXP, PARAM_MANT)`` with MANT * 10^(EXP - 8) closest to ``x`` (finest exponent).

    >>> encode_param_value(0.4)
    (5, 400)
    >>> decode_param_value(*encode_param_value(-1.5e-6))
    -1.5e-06
    """
    if not isinstance(x, (int, float)) or not math.isfinite(x):
        raise FaultRejected("out_of_range", f"TEST_CMD value: expected a finite number, got {x!r}")
    if x == 0:
        return EXP_BIAS, 0
    for exp in range(EXP_MAX + 1):
        mant = round(x / 10.0 ** (exp - EXP_BIAS))
        if abs(mant) <= MANT_MAX:
            return exp, int(mant)
    raise FaultRejected(
        "out_of_range", f"TEST_CMD value: expected |value| <= {MANT_MAX}e{EXP_MAX - EXP_BIAS}, got {_fmt(x)}"
    )


def decode_param_value(exp: int, mant: int) -> float:
    """MANT * 10^(EXP - 8), rounded to the exponent's decimal places."""
    e = int(exp) - EXP_BIAS
    v = int(mant) * 10.0 ** e
    return round(v, -e) if e < 0 else v


def quantise_param_value(x: float) -> float:
    """The value a receiver gets when ``x`` is sent in a PARAM frame."""
    return decode_param_value(*encode_param_value(x))


def encode_request(req: FaultRequest) -> list[dict[str, int]]:
    """TEST_CMD signal dictionaries for ``req``: one PARAM frame per set parameter, then INJECT.

    ``start_s`` is not carried by frames (a frame-commanded fault starts when it is received).
    """
    frames: list[dict[str, int]] = []
    items = [("value", req.value), ("value2", req.value2), ("duration_ms", req.duration_ms or None),
             ("on_ms", req.on_ms), ("off_ms", req.off_ms)]
    for name, v in items:
        if v is None:
            continue
        exp, mant = encode_param_value(v)
        frames.append({"OP": OP_PARAM, "PARAM": PARAM_IDS[name], "PARAM_EXP": exp, "PARAM_MANT": mant})
    frames.append({"OP": OP_INJECT, "FAULT": req.fault.code, "TARGET": req.target.code})
    return frames


def encode_clear(fault: FaultSpec, target: Target) -> dict[str, int]:
    """TEST_CMD signals that clear ``fault`` on ``target``."""
    return {"OP": OP_CLEAR, "CLR_FAULT": fault.code, "CLR_TARGET": target.code}


def encode_clear_all() -> dict[str, int]:
    """TEST_CMD signals that clear every fault of the receiver."""
    return {"OP": OP_CLEAR_ALL}


def _as_int(v: Any) -> int | None:
    """A decoded signal as an int (cantools may give a NamedSignalValue, a str or a float)."""
    if v is None:
        return None
    if hasattr(v, "value") and not isinstance(v, (int, float)):
        v = v.value
    if isinstance(v, str):
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    if not math.isfinite(f) or f != int(f):
        return None
    return int(f)


def _op_of(v: Any) -> int | None:
    if isinstance(v, str):
        for code, name in OP_NAMES.items():
            if name == v:
                return code
        return None
    if hasattr(v, "name") and hasattr(v, "value") and not isinstance(v, (int, float)):
        return _as_int(v.value)
    return _as_int(v)


@dataclass
class TestCmdResult:
    """What one TEST_CMD frame meant to the receiver.

    ``op`` is "param", "inject", "clear", "clear_all" or "" (not understood). ``ok`` is False
    with ``reason`` and ``message`` set when the frame is refused. For "inject", ``request``;
    for "clear", ``fault`` and ``target``. ``foreign`` is True for a fault another owner applies
    (the receiver ignores it; its target and parameters are not checked).
    """

    op: str
    ok: bool = True
    request: FaultRequest | None = None
    fault: FaultSpec | None = None
    target: Target | None = None
    reason: str = ""
    message: str = ""
    foreign: bool = False

    @property
    def owner(self) -> str:
        spec = self.request.fault if self.request is not None else self.fault
        return spec.owner if spec is not None else ""


class TestCmdDecoder:
    """Receive side of TEST_CMD: PARAM frames collect, INJECT takes them. Never raises.

    Parameters
    ----------
    catalogue : FaultCatalogue, optional
        Default: :func:`rig.faults.catalogue.catalogue` (the installed profile's).
    param_timeout_s : float
        Parameters older than this at INJECT time are discarded (a sender that died between its
        PARAM frames and its INJECT must not leave them for the next command).
    owners : iterable of str, optional
        The owners whose faults this receiver applies (``{"plant"}``); a known fault of another
        owner gives ``foreign=True`` without checking its target. None: check everything.
    """

    __test__ = False  # not a pytest test class

    def __init__(self, catalogue: FaultCatalogue | None = None, param_timeout_s: float = 1.0,
                 owners: Iterable[str] | None = None):
        self.catalogue = catalogue if catalogue is not None else default_catalogue()
        self.param_timeout_s = param_timeout_s
        self.owners = None if owners is None else frozenset(owners)
        self.pending: dict[str, float] = {}
        self._pending_t: float | None = None
        self.stale_params = 0

    def reset(self) -> None:
        self.pending.clear()
        self._pending_t = None

    def _refuse(self, op: str, reason: str, message: str) -> TestCmdResult:
        return TestCmdResult(op, ok=False, reason=reason, message=message)

    def feed(self, t: float, signals: Mapping[str, Any], status: str = "ok") -> TestCmdResult:
        """Interpret one decoded TEST_CMD at time ``t`` (seconds)."""
        op = _op_of(signals.get("OP"))
        op_name = OP_NAMES.get(op, "") if op is not None else ""
        if status != "ok":
            if op == OP_INJECT:
                self.reset()
            return self._refuse(op_name, "bad_status", f"TEST_CMD refused: frame status {status!r}")
        if op not in OP_NAMES:
            return self._refuse("", "bad_op", f"TEST_CMD: unknown OP {signals.get('OP')!r}, expected 1..4")
        if op == OP_PARAM:
            pid = _as_int(signals.get("PARAM"))
            exp = _as_int(signals.get("PARAM_EXP"))
            mant = _as_int(signals.get("PARAM_MANT"))
            if pid not in PARAM_NAMES:
                return self._refuse("param", "bad_param", f"TEST_CMD: unknown PARAM id {signals.get('PARAM')!r}, expected 0..4")
            if exp is None or mant is None or not 0 <= exp <= EXP_MAX or abs(mant) > MANT_MAX + 1:
                return self._refuse("param", "bad_param", "TEST_CMD: PARAM frame without a valid PARAM_EXP/PARAM_MANT")
            if self._pending_t is not None and t - self._pending_t > self.param_timeout_s:
                self.pending.clear()
                self.stale_params += 1
            self.pending[PARAM_NAMES[pid]] = decode_param_value(exp, mant)
            self._pending_t = t
            return TestCmdResult("param")
        if op == OP_CLEAR_ALL:
            self.reset()
            return TestCmdResult("clear_all")
        if op == OP_CLEAR:
            try:
                fault = self.catalogue.fault_by_code(_as_int(signals.get("CLR_FAULT")))
                if self.owners is not None and fault.owner not in self.owners:
                    return TestCmdResult("clear", fault=fault, foreign=True)
                target = self.catalogue.target(_as_int(signals.get("CLR_TARGET")) or 0)
            except FaultRejected as exc:
                return self._refuse("clear", exc.reason, exc.message)
            if not fault.applies_to(target):
                return self._refuse("clear", "wrong_target", f"clear {fault.name}: not applicable to {target.name}")
            return TestCmdResult("clear", fault=fault, target=target)
        # OP_INJECT
        params = dict(self.pending)
        if self._pending_t is not None and t - self._pending_t > self.param_timeout_s:
            params = {}
            self.stale_params += 1
        self.reset()
        try:
            spec = self.catalogue.fault_by_code(_as_int(signals.get("FAULT")))
            if self.owners is not None and spec.owner not in self.owners:
                return TestCmdResult("inject", fault=spec, foreign=True)
            target = self.catalogue.target(_as_int(signals.get("TARGET")) or 0)
            req = self.catalogue.request(
                spec,
                target,
                params.get("value"),
                params.get("value2"),
                duration_ms=params.get("duration_ms", 0.0),
                on_ms=params.get("on_ms"),
                off_ms=params.get("off_ms"),
            )
        except FaultRejected as exc:
            return self._refuse("inject", exc.reason, exc.message)
        return TestCmdResult("inject", request=req)


__all__ = ["EXP_BIAS", "EXP_MAX", "MANT_MAX", "OP_CLEAR", "OP_CLEAR_ALL", "OP_INJECT", "OP_NAMES", "OP_PARAM", "PARAM_IDS",
           "PARAM_NAMES", "TestCmdDecoder", "TestCmdResult", "decode_param_value", "encode_clear", "encode_clear_all",
           "encode_param_value", "encode_request", "quantise_param_value"]
