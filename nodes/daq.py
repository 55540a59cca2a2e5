"""Data-acquisition nodes: raw harness counts -> validated, filtered engineering values.

Two roles, one class (:class:`DaqNode`, ``args = { role = ... }`` in ``[nodes.NAME]``):

``spool`` (daq1)
    HS_SPEED.NH_FREQ_RAW -> n_h in % of design -> DAQ_SPOOL (NH_PCT, NH_VALID, NH_STATUS,
    SAMPLE_SEQ = the HS_SPEED COUNTER used).
``gaspath`` (daq2)
    HS_PRESS.P_HI_RAW / P_LO_RAW -> p_in, p_out (kPa) -> pi_t = p_in / p_out, and
    HS_SPEED.TC_RAW -> gas temperature (K) -> DAQ_GASPATH (PI_T, PI_T_VALID, PI_T_STATUS,
    P_IN_KPA, T_GAS_K, SAMPLE_SEQ = the HS_PRESS COUNTER used).

Counts are converted with the rig's one calibration, :mod:`nodes.calibration` (the plant uses the
same objects the other way), never with constants of this module.

Validation, per sample and channel, in this order (the first that fails names the status):

- **open / short**: a raw count at the ADC's top rail (an open input floats to full scale) is
  ``open``; at or below ``[daq].short_counts`` it is ``short`` (0 V);
- **range**: the engineering value outside the channel's ``range``;
- **rate**: the change from the previous sample faster than ``max_rate_per_s``;
- **stale**: no new harness frame (a frame whose alive COUNTER does not advance is not new)
  for ``stale_ms``; staleness needs no confirmation.

A failed sample is never used. A failure that lasts less than ``confirm_ms`` is bridged: the
last good (filtered) value stays published, VALID stays 1 and the status is ``filtered``. A
failure that lasts ``confirm_ms`` is confirmed: VALID 0 and the status names it. The channel
comes back after ``recover_ms`` of good samples, its filter restarting at the new value. At start
the status is ``init`` (VALID 0) until ``recover_ms`` of good samples have been seen. Good
samples pass a first-order low-pass with time constant ``filter_tau_ms`` (0 = none).

P_IN_KPA and T_GAS_K have no validity bit on the bus: an unconfirmed failure holds the last good
value, a confirmed one publishes 0 (no real pressure or temperature reads 0).

COUNTER and CRC of the DCS frames are filled by the runtime; the node returns its frame every
step and the runtime sends the latest in the message's window.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any
from collections.abc import Sequence

import numpy as np

from nodes.calibration import HarnessCalibration
from rig.config import NON_NEGATIVE, POSITIVE, num
from rig.errors import ConfigError
from rig.node import Node, Rx, Tx

#: Status codes of NH_STATUS / PI_T_STATUS (VAL_ tables in dbc/dcs.dbc).
STATUS_CODES = {"ok": 0, "range": 1, "rate": 2, "open": 3, "short": 4, "stale": 5, "init": 6, "filtered": 7}
ROLES = ("spool", "gaspath")


def _range_ok(v) -> bool:
    return len(v) == 2 and all(math.isfinite(x) for x in v) and v[0] < v[1]


@dataclass(frozen=True)
class ChannelParams:
    """``[daq.CHANNEL]``: plausibility limits and filter of one measured quantity.

    All values are in the channel's engineering unit (n_h: % of design; p_hi, p_lo: kPa;
    pi_t: ratio; t_gas: K).
    """

    #: Plausible values, [low, high].
    range: list[float] = num(check=_range_ok, expect="[low, high] with low < high")
    #: Fastest plausible change, units per second (from one sample to the next).
    max_rate_per_s: float = num(**POSITIVE)
    #: First-order low-pass time constant of good samples, ms (0 = no filter).
    filter_tau_ms: float = num(0.0, **NON_NEGATIVE)


@dataclass(frozen=True)
class DaqParams:
    """``[daq]``: validation timing shared by the DAQ nodes, and one table per channel."""

    #: No new harness frame for this long: the channel is stale, ms.
    stale_ms: float = num(10.0, **POSITIVE)
    #: A check must fail this long before VALID drops, ms (shorter failures are bridged).
    confirm_ms: float = num(10.0, **NON_NEGATIVE)
    #: Good samples needed to leave a confirmed failure (and init), ms.
    recover_ms: float = num(20.0, **NON_NEGATIVE)
    #: A raw count at or below this reads as a short to ground (0 V) — sensor channels only.
    short_counts: int = num(0, check=lambda v: 0 <= v < 65535, expect="an integer 0..65534")
    nh: ChannelParams = field(default_factory=lambda: ChannelParams([40.0, 115.0], 300.0, 4.0))
    p_hi: ChannelParams = field(default_factory=lambda: ChannelParams([200.0, 2200.0], 20000.0, 4.0))
    p_lo: ChannelParams = field(default_factory=lambda: ChannelParams([50.0, 550.0], 5000.0, 4.0))
    pi_t: ChannelParams = field(default_factory=lambda: ChannelParams([1.5, 8.0], 50.0, 4.0))
    t_gas: ChannelParams = field(default_factory=lambda: ChannelParams([400.0, 1400.0], 2000.0, 0.0))


class ChannelCheck:
    """Validation state of one channel (see the module docstring), with time as an input.

    Sample times (``sample``) are the frames' bus timestamps; staleness (``age``) is judged on
    the node's own step clock, against the step at which the last sample arrived.

    Parameters
    ----------
    name : str
    p : ChannelParams
    confirm_s, recover_s : float
        Confirmation and recovery times, s.

    Examples
    --------
    >>> c = ChannelCheck("nh", ChannelParams([40.0, 115.0], 300.0, 0.0), 0.01, 0.004)
    >>> for k in range(4):
    ...     _ = c.sample(k * 0.002, "ok", 100.0)
    >>> c.valid, c.status, c.value
    (True, 'ok', 100.0)
    >>> c.sample(0.008, "ok", 130.0)     # out of range: bridged, not yet confirmed
    'range'
    >>> c.valid, c.status, c.value
    (True, 'filtered', 100.0)
    """

    __slots__ = ("name", "p", "lo", "hi", "max_rate", "tau_s", "confirm_s", "recover_s", "value", "valid",
                 "status", "fault", "bad_since", "good_since", "prev_t", "prev_v", "last_good_t", "seen_t",
                 "counts", "confirmed")

    def __init__(self, name: str, p: ChannelParams, confirm_s: float, recover_s: float):
        self.name = name
        self.p = p
        self.lo, self.hi = float(p.range[0]), float(p.range[1])
        self.max_rate = float(p.max_rate_per_s)
        self.tau_s = p.filter_tau_ms * 1e-3
        self.confirm_s = confirm_s
        self.recover_s = recover_s
        self.value = 0.0  #: published (filtered) value; meaningful while valid
        self.valid = False
        self.status = "init"
        self.fault = "init"  #: the confirmed fault, "" when none
        self.bad_since: float | None = None
        self.good_since: float | None = None
        self.prev_t: float | None = None  #: rate reference: the last in-range sample
        self.prev_v = 0.0
        self.last_good_t: float | None = None
        self.seen_t: float | None = None  #: step time of the last sample
        self.counts = {k: 0 for k in STATUS_CODES if k not in ("ok", "init", "filtered")}
        self.confirmed = 0

    def sample(self, t: float, code: str, value: float) -> str:
        """Account one new sample taken at ``t``.

        ``code`` is the result of the electrical checks ("ok", "open", "short") or a failure
        inherited from an input channel ("range", "rate"); when "ok", the channel's own range
        and rate checks run. Returns the code of this sample.
        """
        if code == "ok":
            if not (self.lo <= value <= self.hi):  # also NaN
                code = "range"
            else:
                pt = self.prev_t
                if pt is not None and t > pt and abs(value - self.prev_v) > self.max_rate * (t - pt):
                    code = "rate"
                self.prev_t, self.prev_v = t, value
        elif code in ("open", "short"):
            self.prev_t = None  # no rate reference across an electrical fault
        if code == "ok":
            self.bad_since = None
            if self.fault:
                if self.good_since is None:
                    self.good_since = t
                if t - self.good_since < self.recover_s - 1e-9:
                    return code
                self.fault = ""
                self.good_since = None
                self.value = value
            elif self.tau_s > 0.0 and self.last_good_t is not None and t > self.last_good_t:
                self.value += (1.0 - math.exp(-(t - self.last_good_t) / self.tau_s)) * (value - self.value)
            else:
                self.value = value
            self.last_good_t = t
            self.valid, self.status = True, "ok"
            return code
        self.counts[code] += 1
        self.good_since = None
        if self.fault:
            self.fault = self.status = code
            return code
        if self.bad_since is None:
            self.bad_since = t
        if t - self.bad_since >= self.confirm_s - 1e-9:
            self._confirm(code)
        else:
            self.status = "filtered"
        return code

    def _confirm(self, code: str) -> None:
        self.fault = self.status = code
        self.valid = False
        self.confirmed += 1
        self.bad_since = None
        self.good_since = None

    def seen(self, t: float) -> None:
        """A new sample with receive time ``t`` (its bus timestamp: staleness is the age of the
        newest sample, however many of them one step takes in)."""
        if self.seen_t is None or t > self.seen_t:
            self.seen_t = t

    def age(self, t_step: float, stale_s: float) -> None:
        """Staleness at step time ``t_step``: no sample for ``stale_s`` confirms "stale" at once."""
        st = self.seen_t
        if st is not None and t_step - st > stale_s + 1e-9 and self.fault != "stale":
            self.counts["stale"] += 1
            self._confirm("stale")
            self.prev_t = None

    def status_dict(self) -> dict[str, Any]:
        return {"valid": self.valid, "status": self.status, "value": self.value, "faults": dict(self.counts),
                "confirmed": self.confirmed}


@lru_cache(maxsize=4)
def _tc_table(tc) -> tuple[float, ...]:
    """The thermocouple calibration evaluated at every count, K.

    The type K inverse is a Newton solve (about 80 us a call): the shared calibration is
    evaluated once per count here, not at every sample.
    """
    return tuple(float(v) for v in tc.to_eng(np.arange(tc.adc.rail + 1)))


class _Frame:
    """Freshness of one harness message: its last COUNTER and receive time."""

    __slots__ = ("name", "counter", "t", "frames", "repeats", "bad")

    def __init__(self, name: str):
        self.name = name
        self.counter: int | None = None
        self.t: float | None = None
        self.frames = 0
        self.repeats = 0
        self.bad = 0

    def accept(self, rx: Rx) -> bool:
        """True for a new, intact frame (alive counter advanced)."""
        if rx.status != "ok":
            self.bad += 1
            return False
        c = int(rx.signals.get("COUNTER", -1))
        if c == self.counter:
            self.repeats += 1
            return False
        self.counter, self.t = c, rx.t
        self.frames += 1
        return True


class DaqNode(Node):
    """A data-acquisition node (see the module docstring).

    Parameters
    ----------
    name : str
        Node name.
    cfg : RigConfig
        Needs [plant] (calibration) and [daq].
    role : str
        ``"spool"`` or ``"gaspath"``.
    """

    def __init__(self, name: str, cfg, role: str = "spool", *, cal: HarnessCalibration | None = None,
                 params: DaqParams | None = None):
        if role not in ROLES:
            raise ConfigError(f"nodes.{name}.args.role: expected one of {', '.join(map(repr, ROLES))}, got {role!r}")
        self.name = name
        self.role = role
        self.cal = cal if cal is not None else HarnessCalibration.from_config(cfg)
        p = params if params is not None else getattr(cfg, "daq", None) or DaqParams()
        self.p = p
        self.stale_s = p.stale_ms * 1e-3
        cs, rs = p.confirm_ms * 1e-3, p.recover_ms * 1e-3
        self.short = int(p.short_counts)
        if role == "spool":
            self.subscriptions = {"harness": ["HS_SPEED"]}
            self.speed = _Frame("HS_SPEED")
            self.nh = ChannelCheck("nh", p.nh, cs, rs)
            self.channels = {"nh": self.nh}
            self._nh_rail = self.cal.nh.adc.rail
        else:
            self.subscriptions = {"harness": ["HS_PRESS", "HS_SPEED"]}
            self.press = _Frame("HS_PRESS")
            self.speed = _Frame("HS_SPEED")
            self.p_hi = ChannelCheck("p_hi", p.p_hi, cs, rs)
            self.p_lo = ChannelCheck("p_lo", p.p_lo, cs, rs)
            self.pi_t = ChannelCheck("pi_t", p.pi_t, cs, rs)
            self.t_gas = ChannelCheck("t_gas", p.t_gas, cs, rs)
            self.channels = {"pi_t": self.pi_t, "p_hi": self.p_hi, "p_lo": self.p_lo, "t_gas": self.t_gas}
            self._hi_rail = self.cal.p_hi.adc.rail
            self._lo_rail = self.cal.p_lo.adc.rail
            self._tc_rail = self.cal.tc.adc.rail
            self._tc_table = _tc_table(self.cal.tc)
        self.seq = 0
        self.steps = 0

    @classmethod
    def from_config(cls, name: str, cfg, **args: Any) -> DaqNode:
        unknown = set(args) - {"role"}
        if unknown:
            raise ConfigError(f"nodes.{name}.args: unknown key {sorted(unknown)[0]!r} (known keys: role)")
        return cls(name, cfg, **args)

    # ------------------------------------------------------------------ electrical checks
    def _electrical(self, raw: int, rail: int) -> str:
        if raw >= rail:
            return "open"
        if raw <= self.short:
            return "short"
        return "ok"

    # ------------------------------------------------------------------ the step
    def step(self, t: float, inputs: Sequence[Rx]) -> list[Tx]:
        if self.steps == 0:
            for c in self.channels.values():
                c.seen(t)  # staleness counts from the node's start
        self.steps += 1
        if self.role == "spool":
            return self._step_spool(t, inputs)
        return self._step_gaspath(t, inputs)

    def _step_spool(self, t: float, inputs: Sequence[Rx]) -> list[Tx]:
        nh = self.nh
        for rx in inputs:
            if rx.name == "HS_SPEED" and self.speed.accept(rx):
                raw = int(rx.signals["NH_FREQ_RAW"])
                code = self._electrical(raw, self._nh_rail)
                nh.sample(rx.t, code, self.cal.nh.to_eng(raw) if code == "ok" else math.nan)
                nh.seen(rx.t)
                self.seq = self.speed.counter & 0xFF
        nh.age(t, self.stale_s)
        return [Tx("DAQ_SPOOL", {
            "NH_VALID": 1 if nh.valid else 0,
            "NH_STATUS": STATUS_CODES[nh.status],
            "NH_PCT": nh.value if nh.valid else 0.0,
            "SAMPLE_SEQ": self.seq,
        })]

    def _step_gaspath(self, t: float, inputs: Sequence[Rx]) -> list[Tx]:
        cal = self.cal
        for rx in inputs:
            if rx.name == "HS_PRESS" and self.press.accept(rx):
                sig = rx.signals
                hi, lo = int(sig["P_HI_RAW"]), int(sig["P_LO_RAW"])
                ch = self._electrical(hi, self._hi_rail)
                cl = self._electrical(lo, self._lo_rail)
                p_hi = cal.p_hi.to_eng(hi) if ch == "ok" else math.nan
                p_lo = cal.p_lo.to_eng(lo) if cl == "ok" else math.nan
                ch = self.p_hi.sample(rx.t, ch, p_hi)
                cl = self.p_lo.sample(rx.t, cl, p_lo)
                # pi_t inherits the first failure of its inputs, else runs its own checks
                code = ch if ch != "ok" else cl
                self.pi_t.sample(rx.t, code, p_hi / p_lo if code == "ok" else math.nan)
                for c in (self.p_hi, self.p_lo, self.pi_t):
                    c.seen(rx.t)
                self.seq = self.press.counter & 0xFF
            elif rx.name == "HS_SPEED" and self.speed.accept(rx):
                raw = int(rx.signals["TC_RAW"])
                code = self._electrical(raw, self._tc_rail)
                self.t_gas.sample(rx.t, code, self._tc_table[raw] if code == "ok" else math.nan)
                self.t_gas.seen(rx.t)
        for c in (self.pi_t, self.p_hi, self.p_lo, self.t_gas):
            c.age(t, self.stale_s)
        pi = self.pi_t
        return [Tx("DAQ_GASPATH", {
            "PI_T_VALID": 1 if pi.valid else 0,
            "PI_T_STATUS": STATUS_CODES[pi.status],
            "PI_T": pi.value if pi.valid else 0.0,
            "P_IN_KPA": self.p_hi.value if self.p_hi.valid else 0.0,
            "T_GAS_K": self.t_gas.value if self.t_gas.valid else 0.0,
            "SAMPLE_SEQ": self.seq,
        })]

    # ------------------------------------------------------------------ status
    def status(self) -> dict[str, Any]:
        frames = [self.speed] + ([self.press] if self.role == "gaspath" else [])
        return {
            "role": self.role,
            "channels": {k: c.status_dict() for k, c in self.channels.items()},
            "frames": {f.name: {"frames": f.frames, "repeats": f.repeats, "bad": f.bad, "counter": f.counter}
                       for f in frames},
            "sample_seq": self.seq,
        }
