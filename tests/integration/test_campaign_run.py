"""``rig campaign`` for real: a 12-cell campaign on the process pool, on a Dask ``LocalCluster`` and on
a ``dask scheduler`` with ``dask worker`` processes on 127.0.0.1, giving the same results table;
determinism across workers and orders; ``--resume`` after a SIGKILL of the campaign process; a
worker SIGKILLed mid-cell (retried once, then ``error``).

The cells are short (1.5 s scenarios) so that the whole file runs in a few minutes on two CPUs.
"""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from rig import campaign as cp
from rig.campaign.results import RUN_COLUMNS, ResultsDir

pytestmark = [pytest.mark.integration, pytest.mark.timeout(600)]

BASE = """
[scenario]
name = "mini"
duration_s = 1.5
seed = 3

[[actions]]
at_s = 0.3
fault = { name = "loe", target = "a8", value = 1.0 }

[[actions]]
at_s = 0.5
fhat = { a8 = 0.5 }

[[actions]]
at_s = 0.8
setpoint = { nh_pct = 0.0, pi_t_pct = 1.85 }

[[checks]]
name = "n_h within 0.3 %"
kind = "band"
signal = "nh"
lo = -0.3
hi = 0.3
"""

CAMPAIGN = """
[campaign]
name = "mini"
base = "mini.toml"

[[axes]]
name = "f"
key = "actions.0.fault.value"
values = [0.0, 0.25, 0.5, 1.0]

[[axes]]
name = "law"
key = "config.controller.law"
values = ["smc", "asmc", "ca"]

[[metrics]]
name = "iae_pi_t"
kind = "iae"
signal = "pi_t"
reference = "pi_t_sp"

[[metrics]]
name = "peak_nh_pct"
kind = "peak"
signal = "nh"
max = 0.3

[[metrics]]
name = "sat_s"
kind = "time_at_limit"
signals = ["ACT_WF_STATUS.DRIVE_MA", "ACT_A8_STATUS.DRIVE_MA", "ACT_A125_STATUS.DRIVE_MA"]
limit = 9.995
"""


def write_campaign(d: Path) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    (d / "mini.toml").write_text(BASE)
    (d / "campaign.toml").write_text(CAMPAIGN)
    return d / "campaign.toml"


def rig(*args: str, timeout: float = 400.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rig.cli.main", *args], capture_output=True, text=True,
                          timeout=timeout)


def table(results: Path, cells: set[int] | None = None) -> list[dict[str, str]]:
    """results.csv without the run_* columns, in cell order."""
    with open(results, newline="") as f:
        rows = [{k: v for k, v in r.items() if k not in RUN_COLUMNS} for r in csv.DictReader(f)]
    rows = [r for r in rows if cells is None or int(r["cell"]) in cells]
    return sorted(rows, key=lambda r: int(r["cell"]))


@pytest.fixture(scope="module")
def pool_run(tmp_path_factory):
    """The campaign on the process pool (2 workers), through the CLI."""
    d = tmp_path_factory.mktemp("campaign-pool")
    spec = write_campaign(d)
    out = d / "out"
    t0 = time.monotonic()
    r = rig("campaign", str(spec), "-o", str(out), "--workers", "2", "--junit", str(d / "junit.xml"),
            "--json", str(d / "summary.json"))
    return {"spec": spec, "out": out, "dir": d, "proc": r, "wall_s": time.monotonic() - t0}


def test_pool_campaign_results_report_junit_and_json(pool_run):
    r = pool_run["proc"]
    assert r.returncode in (0, 1), r.stderr
    rows = table(pool_run["out"] / "results.csv")
    assert [int(x["cell"]) for x in rows] == list(range(12))
    verdicts = {x["verdict"] for x in rows}
    assert verdicts <= {"pass", "fail"} and "pass" in verdicts and "fail" in verdicts, rows
    assert r.returncode == 1  # a cell failed
    # f = 0 (A8 lost) moves n_h more than the healthy actuator does
    peak = {(x["f"], x["law"]): float(x["peak_nh_pct"]) for x in rows}
    assert peak[("0", "smc")] > peak[("1", "smc")]
    assert all(float(x["iae_pi_t"]) > 0 for x in rows)
    assert "12 cells (0 done before, 12 run now" in r.stdout
    assert re.search(r"\[mini\] 12/12 cells, \d+ failed, 0 errors, [\d.]+ cells/s, ETA", r.stderr), r.stderr
    out = pool_run["out"]
    rep = (out / "report.md").read_text()
    assert "heatmap-pass-f-law.png" in rep and (out / "heatmap-iae_pi_t-f-law.png").stat().st_size > 1000
    assert "Theorem 2 (eq. 27)" in rep and "eq27_bound" in rep  # the theory band on the f axis
    junit = (pool_run["dir"] / "junit.xml").read_text()
    assert junit.count("<testcase ") == 12
    assert junit.count("<failure ") == sum(x["verdict"] == "fail" for x in rows)
    summary = json.loads((pool_run["dir"] / "summary.json").read_text())
    assert summary["summary"]["ran"] == 12 and len(summary["cells"]) == 12
    workers = {x["run_worker"] for x in csv.DictReader(open(out / "results.csv"))}
    assert len(workers) == 2  # both workers ran cells


def test_same_cells_give_bit_identical_results_in_any_order_and_process(pool_run, tmp_path):
    camp = cp.load_campaign(pool_run["spec"])
    cells = cp.expand(camp)
    rd = ResultsDir(tmp_path / "inproc", camp, resume=False)
    got = {}
    for order in ([5, 0, 11], [11, 5, 0]):  # in this process, after other cells, in two orders
        for i in order:
            res = cp.run_cell(cp.task_of(camp, cells[i]))
            row = {k: v for k, v in rd.row_of(cells[i], res).items() if k not in RUN_COLUMNS}
            assert got.setdefault(i, row) == row
    pool = {int(r["cell"]): r for r in table(pool_run["out"] / "results.csv")}
    for i, row in got.items():
        assert row == pool[i]  # the same as the pool's worker processes, to the last digit


def test_dask_local_cluster_gives_the_pool_table(pool_run, tmp_path):
    distributed = pytest.importorskip("distributed")
    camp = cp.load_campaign(pool_run["spec"])
    cells = cp.expand(camp)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None, silence_logs=40) as cluster:
        summ, rd = cp.run(camp, cells, cells, tmp_path / "dask", cp.DaskExecutor(cluster.scheduler_address),
                          progress=False)
    assert summ.ran == 12 and summ.errors == 0
    assert table(rd.csv_path) == table(pool_run["out"] / "results.csv")


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=10)


def test_real_dask_scheduler_and_workers_on_loopback_give_the_pool_table(pool_run, tmp_path):
    pytest.importorskip("distributed")
    dask = Path(sys.executable).parent / "dask"
    sfile = tmp_path / "scheduler.json"
    logs = open(tmp_path / "dask.log", "w")
    sched = subprocess.Popen([str(dask), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                              "--scheduler-file", str(sfile)], stdout=logs, stderr=subprocess.STDOUT)
    worker = None
    try:
        deadline = time.monotonic() + 60
        while not (sfile.exists() and sfile.stat().st_size) and time.monotonic() < deadline:
            time.sleep(0.2)
        address = json.loads(sfile.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        worker = subprocess.Popen([str(dask), "worker", "--scheduler-file", str(sfile), "--nworkers", "2",
                                   "--nthreads", "1", "--host", "127.0.0.1", "--no-dashboard"],
                                  stdout=logs, stderr=subprocess.STDOUT)
        from distributed import Client

        with Client(address, timeout=30) as c:
            c.wait_for_workers(2, timeout=120)
        out = tmp_path / "out"
        r = rig("campaign", str(pool_run["spec"]), "-o", str(out), "--scheduler", address)
        assert r.returncode == 1, r.stderr
        assert f"on the Dask cluster at {address}" in r.stdout
        assert table(out / "results.csv") == table(pool_run["out"] / "results.csv")
    finally:
        if worker is not None:
            _stop(worker)
        _stop(sched)
        logs.close()


def test_resume_after_sigkill_of_the_campaign_process(pool_run, tmp_path):
    out = tmp_path / "out"
    p = subprocess.Popen([sys.executable, "-m", "rig.cli.main", "campaign", str(pool_run["spec"]), "-o", str(out),
                          "--workers", "1", "--cells", "0-3"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 240
        res = out / "results.csv"
        while time.monotonic() < deadline and p.poll() is None:
            if res.exists() and len(res.read_text().splitlines()) >= 2:
                break
            time.sleep(0.1)
        assert p.poll() is None, "the campaign ended before it could be killed"
        p.kill()
        p.wait(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    done = len(table(res))
    assert 1 <= done < 4
    r = rig("campaign", str(pool_run["spec"]), "-o", str(out), "--workers", "1", "--cells", "0-3", "--resume")
    assert r.returncode in (0, 1), r.stderr
    assert f"4 cells ({done} done before, {4 - done} run now" in r.stdout
    assert table(res) == table(pool_run["out"] / "results.csv", cells={0, 1, 2, 3})
    # without --resume the directory is refused rather than overwritten
    r = rig("campaign", str(pool_run["spec"]), "-o", str(out), "--cells", "0-3")
    assert r.returncode == 2 and r.stderr.strip().startswith("error: ") and "--resume" in r.stderr


def test_worker_sigkilled_mid_cell_costs_only_its_cell(pool_run, tmp_path):
    camp = cp.load_campaign(pool_run["spec"])
    cells = cp.expand(camp)
    chosen = [cells[i] for i in (0, 4, 7, 9)]
    ex = cp.PoolExecutor(2)
    kills: list[tuple[int, int, int]] = []
    stop = threading.Event()

    def killer() -> None:
        # cell 4: its worker killed once (the retry passes); cell 7: killed on both attempts
        want = {(4, 1), (7, 1), (7, 2)}
        while not stop.is_set() and want:
            for pid, (cell, attempt) in ex.running().items():
                if (cell, attempt) in want:
                    time.sleep(0.3)  # mid-cell
                    os.kill(pid, signal.SIGKILL)
                    want.discard((cell, attempt))
                    kills.append((cell, attempt, pid))
            time.sleep(0.02)

    th = threading.Thread(target=killer, daemon=True)
    th.start()
    try:
        summ, rd = cp.run(camp, cells, chosen, tmp_path / "out", ex, progress=False)
    finally:
        stop.set()
        th.join(timeout=5)
    assert sorted((c, a) for c, a, _ in kills) == [(4, 1), (7, 1), (7, 2)]
    rows = {int(r["cell"]): r for r in csv.DictReader(open(rd.csv_path))}
    assert sorted(rows) == [0, 4, 7, 9]
    assert rows[7]["verdict"] == "error" and "SIGKILL" in rows[7]["error"] and rows[7]["run_attempts"] == "2"
    assert rows[4]["run_attempts"] == "2" and rows[0]["run_attempts"] == "1"
    pool = {int(r["cell"]): r for r in table(pool_run["out"] / "results.csv")}
    for i in (0, 4, 9):  # the others' results are as in the undisturbed run
        assert {k: v for k, v in rows[i].items() if k not in RUN_COLUMNS} == pool[i]
    assert summ.errors == 1
    assert ex.running() == {}
