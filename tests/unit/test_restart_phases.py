"""``rig bench restart``'s account of where a restart's time went, read from the logs."""

from __future__ import annotations

import datetime
from pathlib import Path

import pytest

from rig.bench.restart import restart_phases

T_KILL = 1797890000.2504  # (wall clock, as the bench stamps its kills)


def stamp(dt_ms: float) -> str:
    t = datetime.datetime.fromtimestamp(T_KILL + dt_ms / 1e3)
    return t.strftime("%Y-%m-%d %H:%M:%S,") + f"{t.microsecond // 1000:03d}"


def write_logs(d: Path, *, standby: bool) -> Path:
    logs = d / "logs"
    logs.mkdir()
    took = ": its warm standby took over" if standby else ""
    then = "its warm standby takes over now" if standby else "restarting in 0.20 s"
    (logs / "supervisor.log").write_text("\n".join([
        f"--- rig supervisor: start act_a8 (restart 0) at {stamp(-9000)[:19]}: python -m rig.runtime ...",
        f"{stamp(-9000)} supervisor[7] INFO started act_a8 pid 100",
        f"{stamp(-3000)} supervisor[7] WARNING act_wf killed by SIGKILL (last log line: x); {then}",  # another node
        f"{stamp(6.2)} supervisor[7] WARNING act_a8 killed by SIGKILL (last log line: {stamp(-5)} rig.runtime "
        f"INFO: act_a8: running (node id 5)); {then}",
        f"{stamp(7.0)} supervisor[7] INFO started act_wf pid 300",  # (not the one killed)
        f"{stamp(7.4 if standby else 215.0)} supervisor[7] INFO started act_a8 pid 200{took}",
    ]) + "\n")
    (logs / "act_a8.log").write_text("\n".join([
        f"{stamp(-8000)} rig.runtime INFO: act_a8: running (node id 5, 500 Hz, ...)",  # the dead process's
        f"--- rig supervisor: start act_a8 (a warm standby: ...) at {stamp(-2000)[:19]}: python ...",
        f"{stamp(12.9 if standby else 2400.0)} rig.runtime INFO: act_a8: running (node id 5, 500 Hz, ...)",
    ]) + "\n")
    return logs


@pytest.mark.parametrize("standby", [False, True], ids=["cold", "standby"])
def test_the_phases_of_a_restart_come_from_the_lines_after_the_kill(tmp_path, standby):
    ph = restart_phases(write_logs(tmp_path, standby=standby), "act_a8", T_KILL)
    assert ph is not None and list(ph) == ["seen", "started", "running"]
    want = (6.2, 7.4, 12.9) if standby else (6.2, 215.0, 2400.0)
    for k, w in zip(ph, want):  # (the lines are stamped to the millisecond)
        assert ph[k] * 1e3 == pytest.approx(w, abs=1.0), (k, ph)


def test_a_restart_not_logged_yet_has_no_phases(tmp_path):
    logs = write_logs(tmp_path, standby=True)
    (logs / "act_a8.log").write_text(f"{stamp(-8000)} rig.runtime INFO: act_a8: running (node id 5)\n")
    assert restart_phases(logs, "act_a8", T_KILL) is None  # only the dead process's running line
    assert restart_phases(logs, "daq1", T_KILL) is None  # never killed
    assert restart_phases(tmp_path / "nowhere", "act_a8", T_KILL) is None
