"""Fault stamps from the bus: the TEST_CMD frames a recorder sees, decoded, authenticated and
de-duplicated, as recording events (``fault-inject``, ``fault-clear``, ``fault-clear-all``,
``fault-refused``).

Time is an input: :meth:`TestCmdStamper.events` is given each TEST_CMD frame with its time and
returns the events to stamp, so it can be tested without a file.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any
from collections.abc import Mapping

import can

from rig.errors import RigError
from rig.recorder.events import Event

log = logging.getLogger("rig.recorder")

#: The same command seen again within this time (on another bus) is stamped once.
DUPLICATE_S = 2.0


class TestCmdStamper:
    """Turns TEST_CMD frames into fault events.

    Parameters
    ----------
    codecs : mapping of bus name -> rig.dbc.Codec, optional
        Buses whose DBC has a TEST_CMD message are watched.
    run_dir : Path, optional
        The rig's run directory; once it holds the command key, frames are authenticated and
        the events say ``auth=ok`` or the failure (else ``auth=unchecked``).
    catalogue : rig.faults.FaultCatalogue, optional
        To name fault and target codes (default: the rig's catalogue).
    """

    __test__ = False  # not a pytest test class, despite its name

    def __init__(self, codecs: Mapping[str, Any] | None = None, run_dir: Path | None = None, catalogue: Any = None):
        self._tc: dict[str, tuple[Any, int]] = {}
        self._secoc = None
        self._decoders: dict[str, Any] = {}
        self._seen: dict[bytes, float] = {}
        if codecs:
            from rig import faults

            cat = catalogue or faults.CATALOGUE
            for bus, codec in codecs.items():
                if codec.has("TEST_CMD"):
                    self._tc[bus] = (codec, codec.message("TEST_CMD").frame_id)
                    self._decoders[bus] = faults.TestCmdDecoder(cat)
        self._run_dir = Path(run_dir) if run_dir is not None else None
        self._key_warned = False

    def watches(self, bus: str | None, msg: can.Message) -> bool:
        """Is ``msg`` a TEST_CMD frame of a watched bus?"""
        tc = self._tc.get(bus)  # type: ignore[arg-type]
        return tc is not None and msg.arbitration_id == tc[1] and not msg.is_error_frame

    def _load_key(self) -> None:
        """The rig's command key, once its run directory has one (it may appear after we start)."""
        if self._secoc is not None or self._run_dir is None:
            return
        from rig import secoc

        if not (self._run_dir / secoc.KEY_FILE).is_file():
            return
        try:
            self._secoc = secoc.SecOC(secoc.load_or_create_key(self._run_dir))
        except RigError as exc:
            if not self._key_warned:
                self._key_warned = True
                log.warning("recorder: %s; TEST_CMD frames are stamped unauthenticated", exc)

    def events(self, bus: str, msg: can.Message, t: float) -> list[Event]:
        """The events a TEST_CMD frame of ``bus`` at time ``t`` stamps (none for a repeat, or for
        a parameter frame that was taken)."""
        self._load_key()
        codec, _ = self._tc[bus]
        data = bytes(msg.data)
        # the same command is often sent on both buses: stamp it once
        for k in [k for k, t0 in self._seen.items() if t - t0 > DUPLICATE_S]:
            del self._seen[k]
        if data in self._seen:
            return []
        self._seen[data] = t
        d = codec.decode(msg, self._secoc, int(round(t * 1000)) if self._secoc else None)
        auth = d.status if self._secoc is not None else "unchecked"
        if d.status in ("length", "unknown", "crc"):
            return [Event(t, "fault-refused", {"bus": bus, "reason": d.status})]
        status = "ok" if d.status in ("ok", "auth") and auth in ("ok", "unchecked") else d.status
        res = self._decoders[bus].feed(t, d.signals, status)
        if res.op == "param" and res.ok:
            return []
        if not res.ok:
            return [Event(t, "fault-refused", {"bus": bus, "op": res.op or "?", "reason": res.reason,
                                               "auth": auth, "message": res.message})]
        if res.op == "inject":
            return [Event(t, "fault-inject", _inject_fields(res.request, bus, auth))]
        if res.op == "clear":
            return [Event(t, "fault-clear", {"fault": res.fault.name, "code": str(res.fault.code),
                                             "target": res.target.name, "bus": bus, "auth": auth})]
        if res.op == "clear_all":
            return [Event(t, "fault-clear-all", {"bus": bus, "auth": auth})]
        return []


def _inject_fields(r: Any, bus: str, auth: str) -> dict[str, str]:
    """The fields of a ``fault-inject`` event for the fault request ``r``."""
    f = {"fault": r.fault.name, "code": str(r.fault.code), "target": r.target.name, "owner": r.fault.owner}
    for k in ("value", "value2", "on_ms", "off_ms"):
        v = getattr(r, k)
        if v is not None:
            f[k] = f"{v:.6g}"
    if r.duration_ms:
        f["duration_ms"] = f"{r.duration_ms:.6g}"
    f.update(bus=bus, auth=auth)
    return f


__all__ = ["DUPLICATE_S", "TestCmdStamper"]
