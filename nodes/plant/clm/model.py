"""The CLM's state equations (intercomponent volume method) and its engine for the plant.

States (SI, speeds as fractions of design):

====  ===================================================  =================================
x     name                                                 equation
====  ===================================================  =================================
0     n_h, HP spool (CDFS, HPC, HPT)                       J w dw/dt = eta_m P_HPT - P_CDFS - P_HPC
1     n_l, LP spool (fan, LPT)                             J w dw/dt = eta_m P_LPT - P_fan
2     P13, fan exit / outer bypass entry volume            dP/dt = R T13 / V (W_fan - W_ob - W_CDFS)
3     P21, CDFS exit / inner bypass entry volume           dP/dt = R T21 / V (W_CDFS - W_125 - W_HPC)
4, 5  P3, T4: HPC exit + combustor volume (energy, fuel)   mass and energy balances
6     P45, between the turbines                            dP/dt = R T45 / V (W_HPT - W_LPT)
7, 8  P6, T6: mixer + nozzle volume (three streams in)     mass and energy balances
====  ===================================================  =================================

The flows between volumes come from the components with the volumes' pressures: the
compressors from their maps (:class:`nodes.plant.clm.tables.CompressorMap`) at the pressure ratio
across them, the turbines from Stodola's ellipse law ``W sqrt(T) / P = K sqrt(1 - PR^-2)`` and
their maps' efficiencies, the outer bypass, the front VABI (A125) and the nozzle (A8) as
isentropic convergent passages. No iteration: one evaluation of :meth:`ClmCore.derivatives` is
a fixed sequence of lookups and formulas, integrated explicitly.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

from nodes.plant.clm.design import (
    CP_AIR,
    CP_GAS,
    LHV,
    R_GAS,
    ClmParams,
    DesignTargets,
    gamma,
    orifice_flux,
    solve_design,
)
from nodes.plant.clm.tables import CompressorMap, TurbineMap

#: The parameters that change the dynamics only (not the design point or the maps).
DYNAMIC = ("j_h", "j_l", "v13", "v21", "v3", "v45", "v6")
STATE_NAMES = ("n_h", "n_l", "p13_pa", "p21_pa", "p3_pa", "t4_k", "p45_pa", "p6_pa", "t6_k")
G_AIR = gamma(CP_AIR)
G_GAS = gamma(CP_GAS)
K_AIR = (G_AIR - 1.0) / G_AIR
K_GAS = (G_GAS - 1.0) / G_GAS


@dataclass(frozen=True)
class Flows:
    """Everything one evaluation computes besides the derivatives (for outputs and tests)."""

    w_fan: float
    w_ob: float
    w_cdfs: float
    w_ib: float
    w_hpc: float
    w_hpt: float
    w_lpt: float
    w_noz: float
    t5: float
    pi_t: float


class ClmCore:
    """The state equations about a solved design point; see the module docstring.

    Parameters
    ----------
    cp : ClmParams
    tg : DesignTargets
    """

    def __init__(self, cp: ClmParams, tg: DesignTargets):
        self.cp, self.tg = cp, tg
        d = self.design = solve_design(cp, tg)
        def comp(name, pr, eff):
            a = tuple(getattr(cp, f"{name}_{k}") for k in ("kwn", "kwp", "ken", "kep"))
            return CompressorMap(name, pr, eff, getattr(cp, f"{name}_nc"), getattr(cp, f"{name}_rline"), a)

        def turb(name, pr, eff):
            a = (getattr(cp, f"{name}_kwp"), getattr(cp, f"{name}_kep"))
            return TurbineMap(name, pr, eff, getattr(cp, f"{name}_np"), getattr(cp, f"{name}_pr"), a)

        self.fan = comp("fan", d.pr_fan, cp.eff_fan)
        self.cdfs = comp("cdfs", cp.pr_cdfs, cp.eff_cdfs)
        self.hpc = comp("hpc", cp.pr_hpc, cp.eff_hpc)
        self.hpt = turb("hpt", d.pr_hpt, cp.eff_hpt)
        self.lpt = turb("lpt", d.pr_lpt, cp.eff_lpt)
        # flow capacities so that the design point is an equilibrium
        self.a_ob = d.w_ob / orifice_flux(d.p13, d.t13, d.p6, G_AIR)
        self.cd_125 = d.w_ib / (tg.a125_m2 * orifice_flux(d.p21, d.t21, d.p6, G_AIR))
        self.k_hpt = d.w4 * math.sqrt(d.t4) / (d.p4 * math.sqrt(1.0 - d.pr_hpt ** -2))
        self.k_lpt = d.w4 * math.sqrt(d.t45) / (d.p45 * math.sqrt(1.0 - d.pr_lpt ** -2))
        self.g6 = gamma(d.cp6)
        self.cv6 = d.cp6 - R_GAS
        self.set_dynamics(cp)

    def set_dynamics(self, cp: ClmParams) -> None:
        """Take the inertias and volumes (and the rest of the parameters) from ``cp``; only the
        dynamics follow (the maps and the design point stay): use :meth:`retimed`."""
        self.cp = cp
        w_h = cp.nh_rpm * math.pi / 30.0
        w_l = cp.nl_rpm * math.pi / 30.0
        self.inv_jw2_h = 1.0 / (cp.j_h * w_h * w_h)
        self.inv_jw2_l = 1.0 / (cp.j_l * w_l * w_l)

    def retimed(self, cp: ClmParams) -> ClmCore:
        """The same engine with other inertias and volumes (``cp`` may differ from this one's
        parameters in ``DYNAMIC`` only): the design point and the maps are shared."""
        other = {k: v for k, v in cp.as_dict().items() if k not in DYNAMIC}
        if other != {k: v for k, v in self.cp.as_dict().items() if k not in DYNAMIC}:
            raise ValueError("ClmCore.retimed: only the inertias and volumes may change")
        twin = copy.copy(self)
        twin.set_dynamics(cp)
        return twin

    def x_design(self) -> list[float]:
        d = self.design
        return [1.0, 1.0, d.p13, d.p21, d.p3, d.t4, d.p45, d.p6, d.t6]

    def derivatives(self, x, wf: float, a8: float, a125: float) -> tuple[list[float], Flows]:
        """``dx/dt`` at state ``x`` with fuel flow ``wf`` (kg/s) and areas ``a8``, ``a125`` (m2)."""
        d, cp = self.design, self.cp
        n_h, n_l, p13, p21, p3, t4, p45, p6, t6 = x
        sqrt = math.sqrt
        # fan (LP spool), inlet at ambient
        wr, eff = self.fan(n_l, p13 / d.p2)
        w_fan = d.w2 * wr
        t13 = d.t2 * (1.0 + ((p13 / d.p2) ** K_AIR - 1.0) / eff)
        pw_fan = w_fan * CP_AIR * (t13 - d.t2)
        w_ob = self.a_ob * orifice_flux(p13, t13, p6, G_AIR)
        # CDFS (HP spool)
        th = sqrt(d.t13 / t13)
        wr, eff = self.cdfs(n_h * th, p21 / p13)
        w_cdfs = d.w_cdfs * wr * (p13 / d.p13) * th
        t21 = t13 * (1.0 + ((p21 / p13) ** K_AIR - 1.0) / eff)
        pw_cdfs = w_cdfs * CP_AIR * (t21 - t13)
        w_ib = self.cd_125 * a125 * orifice_flux(p21, t21, p6, G_AIR)
        # HPC
        th = sqrt(d.t21 / t21)
        wr, eff = self.hpc(n_h * th, p3 / p21)
        w_hpc = d.w_core * wr * (p21 / d.p21) * th
        t3 = t21 * (1.0 + ((p3 / p21) ** K_AIR - 1.0) / eff)
        pw_hpc = w_hpc * CP_AIR * (t3 - t21)
        # HPT, LPT
        p4 = p3 * (1.0 - cp.dp_burner)
        pr = p4 / p45
        fw, eff = self.hpt(n_h * sqrt(d.t4 / t4), pr)
        w_hpt = self.k_hpt * fw * p4 / sqrt(t4) * sqrt(max(1.0 - 1.0 / (pr * pr), 0.0))
        t45 = t4 * (1.0 - eff * (1.0 - pr ** -K_GAS))
        pw_hpt = w_hpt * CP_GAS * (t4 - t45)
        pr = p45 / p6
        fw, eff = self.lpt(n_l * sqrt(d.t45 / t45), pr)
        w_lpt = self.k_lpt * fw * p45 / sqrt(t45) * sqrt(max(1.0 - 1.0 / (pr * pr), 0.0))
        t5 = t45 * (1.0 - eff * (1.0 - pr ** -K_GAS))
        pw_lpt = w_lpt * CP_GAS * (t45 - t5)
        # nozzle
        w_noz = cp.cd_nozzle * a8 * orifice_flux(p6, t6, cp.p_amb_pa, self.g6)
        # volumes
        e3 = w_hpc * CP_AIR * t3 + wf * LHV * cp.eta_burner - w_hpt * CP_GAS * t4
        m3 = p3 * cp.v3 / (R_GAS * t4)
        cv_g = CP_GAS - R_GAS
        e6 = (w_ob * t13 + w_ib * t21) * CP_AIR + w_lpt * CP_GAS * t5 - w_noz * d.cp6 * t6
        m6 = p6 * cp.v6 / (R_GAS * t6)
        dx = [
            (cp.eta_mech * pw_hpt - pw_cdfs - pw_hpc) * self.inv_jw2_h / n_h,
            (cp.eta_mech * pw_lpt - pw_fan) * self.inv_jw2_l / n_l,
            R_GAS * t13 / cp.v13 * (w_fan - w_ob - w_cdfs),
            R_GAS * t21 / cp.v21 * (w_cdfs - w_ib - w_hpc),
            R_GAS / (cp.v3 * cv_g) * e3,
            (e3 - cv_g * t4 * (w_hpc + wf - w_hpt)) / (m3 * cv_g),
            R_GAS * t45 / cp.v45 * (w_hpt - w_lpt),
            R_GAS / (cp.v6 * self.cv6) * e6,
            (e6 - self.cv6 * t6 * (w_ob + w_ib + w_lpt - w_noz)) / (m6 * self.cv6),
        ]
        return dx, Flows(w_fan, w_ob, w_cdfs, w_ib, w_hpc, w_hpt, w_lpt, w_noz, t5, p4 / p6)
