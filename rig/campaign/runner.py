"""Running a campaign: its cells on an executor, each row written as it finishes, a live progress
line, and the summary at the end.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from rig.campaign.cell import CellResult, CellTask
from rig.campaign.results import ResultsDir
from rig.campaign.spec import Campaign, Cell


@dataclass
class Summary:
    """What a campaign run did: cells in the campaign, selected, skipped as done, run now, and
    their verdicts (of every selected cell, those done earlier included)."""

    campaign: str
    executor: str
    cells: int
    selected: int
    skipped: int
    ran: int
    passed: int = 0
    failed: int = 0
    errors: int = 0
    wall_s: float = 0.0
    #: CPU seconds the cells run now took in their workers (less than workers x wall_s on a busy machine)
    cpu_s: float = 0.0
    retried: int = 0
    workers: list[str] = field(default_factory=list)

    @property
    def cells_per_s(self) -> float:
        return self.ran / self.wall_s if self.wall_s > 0 else 0.0

    def line(self) -> str:
        return (f"{self.campaign}: {self.selected} cells ({self.skipped} done before, {self.ran} run now on "
                f"{self.executor}): {self.passed} passed, {self.failed} failed, {self.errors} errors; "
                f"{self.wall_s:.1f} s wall, {self.cells_per_s:.3f} cells/s, {self.cpu_s:.1f} CPU s in the cells")


class Progress:
    """``[a8-loe-onset] 120/630 cells, 7 failed, 0 errors, 1.9 cells/s, ETA 4m28s`` on stderr,
    refreshed in place on a terminal, a line every 10 s otherwise."""

    def __init__(self, label: str, total: int, done: int = 0, stream=sys.stderr):
        self.label = label
        self.total = total
        self.done0 = done
        self.done = done
        self.failed = 0
        self.errors = 0
        self.stream = stream
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.t0 = time.monotonic()
        self._last = 0.0

    def text(self) -> str:
        el = time.monotonic() - self.t0
        rate = (self.done - self.done0) / el if el > 0 else 0.0
        left = self.total - self.done
        eta = "?" if rate <= 0 else _dur(left / rate)
        return (f"[{self.label}] {self.done}/{self.total} cells, {self.failed} failed, {self.errors} errors, "
                f"{rate:.2f} cells/s, ETA {eta}")

    def update(self, res: CellResult | None = None) -> None:
        if res is not None:
            self.done += 1
            self.failed += res.verdict == "fail"
            self.errors += res.verdict == "error"
        now = time.monotonic()
        if res is not None and now - self._last < (0.2 if self.tty else 10.0) and self.done < self.total:
            return
        self._last = now
        if self.tty:
            self.stream.write("\r\x1b[K" + self.text())
        else:
            self.stream.write(self.text() + "\n")
        self.stream.flush()

    def end(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _dur(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s" if s >= 60 else f"{s}s"


def task_of(camp: Campaign, cell: Cell) -> CellTask:
    return CellTask(cell.index, cell.key, cell.scenario, str(camp.config_path), cell.overrides, tuple(camp.metrics))


def run(camp: Campaign, cells: list[Cell], selected: list[Cell], out_dir: Path, executor, *, resume: bool = False,
        progress: bool = True) -> tuple[Summary, ResultsDir]:
    """Run the ``selected`` cells not yet done in ``out_dir`` on ``executor``; each finished cell's
    row is on disk before the next is counted. Ctrl-C stops the workers; what finished stays."""
    rd = ResultsDir(out_dir, camp, resume)
    done_before = rd.done()
    todo = [c for c in selected if c.index not in done_before]
    by_index = {c.index: c for c in cells}
    summ = Summary(camp.name, executor.describe(), len(cells), len(selected), len(selected) - len(todo), len(todo))
    prog = None
    if progress:
        print(f"{camp.name}: {len(selected)} of {len(cells)} cells ({len(selected) - len(todo)} done before) on "
              f"{executor.describe()}; results in {rd.dir}", file=sys.stderr, flush=True)
        prog = Progress(camp.name, len(selected), len(selected) - len(todo))
    workers: set[str] = set()
    t0 = time.monotonic()

    def done(res: CellResult) -> None:
        rd.append(by_index[res.index], res)
        summ.retried += res.attempts > 1
        summ.cpu_s += res.cpu_s
        if res.worker:
            workers.add(res.worker)
        if prog is not None:
            prog.update(res)

    try:
        if prog is not None:
            prog.update()
        if todo:
            executor.run([task_of(camp, c) for c in todo], done)
    finally:
        summ.wall_s = time.monotonic() - t0
        if prog is not None:
            prog.end()
        rd.finish()
    want = {c.index for c in selected}
    for i, r in rd.rows.items():
        if i in want:
            summ.passed += r.verdict == "pass"
            summ.failed += r.verdict == "fail"
            summ.errors += r.verdict == "error"
    summ.workers = sorted(workers)
    return summ, rd


__all__ = ["Progress", "Summary", "run", "task_of"]
