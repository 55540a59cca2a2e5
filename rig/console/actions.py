"""What the console's buttons do: faults, operator commands and recordings, through the same code
as ``rig fault``, ``rig cmd`` and ``rig record``.

- Faults: the page's form is parsed by :func:`rig.faults.args.request_from` (``rig fault
  inject``'s parser, so a bad input gets the same line), checked and injected by one
  :class:`rig.faults.injector.LiveInjector` that lives as long as the console (it holds
  supervisor and bus faults with a duration, as ``rig fault inject`` does in the foreground),
  and confirmed by its read-back.
- Commands: the profile's (:attr:`rig.profile.Profile.commands`), encoded by it, range-checked
  against the DBC, sent and answered through :class:`rig.opcmd.CommandChannel`, as ``rig cmd``.
- Recordings: :class:`rig.recorder.Recorder` on a client of every bus, into
  ``RUN_DIR/recordings/`` (:class:`Recording`).

Every method runs in the server's one action thread (never two at once); bad input raises
:class:`rig.errors.UsageError` with the one line the CLI prints (without ``error:``).
"""

from __future__ import annotations

import difflib
import re
import threading
import time
from pathlib import Path
from typing import Any
from collections.abc import Mapping

from rig.errors import RigError, UsageError

#: How long a command waits for its answer (rig cmd's default is 1 s; a page waits a little longer).
ANSWER_S = 2.0
#: Recording file names the console writes and serves (nothing else in the run directory is served).
#: The console's recordings and their events files (``console-DATE-TIME.log`` and
#: ``console-DATE-TIME.events.jsonl``): what the page lists and serves, nothing else.
RECORDING_RE = re.compile(r"^console-\d{8}-\d{6}(?:-\d+)?(?:\.log|\.blf|\.asc|\.events\.jsonl)$")


def prefixed(prefix: str, exc: RigError) -> str:
    """The CLI's one line for ``exc`` under the subcommand ``prefix`` (``rig fault inject``)."""
    text = str(exc).replace("\n", " ")
    command = " ".join(prefix.split()[:2])  # "rig fault": a line that names it already is kept
    return text if text.startswith(command + " ") or text.startswith(command + ":") else f"{prefix}: {text}"


def _text(body: Mapping[str, Any], key: str) -> str | None:
    v = body.get(key)
    if v is None or (isinstance(v, str) and not v.strip()):
        return None
    return str(v).strip()


class Actions:
    """The console's actions on one rig (see the module docstring)."""

    def __init__(self, cfg: Any, rig: str, run_dir: Path, prof: Any):
        from rig.faults import catalogue_for_config
        from rig.faults.injector import LiveInjector

        self.cfg, self.rig, self.run_dir, self.prof = cfg, rig, Path(run_dir), prof
        from rig.dbc import Codec

        self.catalogue = catalogue_for_config(cfg)
        self.codecs = {b: Codec(cfg.bus[b].dbc_path, b) for b in cfg.bus if cfg.bus[b].dbc_path}
        self.injector = LiveInjector(cfg, rig, read_back=True)
        self.recording = Recording(cfg, rig, self.run_dir)

    def close(self) -> None:
        try:
            self.recording.stop()
        finally:
            self.injector.close()

    # ------------------------------------------------------------------ faults
    def catalogue_json(self) -> dict[str, Any]:
        from rig.faults.args import catalogue_json

        return catalogue_json(self.catalogue)

    def inject(self, body: Mapping[str, Any]) -> dict[str, Any]:
        """``rig fault inject FAULT TARGET [VALUE] [--value2] [--at] [--for] [--intermittent]``."""
        from rig.faults.args import parse_seconds, request_from

        try:
            req = request_from(self.catalogue, _text(body, "fault") or "", _text(body, "target") or "",
                               value=_text(body, "value"), value2=_text(body, "value2"), for_s=_text(body, "for"),
                               intermittent=_text(body, "intermittent"))
            at = _text(body, "at")
            at_s = parse_seconds(at, "--at", allow_zero=True) if at is not None else 0.0
            self.injector.check(req)
            lines = [self.injector.inject(req, at_s=at_s)]
        except RigError as exc:
            raise UsageError(prefixed("rig fault inject", exc)) from None
        ok = None
        if at_s == 0:
            conf = self.injector.confirm_inject(req)
            lines.append(_confirm_line(conf))
            ok = conf.ok
        return {"ok": ok, "lines": lines}

    def clear(self, body: Mapping[str, Any]) -> dict[str, Any]:
        """``rig fault clear FAULT TARGET`` or ``--all`` (``{"all": true}``)."""
        from rig.faults import FaultRequest
        from rig.faults.args import resolve

        try:
            if body.get("all"):
                lines = [self.injector.clear_all()]
                conf = self.injector.confirm_clear_all()
            else:
                spec, target = resolve(self.catalogue, _text(body, "fault") or "", _text(body, "target") or "")
                if spec.name == "kill":
                    raise UsageError(f"kill on {target.name}: a one-shot fault, nothing to clear")
                self.injector.check(FaultRequest(spec, target))
                lines = [self.injector.clear(spec, target)]
                conf = self.injector.confirm_clear(spec, target)
        except RigError as exc:
            raise UsageError(prefixed("rig fault clear", exc)) from None
        lines.append(_confirm_line(conf))
        return {"ok": conf.ok, "lines": lines}

    def active(self) -> list[dict[str, Any]]:
        """The faults in force (``rig fault status``'s rows)."""
        return self.injector.active()

    # ------------------------------------------------------------------ operator commands
    def command(self, body: Mapping[str, Any]) -> dict[str, Any]:
        """A setpoint, law or F-hat command (``rig cmd``): ``{"kind": "setpoint", "pi_t": "1.85",
        "nh": "0"}``, ``{"kind": "law", "law": "asmc"}``, ``{"kind": "fhat", "observer": true}`` or
        ``{"kind": "fhat", "act": "a8", "value": "0.4"}``."""
        cmds = self.prof.commands
        kind = _text(body, "kind") or ""
        prefix = f"rig cmd {kind}" if kind else "rig cmd"
        try:
            if cmds is None or cmds.answer is None:
                raise UsageError(f"profile {self.prof.name!r} has no answered operator commands")
            frames = cmds.encode(kind, self._command_value(kind, body))
            return self._send(cmds, frames, prefix)
        except RigError as exc:
            raise UsageError(prefixed(prefix, exc)) from None

    def _command_value(self, kind: str, body: Mapping[str, Any]) -> Any:
        from rig.faults.args import parse_quantity

        cmds = self.prof.commands
        if kind == "setpoint":
            value = {}
            for key in cmds.setpoint_keys:
                text = _text(body, key.removesuffix("_pct"))
                if text is not None:
                    value[key] = parse_quantity(text, f"{key.removesuffix('_pct')}", "%")
            if not value:
                raise UsageError(f"give {' and/or '.join(k.removesuffix('_pct') for k in cmds.setpoint_keys)} in %")
            return value
        if kind == "law":
            law = (_text(body, "law") or "").lower()
            if law not in cmds.laws:
                close = difflib.get_close_matches(law, list(cmds.laws), n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                raise UsageError(f"unknown law {law!r}; expected one of {', '.join(sorted(cmds.laws))}{hint}")
            return law
        if kind == "fhat":
            if body.get("observer"):
                return "observer"
            act = (_text(body, "act") or "").lower()
            if act not in self.prof.actuators:
                raise UsageError(f"unknown actuator {act!r}; expected one of {', '.join(self.prof.actuators)}")
            return {act: parse_quantity(_text(body, "value") or "", f"{act}: effectiveness", "")}
        raise UsageError(f"expected setpoint, law or fhat, got {kind!r}")

    def _send(self, cmds: Any, frames: list[dict[str, float]], prefix: str) -> dict[str, Any]:
        from rig.bus import open_bus
        from rig.opcmd import CommandChannel, SendFailed, answer_filters, check_ranges

        bus_name = next((b for b, c in self.codecs.items() if c.has(cmds.message)), None)
        if bus_name is None:
            raise UsageError(f"no configured bus has {cmds.message} in its DBC")
        codec = self.codecs[bus_name]
        for f in frames:
            check_ranges(codec.message(cmds.message), f)
            codec.encoder(cmds.message, f)  # the signal names, before anything is sent
        bus = open_bus(bus_name, self.cfg, rig=self.rig, can_filters=answer_filters(codec, cmds.answer),
                       client_name="console-cmd")
        lines, ok = [], True
        try:
            with CommandChannel(codec, bus, self.run_dir, cmds.message, cmds.answer) as ch:
                for f in frames:
                    try:
                        got = ch.send(f, ANSWER_S)
                    except SendFailed as exc:
                        raise UsageError(f"bus {bus_name} of rig {self.rig}: {cmds.message} not sent: {exc.reason}") from None
                    lines.append(f"no answer in {ANSWER_S:g} s" if got is None else
                                 ("accepted" if got.accepted else f"refused: {got.name}"))
                    ok = ok and got is not None and got.accepted
        finally:
            bus.shutdown()
        return {"ok": ok, "lines": lines}


def _confirm_line(conf: Any) -> str:
    head = {True: "confirmed", False: "not confirmed", None: "unconfirmed"}[conf.ok]
    tail = f" ({conf.elapsed_s:.2f} s)" if conf.elapsed_s else ""
    return f"{head}: {conf.text}{tail}"


class Recording:
    """A recording of every bus of the rig into ``RUN_DIR/recordings/console-DATE-TIME.log``
    (candump -L, frame lines only) with its events (start, fault stamps, gaps) beside it in
    ``console-DATE-TIME.events.jsonl``; ``rig plot`` and ``rig replay`` read the two together,
    and the page offers both for download."""

    def __init__(self, cfg: Any, rig: str, run_dir: Path):
        self.cfg, self.rig = cfg, rig
        self.dir = Path(run_dir) / "recordings"
        self.path: Path | None = None
        self._rec: Any = None
        self._buses: dict[str, Any] = {}
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.t_start: float | None = None

    @property
    def active(self) -> bool:
        return self._rec is not None

    def start(self) -> dict[str, Any]:
        from rig.bus import open_bus
        from rig.dbc import Codec
        from rig.faults import catalogue_for_config
        from rig.recorder import Recorder

        if self._rec is not None:
            raise UsageError(f"already recording to {self.path.name}")
        self.dir.mkdir(mode=0o700, exist_ok=True)
        stamp = time.strftime("%Y%m%d-%H%M%S")
        path, n = self.dir / f"console-{stamp}.log", 1
        while path.exists():
            path, n = self.dir / f"console-{stamp}-{n}.log", n + 1
        codecs = {b: Codec(self.cfg.bus[b].dbc_path, b) for b in self.cfg.bus if self.cfg.bus[b].dbc_path}
        rec = Recorder(path, codecs=codecs, run_dir=self.dir.parent, catalogue=catalogue_for_config(self.cfg))
        try:
            for b in self.cfg.bus:
                self._buses[b] = open_bus(b, self.cfg, rig=self.rig, client_name="console-record")
        except RigError:
            self._close_buses()
            rec.stop()
            raise
        rec.stamp("recording", {"buses": ",".join(self._buses), "rig": self.rig, "by": "rig console"})
        self._rec, self.path, self.t_start = rec, path, time.time()
        self._stop.clear()
        self._threads = [threading.Thread(target=self._read, args=(b, bus), name=f"console-rec-{b}", daemon=True)
                         for b, bus in self._buses.items()]
        self._threads.append(threading.Thread(target=self._tick, name="console-rec-tick", daemon=True))
        for th in self._threads:
            th.start()
        return {"ok": True, "lines": [f"recording to {path.name}"], "file": path.name}

    def _read(self, name: str, bus: Any) -> None:
        import can

        while not self._stop.is_set():
            try:
                m = bus.recv(0.1)
            except can.CanError:
                time.sleep(0.05)
                continue
            if m is not None:
                self._rec.record(m, name)

    def _tick(self) -> None:
        while not self._stop.wait(0.05):
            self._rec.tick()

    def _close_buses(self) -> None:
        for bus in self._buses.values():
            try:
                bus.shutdown()
            except Exception:  # noqa: BLE001 - shutting down: nothing more to do with the bus
                pass
        self._buses = {}

    def stop(self) -> dict[str, Any]:
        if self._rec is None:
            return {"ok": False, "lines": ["not recording"]}
        self._stop.set()
        for th in self._threads:
            th.join(timeout=2.0)
        self._threads = []
        self._close_buses()
        rec, self._rec = self._rec, None
        rec.stop()
        name = self.path.name
        return {"ok": True, "lines": [f"recorded {rec.frames} frames and {len(rec.events)} events to {name}"],
                "file": name}

    def files(self) -> list[dict[str, Any]]:
        """The console's recordings in the run directory, newest first."""
        if not self.dir.is_dir():
            return []
        out = []
        for p in sorted(self.dir.iterdir(), key=lambda p: p.name, reverse=True):
            if RECORDING_RE.match(p.name) and p.is_file():
                out.append({"name": p.name, "bytes": p.stat().st_size, "active": p == self.path and self.active})
        return out

    def file(self, name: str) -> Path | None:
        """The recording called ``name`` (None: not one of the console's)."""
        if not RECORDING_RE.match(name):
            return None
        p = self.dir / name
        return p if p.is_file() else None


__all__ = ["Actions", "RECORDING_RE", "Recording", "prefixed"]
