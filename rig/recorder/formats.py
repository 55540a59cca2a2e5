"""Recording formats by file suffix: ``.log``, ``.asc``, ``.blf`` and ``.mf4``, and the events
file beside a recording whose format keeps no events (``run.log`` -> ``run.events.jsonl``)."""

from __future__ import annotations

from pathlib import Path

from rig.recorder.mf4support import mf4_module

from rig.errors import UsageError

SUFFIXES = (".log", ".asc", ".blf", ".mf4")
#: Formats whose events go beside the file (``.log`` unless ``--events-inline``; ``.mf4`` always).
SIDECAR_FORMATS = (".log", ".mf4")
EVENTS_SUFFIX = ".events.jsonl"


def suffix(path: Path) -> str:
    """The lower-case suffix of ``path`` (``.log``, ``.asc``, ...)."""
    return path.suffix.lower()


def events_path(path: str | Path) -> Path:
    """The events file of the recording ``path``: ``run.log`` -> ``run.events.jsonl``."""
    p = Path(path)
    return p.with_name(p.stem + EVENTS_SUFFIX) if p.suffix else p.with_name(p.name + EVENTS_SUFFIX)


def check_suffix(path: str | Path) -> str:
    """The recording format of ``path`` by suffix; UsageError for an unknown or unavailable one."""
    p = Path(path)
    s = suffix(p)
    if s not in SUFFIXES:
        raise UsageError(f"{p}: unknown recording format {s or '(no suffix)'!r}; expected one of {', '.join(SUFFIXES)}")
    if s == ".mf4":
        try:
            if mf4_module().asammdf is None:  # (asammdf kept out of the start: let in now)
                raise ImportError("asammdf")
        except ImportError:
            raise UsageError(f"{p}: .mf4 needs the asammdf package (pip install -e '.[mdf]', or pip install asammdf); "
                             "use .log, .asc or .blf") from None
    return s
