"""A campaign's results directory: one reader and writer for ``results.csv``, ``cells.jsonl`` and
``campaign.json``.

- ``results.csv``: one row per finished cell, appended (and flushed to disk) as each cell
  finishes, so that a crash or Ctrl-C loses nothing finished; at the end of a campaign it is
  rewritten in cell order. Columns: ``cell``, ``key``, one per axis (the value's label),
  ``verdict`` (pass, fail, error), ``checks_passed``, ``failed_checks``, one per metric,
  ``seed``, ``error``, then the columns of the run rather than the result, all named ``run_*``
  (``run_attempts``, ``run_wall_s``, ``run_cpu_s``, ``run_worker``), last and without commas, so
  that two runs compare with them left out: ``diff <(sed -E 's/(,[^,]*){4}$//' a/results.csv)
  <(sed -E ... b/results.csv)``, or ``df.filter(regex="^(?!run_)")`` in pandas.
- ``cells.jsonl``: the same cells with every check's measured value and limit (for JUnit).
- ``campaign.json``: the campaign's name, fingerprint (a hash of what its cells run) and columns;
  ``--resume`` refuses a directory written by a different campaign.

Floats are written with ``repr``: a value read back is the value computed, to the bit.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rig.campaign.cell import VERDICTS, CellResult, CheckOutcome
from rig.campaign.spec import Campaign, Cell
from rig.config import display_path
from rig.errors import ConfigError

RESULTS = "results.csv"
DETAILS = "cells.jsonl"
MANIFEST = "campaign.json"
RUN_COLUMNS = ("run_attempts", "run_wall_s", "run_cpu_s", "run_worker")


def columns(camp: Campaign) -> list[str]:
    return (["cell", "key"] + [a.name for a in camp.axes] + ["verdict", "checks_passed", "failed_checks"]
            + [m.name for m in camp.metrics] + ["seed", "error", *RUN_COLUMNS])


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


@dataclass
class Row:
    """One row of ``results.csv`` as read back (strings, as in the file)."""

    cell: int
    verdict: str
    fields: dict[str, str]


class ResultsDir:
    """The results of one campaign in ``out_dir``; ``resume``: continue the rows already there."""

    def __init__(self, out_dir: Path, camp: Campaign, resume: bool):
        self.dir = Path(out_dir)
        self.camp = camp
        self.columns = columns(camp)
        self.csv_path = self.dir / RESULTS
        self.details_path = self.dir / DETAILS
        self.rows: dict[int, Row] = {}
        self.dir.mkdir(parents=True, exist_ok=True)
        manifest = self.dir / MANIFEST
        fp = camp.fingerprint()
        if self.csv_path.exists() and self.csv_path.stat().st_size > 0:
            if not resume:
                raise ConfigError(f"{display_path(self.csv_path)}: results of an earlier run are there (--resume "
                                  f"continues them; or give another -o DIR)")
            have = json.loads(manifest.read_text()) if manifest.exists() else {}
            if have.get("fingerprint") != fp:
                raise ConfigError(f"{display_path(self.csv_path)}: written by another campaign "
                                  f"({have.get('name', '?')}, fingerprint {have.get('fingerprint', '?')}; this one is "
                                  f"{camp.name}, {fp}): --resume continues only the same campaign")
            self._read()
        else:
            self.csv_path.write_text(",".join(self.columns) + "\n")
            self.details_path.write_text("")
        manifest.write_text(json.dumps({"name": camp.name, "fingerprint": fp, "campaign": str(camp.path),
                                        "columns": self.columns}, indent=1) + "\n")

    def _read(self) -> None:
        """The rows already written; a last line cut short by a crash is dropped (and cut off)."""
        text = self.csv_path.read_text(encoding="utf-8")
        if not text.endswith("\n"):
            text = text[: text.rfind("\n") + 1]
            with open(self.csv_path, "r+", encoding="utf-8") as f:
                f.truncate(len(text.encode("utf-8")))
        reader = csv.reader(io.StringIO(text))
        header = next(reader, None)
        if header != self.columns:
            raise ConfigError(f"{display_path(self.csv_path)}: its columns are not this campaign's "
                              f"(expected {','.join(self.columns)})")
        for rec in reader:
            if len(rec) != len(self.columns):
                continue
            f = dict(zip(self.columns, rec))
            if f["verdict"] in VERDICTS and f["cell"].isdigit():
                self.rows[int(f["cell"])] = Row(int(f["cell"]), f["verdict"], f)

    def done(self) -> set[int]:
        """Cells that need not run again: those with a verdict (an ``error`` runs again)."""
        return {i for i, r in self.rows.items() if r.verdict in ("pass", "fail")}

    def row_of(self, cell: Cell, res: CellResult) -> dict[str, str]:
        vals: dict[str, Any] = {"cell": cell.index, "key": cell.key, **cell.labels, "verdict": res.verdict,
                                "checks_passed": f"{sum(c.passed for c in res.checks)}/{len(res.checks)}",
                                "failed_checks": "; ".join(res.failed_checks), "seed": cell.seed, "error": res.error,
                                "run_attempts": res.attempts, "run_wall_s": round(res.wall_s, 3),
                                "run_cpu_s": round(res.cpu_s, 3), "run_worker": res.worker}
        vals.update(res.metrics)
        return {k: _fmt(vals.get(k)) for k in self.columns}

    def append(self, cell: Cell, res: CellResult) -> None:
        """Write a finished cell's row and details to disk now (one write each, then fsync)."""
        row = self.row_of(cell, res)
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow([row[k] for k in self.columns])
        _append(self.csv_path, buf.getvalue())
        detail = {"cell": cell.index, "key": cell.key, "verdict": res.verdict, "error": res.error,
                  "metrics": res.metrics, "checks": [dataclasses.asdict(c) for c in res.checks],
                  "wall_s": round(res.wall_s, 3)}
        _append(self.details_path, json.dumps(detail, default=str) + "\n")
        self.rows[cell.index] = Row(cell.index, res.verdict, row)

    def details(self) -> dict[int, dict[str, Any]]:
        """Each cell's last details (checks with values), by cell."""
        out: dict[int, dict[str, Any]] = {}
        if not self.details_path.exists():
            return out
        for line in self.details_path.read_text(encoding="utf-8").splitlines():
            try:
                d = json.loads(line)
            except ValueError:
                continue  # a line cut short by a crash
            out[int(d["cell"])] = d
        return out

    def finish(self) -> None:
        """Rewrite ``results.csv`` in cell order (atomically: a crash leaves the old file or the new)."""
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(self.columns)
        for i in sorted(self.rows):
            w.writerow([self.rows[i].fields[k] for k in self.columns])
        tmp = self.csv_path.with_suffix(".csv.tmp")
        tmp.write_text(buf.getvalue(), encoding="utf-8")
        os.replace(tmp, self.csv_path)


def checks_of(detail: dict[str, Any]) -> list[CheckOutcome]:
    return [CheckOutcome(**c) for c in detail.get("checks", [])]


def _append(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_APPEND)
    try:
        os.write(fd, text.encode("utf-8"))
        os.fsync(fd)
    finally:
        os.close(fd)


__all__ = ["DETAILS", "MANIFEST", "RESULTS", "RUN_COLUMNS", "ResultsDir", "Row", "checks_of", "columns"]
