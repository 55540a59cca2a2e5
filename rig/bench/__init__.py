"""The whole-rig benchmark: ``rig bench [--quick] [--json FILE] [--soak SECONDS] [--config FILE]``.

It runs the configured rig (every node in its own process, on the configured buses) the way
``rig up`` does, measures it from outside, and compares each figure with its goal. Phases:

1. **schedule check**: the bus-limited minimum basic cycle of the configured matrix
   (:meth:`rig.schedule.Schedule.min_cycle_s`: REF and the busiest cycle's frames back to back,
   worst-case stuffing; and with the layout's Tx enable intervals);
2. **lockstep**: the same nodes in one process in simulated time
   (:func:`rig.bench.schedule.lockstep_speed`), as a multiple of real time;
3. **broker**: latency and lossless throughput of the embedded bus, the quick form of
   :mod:`rig.bus.bench` (against a raw Unix-socket ping-pong measured in the same run);
4. **the rig**: ``rig up`` of the configuration, a settling time, then the measurement window
   (15 s with ``--quick``, 60 s, or ``--soak SECONDS``). Measured in the window:

   - per node, the runtime's own slot offset error (actual send time minus planned Tx trigger),
     REF jitter and step execution time (TET), from the raw samples each node writes at exit
     (``$RIG_RUNTIME_DUMP``, see :meth:`rig.runtime.RealTimeRunner.dump_samples`);
   - the wake-up error of a bare absolute-deadline loop (``due += cycle; sleep(due - now)``,
     :func:`rig.bench.schedule.bare_loop`) run in the same window at the same priority: the
     baseline, and the ratio of the p99s;
   - sensor-to-demand latency, the chain the profile names (``rig.profile.load().latency_probe``,
     :mod:`rig.bench.latency`): one monitor process (``python -m rig.bench --monitor``) listens
     on the buses and takes the broker timestamps: from a sample frame with counter k to the
     first demand frame after the DAQ frame whose sequence number is k (:func:`latencies`); with
     no probe in the profile the latency is reported as not measured;
   - plant TET and overruns, lost slots, late steps and overruns per node (counter deltas);
   - CPU of every process of the rig (supervisor, brokers, nodes), in % of one core, from
     ``/proc/PID/stat`` utime + stime over the window, and their total;
   - bus load per bus, from each broker's busy time over the window.

5. **minimum cycle**: the rig with the basic cycle lowered step by step (10, 8, 6, 5, 4 ms; the
   windows scaled in a generated configuration and DBC, :func:`write_cycle_config`), held 30 s
   each (5 s with ``--quick``); the search stops at the first cycle that loses a slot. The
   configured cycle counts as held when the measurement window of phase 4 lost none.

Goals (the schedule issue's; issue 9's were 300 us, 2x and 60 %): slot offset p99 <= 150 us with
a ratio <= 1.5; latency p99 <= 5 ms; the whole rig <= 35 % of one core; lockstep >= 20x real
time; 0 plant overruns in 10 min (checked only when the window lasts at least 600 s, i.e. in a
soak).

Samples a node keeps are bounded (its metrics rings hold the last 16384 samples of each kind):
when the raw samples do not reach back to the start of the window (a long soak), the figures of
the whole window are merged from the node's metrics files read every 10 s (one-minute windows):
the max is exact, the p99 is the worst window's (an upper bound of the p99 of the whole run),
the p50 the median of the windows'; ``exact`` says which applies.

The rooms: :mod:`~rig.bench.phases` (the plan and the five phases), :mod:`~rig.bench.session`
(one rig brought up and read), :mod:`~rig.bench.measure` (phases 4 and 5),
:mod:`~rig.bench.latency` (the probe's monitor and pairing), :mod:`~rig.bench.figures`
(percentiles, merges, counters, goals), :mod:`~rig.bench.machine` (CPU and the machine),
:mod:`~rig.bench.configs` (the configurations measured), :mod:`~rig.bench.report` (text and
Markdown) and :mod:`~rig.bench.schedule` (``rig bench schedule``, the bare loop, the lockstep
speed).
"""

from __future__ import annotations

from rig.bench.configs import base_config, bench_run_root, scaled_dbc_text, scaled_schedule, write_config, write_cycle_config
from rig.bench.figures import (GOAL_CPU_PCT, GOAL_LATENCY_P99_MS, GOAL_LOCKSTEP_X, GOAL_OVERRUN_WINDOW_S, GOAL_RATIO_P99,
                               GOAL_SLOT_P99_US, goals, merge_windows, pct)
from rig.bench.latency import MAX_SAMPLE_AGE_S, MonitorProcess, latencies, latency_floor_ms, monitor
from rig.bench.machine import cpu_pct, machine, machine_busy_s, proc_cpu_s, realtime_processes
from rig.bench.measure import SNAPSHOT_PERIOD_S, hold_cycle, measure_rig
from rig.bench.phases import DEFAULT_CYCLES_MS, REQUIRED_KEYS, Plan, run
from rig.bench.progress import Progress
from rig.bench.report import markdown, report
from rig.bench.session import RigSession

__all__ = ["DEFAULT_CYCLES_MS", "GOAL_CPU_PCT", "GOAL_LATENCY_P99_MS", "GOAL_LOCKSTEP_X", "GOAL_OVERRUN_WINDOW_S",
           "GOAL_RATIO_P99", "GOAL_SLOT_P99_US", "MAX_SAMPLE_AGE_S", "REQUIRED_KEYS", "SNAPSHOT_PERIOD_S",
           "MonitorProcess", "Plan", "Progress", "RigSession", "base_config", "bench_run_root", "cpu_pct", "goals",
           "hold_cycle", "latencies", "latency_floor_ms", "machine", "machine_busy_s", "markdown", "measure_rig",
           "merge_windows", "monitor", "pct", "proc_cpu_s", "realtime_processes", "report", "run", "scaled_dbc_text",
           "scaled_schedule", "write_config", "write_cycle_config"]
