"""Where a campaign's cells run: a pool of worker processes on this machine (:class:`PoolExecutor`),
or a Dask distributed cluster (:class:`DaskExecutor`, ``--scheduler tcp://HOST:PORT``).

Both take :class:`~rig.campaign.cell.CellTask` s and hand every :class:`~rig.campaign.cell.CellResult`
to a callback as the cell finishes. A cell whose worker dies (SIGKILL, out of memory) is run
once more, on another worker; when that one dies too the cell's verdict is ``error`` with the
reason. (On Dask the scheduler first reschedules a task whose worker died by itself, up to its
``distributed.scheduler.allowed-failures``, and only then reports ``KilledWorker``: the cell
is then submitted once more, and its second failure is its ``error``.) An exception inside a cell's run is its ``error`` at once (the run is deterministic:
it would raise again).

The pool is the rig's own (spawned processes, one cell each at a time, over a pipe) rather than
:class:`concurrent.futures.ProcessPoolExecutor`, whose every pending cell fails when one worker
dies (``BrokenProcessPool``), without saying whose cell it was.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait

from rig.campaign.cell import CellResult, CellTask, run_cell
from rig.errors import UsageError

#: Attempts of a cell whose worker dies (the first and one retry).
ATTEMPTS = 2

Done = Callable[[CellResult], None]


def _die_with_parent() -> None:
    """A worker goes when the campaign process goes, however it goes (PR_SET_PDEATHSIG)."""
    import ctypes

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _worker_main(conn: Connection, parent: int) -> None:
    """A pool worker: run the cells it is sent, one at a time, until it is sent None."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the campaign's to handle: it stops us
    _die_with_parent()
    if os.getppid() != parent:
        return
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        conn.send(run_cell(task))


@dataclass
class _Worker:
    proc: mp.process.BaseProcess
    conn: Connection
    task: CellTask | None = None


def death_reason(exitcode: int | None, pid: int | None) -> str:
    """``worker pid 123 died (SIGKILL)``."""
    if exitcode is not None and exitcode < 0:
        try:
            how = signal.Signals(-exitcode).name
        except ValueError:
            how = f"signal {-exitcode}"
    else:
        how = f"exit code {exitcode}"
    return f"worker pid {pid} died ({how}) while running the cell"


class PoolExecutor:
    """``workers`` processes on this machine, each running one cell at a time."""

    name = "pool"

    def __init__(self, workers: int):
        if workers < 1:
            raise UsageError(f"--workers {workers}: expected at least 1")
        self.workers = workers
        self._ctx = mp.get_context("spawn")  # a fresh interpreter: nothing of this process leaks into a cell
        self._pool: list[_Worker] = []

    def describe(self) -> str:
        return f"{self.workers} worker process{'es' if self.workers != 1 else ''} on this machine"

    def pids(self) -> list[int]:
        """The worker processes' pids (running now)."""
        return [w.proc.pid for w in self._pool if w.proc.pid is not None]

    def running(self) -> dict[int, tuple[int, int]]:
        """pid -> (cell index, attempt) of each worker running a cell now."""
        out = {}
        for w in list(self._pool):  # (read from another thread too: each task read once)
            t = w.task
            if t is not None:
                out[w.proc.pid] = (t.index, t.attempt)
        return out

    def _start(self) -> _Worker:
        ours, theirs = self._ctx.Pipe(duplex=True)
        p = self._ctx.Process(target=_worker_main, args=(theirs, os.getpid()), daemon=True,
                              name="rig-campaign-worker")
        p.start()
        theirs.close()
        w = _Worker(p, ours)
        self._pool.append(w)
        return w

    def run(self, tasks: list[CellTask], done: Done) -> None:
        todo = list(reversed(tasks))
        try:
            for _ in range(min(self.workers, len(tasks))):
                self._start()
            while todo or any(w.task is not None for w in self._pool):
                for w in self._pool:
                    if w.task is None and todo:
                        w.task = todo.pop()
                        w.conn.send(w.task)
                busy = [w for w in self._pool if w.task is not None]
                ready = set(wait([w.conn for w in busy] + [w.proc.sentinel for w in busy]))
                for w in busy:
                    if w.conn in ready:
                        try:
                            res = w.conn.recv()
                        except (EOFError, OSError):
                            res = None
                        if res is not None:
                            w.task = None
                            done(res)
                            continue
                    if w.conn in ready or w.proc.sentinel in ready:
                        self._lost(w, todo, done)
        finally:
            self.close()

    def _lost(self, w: _Worker, todo: list[CellTask], done: Done) -> None:
        """A worker died running a cell: the cell runs again (once), or is an error."""
        w.proc.join(timeout=5.0)
        reason = death_reason(w.proc.exitcode, w.proc.pid)
        task = w.task
        self._pool.remove(w)
        w.conn.close()
        if task.attempt < ATTEMPTS:
            todo.append(dataclasses.replace(task, attempt=task.attempt + 1))
        else:
            done(CellResult(task.index, "error", error=f"{reason} (attempt {task.attempt} of {ATTEMPTS})",
                            worker=f"pid {w.proc.pid}", attempts=task.attempt))
        if todo:
            self._start()

    def close(self) -> None:
        """Stop every worker: asked first, then SIGTERM, then SIGKILL."""
        for w in self._pool:
            try:
                if w.task is None:
                    w.conn.send(None)
            except OSError:
                pass
        deadline = time.monotonic() + 2.0
        for w in self._pool:
            if w.task is not None:
                w.proc.terminate()
            w.proc.join(timeout=max(0.0, deadline - time.monotonic()))
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join(timeout=2.0)
            w.conn.close()
        self._pool.clear()


class DaskExecutor:
    """The cells on a Dask distributed cluster: the user's ``dask scheduler`` and ``dask worker``
    processes (each worker with this project installed, and the campaign's configuration, DBC
    and scenario files at the same paths). A cell is one task; the workers run
    :func:`rig.campaign.cell.run_cell`."""

    name = "dask"

    def __init__(self, address: str, client=None):
        try:
            import distributed  # noqa: F401
        except ImportError:
            raise UsageError("--scheduler needs Dask distributed: pip install -e '.[cluster]'") from None
        self.address = address
        self._client = client

    def describe(self) -> str:
        return f"the Dask cluster at {self.address}"

    def _connect(self):
        from distributed import Client

        if self._client is not None:
            return self._client, False
        try:
            return Client(self.address, timeout=10, set_as_default=False), True
        except (OSError, TimeoutError) as exc:
            raise UsageError(f"--scheduler {self.address}: cannot connect: {exc}") from None

    def run(self, tasks: list[CellTask], done: Done) -> None:
        from distributed import as_completed

        client, own = self._connect()
        stamp = f"{os.getpid()}-{time.time_ns()}"
        try:
            futures = {}
            for t in tasks:
                f = client.submit(run_cell, t, key=f"rig-cell-{t.index}-{t.attempt}-{stamp}", pure=False)
                futures[f] = t
            ac = as_completed(list(futures), loop=client.loop)
            for f in ac:
                t = futures.pop(f)
                try:
                    res = f.result()
                except Exception as exc:  # noqa: BLE001 - a worker lost, a cancelled task: this cell's
                    if t.attempt < ATTEMPTS:
                        t2 = dataclasses.replace(t, attempt=t.attempt + 1)
                        f2 = client.submit(run_cell, t2, key=f"rig-cell-{t.index}-{t2.attempt}-{stamp}", pure=False)
                        futures[f2] = t2
                        ac.add(f2)
                        continue
                    res = CellResult(t.index, "error", error=f"{type(exc).__name__}: {exc} (attempt {t.attempt} of "
                                                             f"{ATTEMPTS})".replace("\n", " "), attempts=t.attempt)
                done(res)
        finally:
            for f in list(futures):
                f.cancel()
            if own:
                client.close()


__all__ = ["ATTEMPTS", "DaskExecutor", "PoolExecutor", "death_reason"]
