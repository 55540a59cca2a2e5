"""``rig console``: the live operator console of one running rig, in the browser.

One page (:mod:`rig.console.page`, plain canvas charts, nothing fetched at run time) served by an
asyncio server (:mod:`rig.console.server`, aiohttp, the ``console`` extra) behind a token made
per start. The page shows the engine's quantities as strip charts (the profile's
:attr:`rig.profile.Profile.console_panels`), the schedule and a membership matrix of the last
100 basic cycles (:mod:`rig.console.cycles`), the nodes (``rig status --json``'s data), and the
faults in force with their confirmation; its forms inject and clear faults, send operator
commands and record the buses (:mod:`rig.console.actions`), through the same code as
``rig fault``, ``rig cmd`` and ``rig record``.

The console reads the rig only through its public doors: :mod:`rig.rigctl` and
:class:`rig.rundir.RunDir` for the run directory, bus clients for the frames.

:func:`run` is what ``rig console`` calls::

    run(name="default", port=8470, host="127.0.0.1", on_ready=print_url)   # until Ctrl-C
"""

from __future__ import annotations

import asyncio
import ipaddress
import os
import signal
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from rig.errors import ConfigError, RigError, UsageError

#: Hosts that keep the console on this machine.
LOOPBACK = ("127.0.0.1", "::1", "localhost")


@dataclass(frozen=True)
class Started:
    """A console that listens: what ``rig console`` prints."""

    rig: str
    url: str
    port: int
    token_file: Path


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_port(port: int) -> None:
    if not 0 <= port <= 65535:
        raise UsageError(f"rig console: --port: expected 0 .. 65535, got {port}")


def _setup(name: str | None, config: str | None):
    """The running rig's run directory, configuration, schedule and profile."""
    from rig import profile, rigctl
    from rig.config import load_config
    from rig.schedule import build_schedule

    rd = rigctl.locate(name, config)
    rigctl.status(rd)  # NotUp (one line, exit 2) when the rig is not up
    path = (rd.live_state() or {}).get("config")
    cfg = load_config(path if path and Path(path).is_file() else config)
    try:
        sched = build_schedule(cfg)
    except RigError:
        sched = None
    return rd, cfg, sched, profile.load()


def run(name: str | None = None, *, config: str | None = None, host: str = "127.0.0.1", port: int = 8470,
        on_ready: Callable[[Started], None] | None = None) -> int:
    """Serve the console of the running rig ``name`` until SIGINT or SIGTERM; 0.

    Raises :class:`rig.rundir.NotUp` when the rig is not up, :class:`UsageError` for a bad port
    or a port in use, :class:`ConfigError` without aiohttp.
    """
    check_port(port)
    try:
        from rig.console import server
    except ImportError as exc:
        raise ConfigError(f"rig console needs aiohttp ({exc}); install the extra: pip install -e '.[console]'") from None
    from rig.console.actions import Actions
    from rig.console.feed import Feed
    from rig.console.state import ConsoleState

    rd, cfg, sched, prof = _setup(name, config)
    token = server.make_token()
    feed = Feed(cfg, rd.rig, prof, rd.path, sched).start(threads=False)  # read in the server's loop
    actions = None
    token_file = None
    try:
        actions = Actions(cfg, rd.rig, rd.path, prof)
        console = server.Console(ConsoleState(rd, cfg, prof, feed, actions), token)
        token_file = server.write_token(rd.path, token)

        def ready(bound: int) -> None:
            shown = f"[{host}]" if ":" in host else host
            if on_ready is not None:
                on_ready(Started(rd.rig, f"http://{shown}:{bound}/?token={token}", bound, token_file))

        asyncio.run(_serve(server, console, host, port, ready))
    finally:
        if token_file is not None:
            token_file.unlink(missing_ok=True)
        if actions is not None:
            actions.close()
        feed.stop()
    return 0


async def _serve(server, console, host: str, port: int, ready) -> None:
    loop = asyncio.get_running_loop()
    task = asyncio.ensure_future(server.serve(console, host, port, ready))
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, task.cancel)
    try:
        await task
    except asyncio.CancelledError:
        pass
    except OSError as exc:
        raise UsageError(f"rig console: cannot listen on {host}:{port}: {os.strerror(exc.errno) if exc.errno else exc}") from None
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)


__all__ = ["LOOPBACK", "Started", "check_port", "is_loopback", "run"]
