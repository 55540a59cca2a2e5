"""Where a rig keeps its run-time files, and how a rig is named.

Each rig (``--name RIG`` / ``$RIG_NAME``, default ``default``) has a private run directory,
mode 0700, owned by the user: ``<run root>/<name>/``. It holds the brokers' Unix sockets
(``bus-<bus>.sock``), pid files, per-process logs, metrics files and the rig's command key.

The run root is, in order: ``$RIG_RUN_ROOT``; the ``[rig].run_root`` of the configuration;
``$XDG_RUNTIME_DIR/vce-hil-rig``; ``/tmp/vce-hil-rig-<uid>``.
"""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path
from collections.abc import Mapping

from rig.errors import RigError

DEFAULT_RIG = "default"
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def rig_name(name: str | None = None, *, environ: Mapping[str, str] | None = None) -> str:
    """The rig's name: ``name`` if given, else ``$RIG_NAME``, else ``default``; checked.

    ``environ`` is read instead of ``os.environ`` when given (here and below).
    """
    env = os.environ if environ is None else environ
    n = name or env.get("RIG_NAME") or DEFAULT_RIG
    if not _NAME_RE.match(n):
        raise RigError(f"rig name {n!r}: expected letters, digits, '_', '.' or '-' (at most 64), starting with a letter or digit")
    return n


def run_root(configured: str = "", *, environ: Mapping[str, str] | None = None) -> Path:
    env = os.environ if environ is None else environ
    if env.get("RIG_RUN_ROOT"):
        return Path(env["RIG_RUN_ROOT"])
    if configured:
        return Path(configured).expanduser()
    xdg = env.get("XDG_RUNTIME_DIR")
    if xdg and os.path.isdir(xdg):
        return Path(xdg) / "vce-hil-rig"
    return Path(f"/tmp/vce-hil-rig-{os.getuid()}")


def _private_dir(path: Path) -> Path:
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = path.stat()
    if st.st_uid != os.getuid():
        raise RigError(f"{path}: run directory is owned by uid {st.st_uid}, not by you (uid {os.getuid()})")
    if stat.S_IMODE(st.st_mode) != 0o700:
        os.chmod(path, 0o700)
    return path


def run_dir(name: str | None = None, configured_root: str = "", *, create: bool = True,
            environ: Mapping[str, str] | None = None) -> Path:
    """The private run directory of rig ``name`` (created 0700 unless ``create`` is false)."""
    root = run_root(configured_root, environ=environ)
    d = root / rig_name(name, environ=environ)
    if create:
        _private_dir(root)
        _private_dir(d)
    return d


def split_channel(channel: str) -> tuple[str, str]:
    """``"NAME/dcs"`` -> (NAME, "dcs"); ``"dcs"`` -> (rig_name(), "dcs")."""
    if "/" in channel:
        name, _, bus = channel.partition("/")
        return rig_name(name), bus
    return rig_name(None), channel
