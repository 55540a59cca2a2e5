"""Signals of a long-running command or tool: SIGTERM and SIGHUP end it like Ctrl-C, and the
cleanup at its end (closing files, bringing a rig down) is not cut short by another one.

``with Signals() as sig:`` makes SIGTERM and SIGHUP raise KeyboardInterrupt, so ``finally``
blocks close buses and files and bring rigs down; ``sig.quiet()`` then ignores SIGINT, SIGTERM
and SIGHUP while the command writes its last bytes. ``with deferred_interrupts():`` holds any of
the three back while its block runs and raises KeyboardInterrupt once it is done. Outside the
main thread (a command run from a test's thread) nothing is changed.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

_STOPPING = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class Signals:
    """Signal handling of a long-running command, restored when it is done (see the module doc).

    ``reraise=True``: an interrupt that came in the block is raised again as KeyboardInterrupt when
    the block ends without one. Python drops an exception raised inside a finalizer ("Exception
    ignored in: <function Popen.__del__ ...>"), so a Ctrl-C that lands while the garbage
    collector runs one would otherwise be lost, and the command would exit 0 as if it had run to
    its end (seen in CI: `rig run` interrupted while its rig went down)."""

    def __init__(self, reraise: bool = False):
        self._saved: dict = {}
        self.reraise = reraise
        #: an interrupt (SIGINT, SIGTERM, SIGHUP) came while the block ran
        self.interrupted = False

    def _set(self, sig, handler) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        try:
            old = signal.signal(sig, handler)
        except (ValueError, OSError):
            return
        self._saved.setdefault(sig, old)

    def __enter__(self) -> Signals:
        def _raise(signum, frame):
            self.interrupted = True
            raise KeyboardInterrupt

        for sig in _STOPPING:  # (SIGINT as Python's own handler does it, noted)
            self._set(sig, _raise)
        return self

    def quiet(self) -> None:
        for sig in _STOPPING:
            self._set(sig, signal.SIG_IGN)

    def hold(self, got: list[int]) -> None:
        """Note SIGINT, SIGTERM and SIGHUP in ``got`` instead of acting on them."""
        for sig in _STOPPING:
            self._set(sig, lambda signum, frame: got.append(signum))

    def __exit__(self, exc_type=None, *exc) -> None:
        for sig, old in self._saved.items():
            signal.signal(sig, old)
        self._saved.clear()
        if self.reraise and self.interrupted and exc_type is None:
            raise KeyboardInterrupt


@contextmanager
def deferred_interrupts() -> Iterator[None]:
    """Run the block to its end even when Ctrl-C, SIGTERM or SIGHUP arrive in it; then raise
    KeyboardInterrupt if one did (and the block raised nothing else)."""
    got: list[int] = []
    sig = Signals()
    sig.hold(got)
    try:
        yield
    finally:
        sig.__exit__()
    if got:
        raise KeyboardInterrupt


__all__ = ["Signals", "deferred_interrupts"]
