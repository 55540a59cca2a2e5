"""``python -m rig.schedule_bench``: the schedule benchmark, which lives in :mod:`rig.bench.schedule`
(``rig bench schedule``); its names are importable from here as before."""

from __future__ import annotations

import sys

from rig.bench.schedule import (GOAL_P99_US, GOAL_RATIO, PERIOD_S, BenchNode, bare_loop, bench_config, lockstep_speed,
                                main, report, run, wake_errors)

__all__ = ["GOAL_P99_US", "GOAL_RATIO", "PERIOD_S", "BenchNode", "bare_loop", "bench_config", "lockstep_speed", "main",
           "report", "run", "wake_errors"]

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
