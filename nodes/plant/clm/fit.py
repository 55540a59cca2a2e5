"""Offline fit of the CLM's free parameters to eq. 45; writes fit.json beside this file.

The parameters the paper does not give are fitted by bounded least squares in two stages; the
stored fit.json was made by exactly these two commands, from the defaults of
:class:`nodes.plant.clm.design.ClmParams` with the volumes at their physical sizes
(V13 0.3, V21 0.2, V3 0.1, V45 0.1, V6 1.0 m3) and J_h 1, J_l 2 kg m2::

    python -m nodes.plant.clm.fit --steady-state   # the design split, PRs, map adaptation
    python -m nodes.plant.clm.fit --inertias --restarts 2 --budget-s 300   # J_h, J_l to eq. 45's n_h row

1. ``--steady-state``: the design inner-bypass fraction, the CDFS and HPC design pressure
   ratios and the map adaptation factors, so that the full model's steady-state gains
   ``-C J^-1 G`` equal eq. 45's ``-A^-1 B`` (with a small pull of the adaptation towards 0);
2. ``--inertias``: the spool inertias, so that the two-state reduction
   (:func:`nodes.plant.clm.linearise.linearise`) matches eq. 45's n_h row (A11, A12, B11..B13).

``--dynamics-only`` (inertias and volumes) and the default (everything) fit all ten entries;
they found no better engine (docs/clm.md). Each entry's error in the objective is weighed by
its row's size in eq. 45; the record keeps the relative errors ``(X - X45) / |X45|``. Nothing
is fitted to Fig. 13.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from nodes.plant.clm.design import FIT_FILE, ClmParams, DesignTargets
from nodes.plant.clm.linearise import A45, B45, linearise, relative_errors
from nodes.plant.clm.model import DYNAMIC, ClmCore
from rig.errors import ConfigError

#: name -> (lower, upper, log-scaled). The volumes are held to sizes a duct, a combustor or a
#: mixer of a 34 kg/s engine can have (docs/clm.md), and the two compressor-exit volumes to no
#: less than 0.15 m3, which keeps the fastest mode (and so the Euler substeps) within bounds.
BOUNDS: dict[str, tuple[float, float, bool]] = {
    "j_h": (0.05, 50.0, True),
    "j_l": (0.05, 50.0, True),
    "v13": (0.15, 1.0, True),
    "v21": (0.15, 0.5, True),
    "v3": (0.03, 0.5, True),
    "v45": (0.03, 0.5, True),
    "v6": (0.2, 2.0, True),
    "ib_frac": (0.05, 0.6, False),
    "pr_cdfs": (1.15, 1.6, False),
    "pr_hpc": (2.4, 3.4, False),
}
for _m in ("fan", "cdfs", "hpc"):
    for _k in ("kwn", "kwp", "ken", "kep"):
        BOUNDS[f"{_m}_{_k}"] = (-3.0, 3.0, False)
for _m in ("hpt", "lpt"):
    for _k in ("kwp", "kep"):
        BOUNDS[f"{_m}_{_k}"] = (-3.0, 3.0, False)
#: Each entry's scale in the fit's objective: the norm of its row of [A B] in eq. 45.
ROW_SCALE = np.concatenate([np.linalg.norm(np.hstack([A45, B45]), axis=1).repeat(2),
                            np.linalg.norm(np.hstack([A45, B45]), axis=1).repeat(3)])
#: Weight of the adaptation factors in the fit (a small pull towards the maps as they are).
REG = 0.02
NAMES = tuple(BOUNDS)
FAIL = 10.0


def _to_params(z: np.ndarray, base: ClmParams, names=NAMES) -> ClmParams:
    vals = {n: (math.exp(v) if BOUNDS[n][2] else float(v)) for n, v in zip(names, z)}
    return base.with_values(vals)


def _to_z(cp: ClmParams, names=NAMES) -> np.ndarray:
    return np.array([math.log(getattr(cp, n)) if BOUNDS[n][2] else getattr(cp, n) for n in names])


def _bounds(names=NAMES) -> tuple[np.ndarray, np.ndarray]:
    lo = [math.log(BOUNDS[n][0]) if BOUNDS[n][2] else BOUNDS[n][0] for n in names]
    hi = [math.log(BOUNDS[n][1]) if BOUNDS[n][2] else BOUNDS[n][1] for n in names]
    return np.array(lo), np.array(hi)


def residuals(cp: ClmParams, tg: DesignTargets, f: float, core: ClmCore | None = None) -> np.ndarray:
    """The ten relative errors of A and B against eq. 45 (FAIL each where the model has none);
    ``core``: an engine with the same maps to retime (when only the dynamics change)."""
    try:
        lin = linearise(core.retimed(cp) if core is not None else ClmCore(cp, tg), f)
    except (ConfigError, ValueError, ZeroDivisionError, np.linalg.LinAlgError):
        return np.full(10, FAIL)
    ea, eb = relative_errors(lin)
    r = np.concatenate([ea.ravel(), eb.ravel()])
    if not np.all(np.isfinite(r)) or np.any(lin.eigenvalues.real >= 0):
        return np.full(10, FAIL)
    return r


class _Budget(Exception):
    pass


#: The entries of [A.ravel(), B.ravel()] of the n_h row (A11, A12, B11, B12, B13).
NH_ROW = (0, 1, 4, 5, 6)
#: What ``--inertias`` fits.
INERTIAS = ("j_h", "j_l")


def fit(base: ClmParams, tg: DesignTargets, f: float, restarts: int, budget_s: float, seed: int = 0,
        save=None, names=NAMES, entries=tuple(range(10)), out=sys.stderr):
    """Bounded least squares of ``names`` from ``base`` (and ``restarts`` random starts) for at
    most ``budget_s``; ``save(params, residuals)`` is called at each new best."""
    lo, hi = _bounds(names)
    core = ClmCore(base, tg) if set(names) <= set(DYNAMIC) else None
    rng = np.random.default_rng(seed)
    best: list = [math.inf, base, None]
    t0 = time.monotonic()
    starts = [np.clip(_to_z(base, names), lo, hi)] + [lo + (hi - lo) * rng.random(len(lo)) for _ in range(restarts)]
    n_eval = [0]

    def fun(z):
        if time.monotonic() - t0 > budget_s:
            raise _Budget
        n_eval[0] += 1
        cp = _to_params(z, base, names)
        r = residuals(cp, tg, f, core)
        # the objective weighs each entry's error by its row's size in eq. 45 (not by the entry's
        # own, so that the small couplings A12, A21 do not swamp the rest); the record keeps the
        # relative errors
        obj = (r * np.abs(np.concatenate([A45.ravel(), B45.ravel()])) / ROW_SCALE)[list(entries)]
        cost = float(np.sum(obj ** 2))
        if cost < best[0]:
            best[:] = [cost, cp, r]
            if save is not None:
                save(cp, r)
        print(f"\rfit: {n_eval[0]} evaluations, max |relative error| {float(np.abs(r).max()):.3f}, "
              f"objective {cost:.4g} (best {best[0]:.4g}), {time.monotonic() - t0:.0f} s   ", end="", file=out, flush=True)
        pull = [REG * v for n, v in zip(names, z) if n[-3:] in ("kwn", "kwp", "ken", "kep")]
        return np.concatenate([obj, pull])

    for z0 in starts:
        try:
            least_squares(fun, z0, bounds=(lo, hi), x_scale="jac", diff_step=1e-3, xtol=1e-10, ftol=1e-10)
        except _Budget:
            break
    print(file=out)
    return best[1], best[2]


#: What ``--steady-state`` fits: the design split and pressure ratios, and the map adaptation.
STATIC = tuple(n for n in NAMES if n not in DYNAMIC)


def dc_residuals(cp: ClmParams, tg: DesignTargets, f: float) -> np.ndarray:
    """The six relative errors of the full model's steady-state gains ``-C J^-1 G`` against
    eq. 45's ``-A^-1 B`` (FAIL each where the model has none or is unstable)."""
    from nodes.plant.clm.linearise import jacobian

    try:
        J, G, C = jacobian(ClmCore(cp, tg), f)
        if np.any(np.linalg.eigvals(J).real >= 0):
            return np.full(6, FAIL)
        dc = -C @ np.linalg.solve(J, G)
    except (ConfigError, ValueError, ZeroDivisionError, np.linalg.LinAlgError):
        return np.full(6, FAIL)
    dc45 = -np.linalg.solve(A45, B45)
    return ((dc - dc45) / np.abs(dc45)).ravel()


def fit_steady_state(base: ClmParams, tg: DesignTargets, f: float) -> ClmParams:
    """Stage 1: the ``STATIC`` parameters so that the steady-state gains are eq. 45's (with the
    pull of ``REG`` on the adaptation factors towards the maps as they are)."""
    lo, hi = _bounds(STATIC)

    def fun(z):
        pull = [REG * v for n, v in zip(STATIC, z) if n[-3:] in ("kwn", "kwp", "ken", "kep")]
        return np.concatenate([dc_residuals(_to_params(z, base, STATIC), tg, f), pull])

    res = least_squares(fun, np.clip(_to_z(base, STATIC), lo, hi), bounds=(lo, hi), diff_step=1e-4)
    return _to_params(res.x, base, STATIC)


def write_fit(cp: ClmParams, r: np.ndarray, path=FIT_FILE) -> None:
    data = {
        "about": "CLM parameters fitted to eq. 45 by nodes/plant/clm/fit.py; residuals (X - X45)/|X45| of A, B",
        "params": {n: getattr(cp, n) for n in NAMES},
        "bounds": {n: list(b[:2]) for n, b in BOUNDS.items()},
        "residuals": {"A": np.asarray(r[:4]).reshape(2, 2).tolist(), "B": np.asarray(r[4:]).reshape(2, 3).tolist()},
        "max_abs_residual": float(np.abs(r).max()),
    }
    Path(path).write_text(json.dumps(data, indent=1) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--restarts", type=int, default=0)
    ap.add_argument("--budget-s", type=float, default=1800.0, help="stop after this long (default 1800 s)")
    ap.add_argument("--dynamics-only", action="store_true", help="fit the inertias and volumes only")
    ap.add_argument("--inertias", action="store_true",
                    help="fit the spool inertias only, to eq. 45's n_h row (the volumes as they are)")
    ap.add_argument("--steady-state", action="store_true",
                    help="stage 1: fit the design split, pressure ratios and map adaptation to eq. 45's steady-state gains")
    ap.add_argument("--from-defaults", action="store_true", help="start at ClmParams() rather than fit.json")
    ap.add_argument("-o", "--out", default=str(FIT_FILE), help="where to write the fit (default: fit.json)")
    args = ap.parse_args(argv)
    base = ClmParams() if args.from_defaults or not FIT_FILE.exists() else ClmParams.fitted()
    tg, f = DesignTargets(), 0.185
    save = lambda cp, r: write_fit(cp, r, args.out)  # noqa: E731
    if args.steady_state:
        cp = fit_steady_state(base, tg, f)
        r = residuals(cp, tg, f)
        save(cp, r)
        print("steady-state gains, relative errors:", np.round(dc_residuals(cp, tg, f), 6).tolist())
    else:
        names = INERTIAS if args.inertias else DYNAMIC if args.dynamics_only else NAMES
        entries = NH_ROW if args.inertias else tuple(range(10))
        cp, r = fit(base, tg, f, args.restarts, args.budget_s, save=save, names=names, entries=entries)
    print(json.dumps({"A": np.asarray(r[:4]).reshape(2, 2).tolist(), "B": np.asarray(r[4:]).reshape(2, 3).tolist()}),
          f"max {float(np.abs(r).max()):.4f} -> {args.out}")
    return 0


if __name__ == "__main__":  # pragma: no cover - offline tool
    raise SystemExit(main())
