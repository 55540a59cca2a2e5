"""Benchmark of the per-period cost of :meth:`nodes.core.controller.Controller.update`.

Run ``python -m nodes.core.bench [--steps N]``. Each row times ``update(0.002, y, r)`` for one
law, allocation and F-hat source during a closed-loop step response (plant eq. 45 advanced
between calls, outside the timed region), and prints the median and 99th percentile in
microseconds. Timing is measured here, never asserted by tests.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import numpy as np

from nodes.core.controller import Controller
from nodes.core.params import ControllerParams
from nodes.core.sim import discretise


def bench_one(params: ControllerParams, steps: int, dt: float = 0.002) -> tuple[float, float]:
    ctrl = Controller.from_params(params)
    ctrl.reset([0.0, 0.0])
    Ad, Bd = discretise(ctrl.A, ctrl.B, dt)
    F = np.array([1.0, 0.5, 1.0])
    x = np.zeros(ctrl.n)
    times = []
    clock = time.perf_counter_ns
    for k in range(steps):
        y = x.tolist()
        r = [0.0, 0.1] if k > 10 else [0.0, 0.0]
        t0 = clock()
        u = ctrl.update(dt, y, r)
        times.append(clock() - t0)
        x = Ad @ x + Bd @ (F * np.asarray(u))
    times.sort()
    return statistics.median(times) / 1e3, times[int(0.99 * (len(times) - 1))] / 1e3


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m nodes.core.bench", description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000, help="updates per row (default 3000 = 6 s at 500 Hz)")
    args = ap.parse_args(argv)
    base = ControllerParams()
    print(f"{'law':<5} {'allocation':<11} {'F-hat':<9} {'median us':>10} {'p99 us':>8}")
    for law in ("lqr", "smc", "ca", "asmc"):
        for alloc in ("eq34", "min_effort"):
            for src in ("fixed", "observer"):
                p = dataclasses.replace(base, law=law, allocation=alloc, fhat_source=src, fhat=[1.0, 0.5, 1.0])
                med, p99 = bench_one(p, args.steps)
                print(f"{law:<5} {alloc:<11} {src:<9} {med:>10.1f} {p99:>8.1f}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
