"""Component maps of the CLM: pyCycle's tables (maps/pycycle_maps.npz, Apache-2.0, see
maps/NOTICE), scaled to the design point and resampled once onto regular grids, so that a
lookup in the step is a bilinear interpolation in plain ``math`` on Python lists.

A compressor map is given by pyCycle over (corrected speed Nc, R-line); the volume method
knows the pressure ratio (from the volumes' pressures) and the speed, so the table is inverted
offline along each speed line: :class:`CompressorMap` answers (Nc, PR) -> (Wc, efficiency).
Beyond a speed line's ends (surge and choke lines) the R-line is held at the end. Scaling as in
pyCycle / NPSS: ``Nc_map = Nc_rel Nc_map_des``, ``PR_map - 1 = s_PR (PR - 1)``,
``Wc = s_W Wc_map``, ``eff = s_eff eff_map``.

A turbine's efficiency comes from its map over (corrected speed Np, PR) (:class:`TurbineMap`);
its flow from Stodola's ellipse law (the maps are choked over their whole range).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import RegularGridInterpolator

MAPS_FILE = Path(__file__).resolve().parent / "maps" / "pycycle_maps.npz"
#: Points of the regular grids the maps are resampled onto (per axis).
GRID = 81


def load_raw(name: str) -> dict[str, np.ndarray]:
    """The arrays of one pyCycle map (``fan``, ``cdfs``, ``hpc``, ``hpt``, ``lpt``)."""
    with np.load(MAPS_FILE) as z:
        return {k.removeprefix(name + "_"): z[k] for k in z.files if k.startswith(name + "_")}


@dataclass
class Grid2:
    """Two tables on one regular grid ``x0 + i dx``, ``y0 + j dy``, looked up together."""

    x0: float
    dx: float
    nx: int
    y0: float
    dy: float
    ny: int
    a: list[float]
    b: list[float]

    @classmethod
    def build(cls, xs: np.ndarray, ys: np.ndarray, a: np.ndarray, b: np.ndarray) -> Grid2:
        return cls(float(xs[0]), float(xs[1] - xs[0]), len(xs), float(ys[0]), float(ys[1] - ys[0]), len(ys),
                   a.ravel().tolist(), b.ravel().tolist())

    def __call__(self, x: float, y: float) -> tuple[float, float]:
        """Bilinear interpolation of both tables (linear extrapolation by the edge cells)."""
        fx = (x - self.x0) / self.dx
        i = int(fx)
        i = 0 if i < 0 else (self.nx - 2 if i > self.nx - 2 else i)
        fx -= i
        fy = (y - self.y0) / self.dy
        j = int(fy)
        j = 0 if j < 0 else (self.ny - 2 if j > self.ny - 2 else j)
        fy -= j
        k = i * self.ny + j
        ny = self.ny
        a, b = self.a, self.b
        a0 = a[k] + (a[k + 1] - a[k]) * fy
        a1 = a[k + ny] + (a[k + ny + 1] - a[k + ny]) * fy
        b0 = b[k] + (b[k + 1] - b[k]) * fy
        b1 = b[k + ny] + (b[k + ny + 1] - b[k + ny]) * fy
        return a0 + (a1 - a0) * fx, b0 + (b1 - b0) * fx


def _invert_speed_lines(raw: dict[str, np.ndarray], nc_grid: np.ndarray, pr_grid: np.ndarray):
    """Wc and efficiency on (nc_grid x pr_grid): along each speed line R-line as a function of PR."""
    nc, rl = raw["nc"], raw["rline"]
    wc_out = np.empty((len(nc_grid), len(pr_grid)))
    eff_out = np.empty_like(wc_out)
    lines = {k: RegularGridInterpolator((nc, rl), raw[k])(np.stack(np.meshgrid(nc_grid, rl, indexing="ij"), axis=-1))
             for k in ("PRmap", "WcMap", "effMap")}
    for i in range(len(nc_grid)):
        pr_line, wc_line, eff_line = lines["PRmap"][i], lines["WcMap"][i], lines["effMap"][i]
        # PR falls along the R-line (surge at R = 1, choke at the last): interpolate in reverse
        r_of_pr = np.interp(pr_grid, pr_line[::-1], rl[::-1])
        wc_out[i] = np.interp(r_of_pr, rl, wc_line)
        eff_out[i] = np.interp(r_of_pr, rl, eff_line)
    return wc_out, eff_out


class CompressorMap:
    """A pyCycle compressor map scaled so that (Nc_rel = 1, PR = pr_des) is (Wc_rel = 1, eff_des).

    Parameters
    ----------
    name : str
        ``fan``, ``cdfs`` (pyCycle's LPC map) or ``hpc``.
    pr_des, eff_des : float
        Design pressure ratio and isentropic efficiency.
    nc_map_des, rline_des : float
        Where on the unscaled map the design point sits.
    adapt : (kwn, kwp, ken, kep)
        Adaptation factors: flow times ``1 + kwn (Nc_rel - 1) + kwp (PR / pr_des - 1)``,
        efficiency times ``1 + ken (Nc_rel - 1) + kep (PR / pr_des - 1)``.
    """

    def __init__(self, name: str, pr_des: float, eff_des: float, nc_map_des: float, rline_des: float,
                 adapt: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)):
        raw = load_raw(name)
        self.name = name
        self.source = str(raw["source"])
        nc, rl = raw["nc"], raw["rline"]
        pr_map_des = float(_bilinear(nc, rl, raw["PRmap"], nc_map_des, rline_des))
        wc_map_des = float(_bilinear(nc, rl, raw["WcMap"], nc_map_des, rline_des))
        eff_map_des = float(_bilinear(nc, rl, raw["effMap"], nc_map_des, rline_des))
        self.nc_map_des = nc_map_des
        self.s_pr = (pr_map_des - 1.0) / (pr_des - 1.0)
        self.pr_des = pr_des
        lo, hi = float(nc[0]), float(nc[-1])
        nc_grid = np.linspace(max(lo, 0.6 * nc_map_des), min(hi, 1.15 * nc_map_des), GRID)
        pr_grid = np.linspace(float(raw["PRmap"].min()), float(raw["PRmap"].max()), GRID)
        wc, eff = _invert_speed_lines(raw, nc_grid, pr_grid)
        # the table in scaled terms: axes Nc_rel and PR, values Wc_rel and efficiency
        self.table = Grid2.build(nc_grid / nc_map_des, 1.0 + (pr_grid - 1.0) / self.s_pr,
                                 wc / wc_map_des, eff * (eff_des / eff_map_des))
        self.eff_des = eff_des
        # the inverted grid does not pass exactly through the design point: rescale so it does
        w1, e1 = self.table(1.0, pr_des)
        self.table.a = [v / w1 for v in self.table.a]
        self.table.b = [v * eff_des / e1 for v in self.table.b]
        self.kwn, self.kwp, self.ken, self.kep = (float(k) for k in adapt)
        self.inv_pr_des = 1.0 / pr_des

    def __call__(self, nc_rel: float, pr: float) -> tuple[float, float]:
        """(Wc / Wc_des, efficiency) at relative corrected speed ``nc_rel`` and pressure ratio ``pr``."""
        w, e = self.table(nc_rel, pr)
        dn = nc_rel - 1.0
        dp = pr * self.inv_pr_des - 1.0
        return w * (1.0 + self.kwn * dn + self.kwp * dp), e * (1.0 + self.ken * dn + self.kep * dp)


class TurbineMap:
    """A pyCycle turbine map's efficiency, scaled so that (Np_rel = 1, PR = pr_des) gives ``eff_des``,
    and the adaptation of the turbine's flow (``kwp``) and efficiency (``kep``) with PR."""

    def __init__(self, name: str, pr_des: float, eff_des: float, np_map_des: float, pr_map_des: float,
                 adapt: tuple[float, float] = (0.0, 0.0)):
        raw = load_raw(name)
        self.name = name
        self.source = str(raw["source"])
        npm, prm, effm = raw["np"], raw["pr"], raw["effMap"]
        eff_map_des = float(_bilinear(npm, prm, effm, np_map_des, pr_map_des))
        self.s_pr = (pr_map_des - 1.0) / (pr_des - 1.0)
        np_grid = np.linspace(float(npm[0]), float(npm[-1]), GRID)
        pr_grid = np.linspace(float(prm[0]), float(prm[-1]), GRID)
        gx, gy = np.meshgrid(np_grid, pr_grid, indexing="ij")
        eff = RegularGridInterpolator((npm, prm), effm)(np.stack([gx, gy], axis=-1))
        self.table = Grid2.build(np_grid / np_map_des, 1.0 + (pr_grid - 1.0) / self.s_pr,
                                 eff * (eff_des / eff_map_des), eff * 0.0)
        e1, _ = self.table(1.0, pr_des)
        self.table.a = [v * eff_des / e1 for v in self.table.a]
        self.kwp, self.kep = (float(k) for k in adapt)
        self.inv_pr_des = 1.0 / pr_des

    def __call__(self, np_rel: float, pr: float) -> tuple[float, float]:
        """(flow factor on Stodola's law, efficiency) at relative corrected speed and PR."""
        dp = pr * self.inv_pr_des - 1.0
        return 1.0 + self.kwp * dp, self.table(np_rel, pr)[0] * (1.0 + self.kep * dp)


def _bilinear(xs: np.ndarray, ys: np.ndarray, z: np.ndarray, x: float, y: float) -> float:
    """Bilinear interpolation on a (not necessarily regular) grid, clamped at the edges."""
    x = min(max(x, xs[0]), xs[-1])
    y = min(max(y, ys[0]), ys[-1])
    i = min(int(np.searchsorted(xs, x, side="right")) - 1, len(xs) - 2)
    j = min(int(np.searchsorted(ys, y, side="right")) - 1, len(ys) - 2)
    tx = (x - xs[i]) / (xs[i + 1] - xs[i])
    ty = (y - ys[j]) / (ys[j + 1] - ys[j])
    return float((1 - tx) * ((1 - ty) * z[i, j] + ty * z[i, j + 1]) + tx * ((1 - ty) * z[i + 1, j] + ty * z[i + 1, j + 1]))
