"""What the CLM's inertias, volumes and a fuel lag can do for eq. 45: an offline study behind
docs/clm.md ("What blocks 5 %"). It changes nothing in the model or in fit.json.

The inertias and volumes enter the state equations (:mod:`nodes.plant.clm.model`) only as a
factor of whole rows: n_h' carries 1/J_h, n_l' 1/J_l, P13' 1/V13, P21' 1/V21, P3' and T4'
1/V3, P45' 1/V45, P6' and T6' 1/V6. So the Jacobian of the engine with other inertias and
volumes is the stored engine's with its rows scaled, exactly (tested), and the two-state
reduction (:func:`nodes.plant.clm.linearise.reduce_oe`) can be fitted over them without
linearising again. A first-order lag ``tau_c`` between the fuel flow and the heat released
(fuel metering and combustion) is added as a tenth state.

    python -m nodes.plant.clm.study --bounds physical --entries all
    python -m nodes.plant.clm.study --bounds wide --entries all --tau-c0 0.02 --max-nfev 150
    python -m nodes.plant.clm.study --bounds physical --entries nh

``physical``: the volumes and inertias within fit.py's bounds, ``tau_c`` up to 50 ms. ``wide``:
up to 5 m3 of mixer and augmentor, J_h from 0.02 to 5 and J_l from 0.05 to 20 kg m2, the other
volumes from 0.03 or 0.05 m3, and ``tau_c`` up to 0.2 s.
The objective weighs each entry as :mod:`nodes.plant.clm.fit` does.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
from scipy.optimize import least_squares

from nodes.plant.clm.design import ClmParams, DesignTargets
from nodes.plant.clm.fit import BOUNDS as FIT_BOUNDS
from nodes.plant.clm.fit import NH_ROW, ROW_SCALE
from nodes.plant.clm.linearise import A45, B45, jacobian, reduce_oe
from nodes.plant.clm.model import DYNAMIC, ClmCore

#: The rows of the state equations that each dynamic parameter divides.
ROWS = {"j_h": (0,), "j_l": (1,), "v13": (2,), "v21": (3,), "v3": (4, 5), "v45": (6,), "v6": (7, 8)}
BOUNDS = {
    "physical": {**{n: FIT_BOUNDS[n][:2] for n in DYNAMIC}, "tau_c": (0.001, 0.05)},
    "wide": {"j_h": (0.02, 5.0), "j_l": (0.05, 20.0), "v13": (0.05, 1.0), "v21": (0.05, 0.5), "v3": (0.03, 0.5),
             "v45": (0.03, 0.5), "v6": (0.2, 5.0), "tau_c": (0.003, 0.2)},
}
NAMES = (*DYNAMIC, "tau_c")
ENTRIES = {"all": tuple(range(10)), "nh": NH_ROW}


def retimed(J0, G0, cp: ClmParams, values: dict[str, float]):
    """``(J, G)`` of the engine ``cp`` with the inertias and volumes of ``values`` (row scaling)."""
    s = np.ones(J0.shape[0])
    for name, rows in ROWS.items():
        s[list(rows)] = getattr(cp, name) / values.get(name, getattr(cp, name))
    return s[:, None] * J0, s[:, None] * G0


def with_fuel_lag(J, G, C, tau_c: float):
    """The model with the heat release lagging the fuel flow by ``tau_c`` (a tenth state, the
    fuel burnt, in the fuel input's units)."""
    n = J.shape[0]
    ja = np.zeros((n + 1, n + 1))
    ja[:n, :n], ja[:n, n], ja[n, n] = J, G[:, 0], -1.0 / tau_c
    ga = np.zeros((n + 1, G.shape[1]))
    ga[:n, 1:], ga[n, 0] = G[:, 1:], 1.0 / tau_c
    return ja, ga, np.hstack([C, np.zeros((C.shape[0], 1))])


def evaluate(J0, G0, C, cp: ClmParams, values: dict[str, float]) -> dict:
    """The two-state reduction of the engine with ``values`` against eq. 45."""
    J, G = retimed(J0, G0, cp, values)
    J, G, C = with_fuel_lag(J, G, C, values["tau_c"])
    ev = np.linalg.eigvals(J)
    A, B, rms = reduce_oe(J, G, C)
    r = np.concatenate([((A - A45) / np.abs(A45)).ravel(), ((B - B45) / np.abs(B45)).ravel()])
    return {"A": A, "B": B, "rel_err": r, "rms": rms, "stable": bool(np.all(ev.real < 0)),
            "eigenvalues": sorted(ev, key=lambda e: -e.real)}


def study(bounds: str, entries: str, max_nfev: int, tau_c0: float = 0.01) -> dict:
    """Bounded least squares of ``NAMES`` (log-scaled) from the stored fit and ``tau_c0``."""
    cp = ClmParams.fitted()
    J0, G0, C = jacobian(ClmCore(cp, DesignTargets()), 0.185)
    b = BOUNDS[bounds]
    lo, hi = (np.log([b[n][k] for n in NAMES]) for k in (0, 1))
    weight = np.abs(np.concatenate([A45.ravel(), B45.ravel()])) / ROW_SCALE
    rows = list(ENTRIES[entries])

    def values(z):
        return dict(zip(NAMES, np.exp(z).tolist()))

    def fun(z):
        e = evaluate(J0, G0, C, cp, values(z))
        return (e["rel_err"] * weight)[rows] if e["stable"] else np.full(len(rows), 10.0)

    z0 = np.clip(np.log([getattr(cp, n) for n in DYNAMIC] + [tau_c0]), lo, hi)
    sol = least_squares(fun, z0, bounds=(lo, hi), diff_step=1e-3, max_nfev=max_nfev)
    v = values(sol.x)
    e = evaluate(J0, G0, C, cp, v)
    r = e["rel_err"]
    return {"bounds": {n: list(b[n]) for n in NAMES}, "entries": entries, "params": {n: round(x, 5) for n, x in v.items()},
            "at_bound": [n for n, x in v.items() if math.isclose(x, b[n][0], rel_tol=1e-3) or math.isclose(x, b[n][1], rel_tol=1e-3)],
            "A": e["A"].round(4).tolist(), "B": e["B"].round(4).tolist(),
            "rel_err": r.round(4).tolist(), "max_abs_rel_err": round(float(np.abs(r).max()), 4),
            "max_abs_rel_err_fitted": round(float(np.abs(r[rows]).max()), 4),
            "within_5pct": int(np.sum(np.abs(r) <= 0.05)),
            "slowest_eigenvalues": [round(complex(x).real, 3) for x in e["eigenvalues"][:4]]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bounds", choices=tuple(BOUNDS), default="physical")
    ap.add_argument("--entries", choices=tuple(ENTRIES), default="all", help="all ten, or the n_h row")
    ap.add_argument("--max-nfev", type=int, default=200)
    ap.add_argument("--tau-c0", type=float, default=0.01, help="the fuel lag to start from (s)")
    args = ap.parse_args(argv)
    print(json.dumps(study(args.bounds, args.entries, args.max_nfev, args.tau_c0)))
    return 0


if __name__ == "__main__":  # pragma: no cover - offline tool
    raise SystemExit(main())
