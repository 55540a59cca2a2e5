"""The CLM's parameters and its design point (a forward cycle calculation, done once).

The design point is the rig's ``[plant.engine]`` design point: n_h = 100 %, A8 and A125 at
their design areas, pi_t = ``pi_t_design``, the turbine outlet (mixer) pressure
``p_out_design_kpa`` and the LPT outlet temperature ``t_gas_design_k``. The cycle is solved for
those: the fan pressure ratio from the pressures, the combustor exit temperature T4 (brentq) from
the LPT outlet temperature, the flows from the power balances, and the engine's size (the fuel
flow) from the nozzle: A8 at design must pass the engine's flow. Every map, orifice and
turbine flow capacity is then scaled so that the design point is an exact equilibrium of the
state equations (:mod:`nodes.plant.clm.model`).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

from scipy.optimize import brentq

from rig.errors import ConfigError

#: Gas constants (J/kg/K): air on the cold side, combustion gas on the hot side (constant cp).
R_GAS = 287.05
CP_AIR = 1004.5
CP_GAS = 1148.0
#: Fuel lower heating value (J/kg), kerosene.
LHV = 43.0e6
#: The stored fit (nodes/plant/clm/fit.py writes it).
FIT_FILE = Path(__file__).resolve().parent / "fit.json"


def gamma(cp: float) -> float:
    return cp / (cp - R_GAS)


@dataclass(frozen=True)
class ClmParams:
    """What the CLM assumes. ``FITTED`` are set by :mod:`nodes.plant.clm.fit` (fit.json); the rest
    are textbook values (docs/clm.md gives each one's source)."""

    # ambient / inlet: sea-level static, ISA, no inlet loss
    p_amb_pa: float = 101325.0
    t_amb_k: float = 288.15
    # design pressure ratios of the CDFS and the HPC (the fan's follows from the pressures)
    pr_cdfs: float = 1.35
    pr_hpc: float = 3.0
    # design isentropic efficiencies
    eff_fan: float = 0.86
    eff_cdfs: float = 0.85
    eff_hpc: float = 0.86
    eff_hpt: float = 0.88
    eff_lpt: float = 0.89
    # combustor: pressure loss fraction, combustion efficiency
    dp_burner: float = 0.05
    eta_burner: float = 0.99
    eta_mech: float = 0.99
    #: nozzle discharge coefficient (A8 is the geometric throat area)
    cd_nozzle: float = 0.97
    #: inner bypass (through A125) as a fraction of the CDFS flow, at design
    ib_frac: float = 0.20
    # spool design speeds (rpm); n_h's is [plant.sensors.nh].design_rpm of config/rig.toml
    nh_rpm: float = 15000.0
    nl_rpm: float = 10000.0
    # FITTED: spool inertias (kg m2) and volumes (m3)
    j_h: float = 1.0
    j_l: float = 2.0
    v13: float = 0.2
    v21: float = 0.1
    v3: float = 0.1
    v45: float = 0.1
    v6: float = 1.0
    # where the design point sits on each unscaled map: the compressors at pyCycle's own map
    # design points (the maps' ``defaults``); the turbines' defaults (Np 100, PR 6) are nodes of
    # their tables, where the bilinear interpolation has a kink, so the design point is put in
    # the middle of the cell next to them (Np 95, PR 5.125)
    fan_nc: float = 0.99
    fan_rline: float = 2.2
    cdfs_nc: float = 1.0
    cdfs_rline: float = 2.15
    hpc_nc: float = 0.976
    hpc_rline: float = 2.05
    hpt_np: float = 95.0
    hpt_pr: float = 5.125
    lpt_np: float = 95.0
    lpt_pr: float = 5.125
    # FITTED: map adaptation factors (0 = the map as it is). A compressor's flow and efficiency
    # are multiplied by (1 + kwn (Nc_rel - 1) + kwp (PR / PR_des - 1)) and (1 + ken (Nc_rel - 1)
    # + kep (PR / PR_des - 1)); a turbine's Stodola flow by (1 + kwp (PR / PR_des - 1)) and its
    # efficiency by (1 + kep (PR / PR_des - 1)).
    fan_kwn: float = 0.0
    fan_kwp: float = 0.0
    fan_ken: float = 0.0
    fan_kep: float = 0.0
    cdfs_kwn: float = 0.0
    cdfs_kwp: float = 0.0
    cdfs_ken: float = 0.0
    cdfs_kep: float = 0.0
    hpc_kwn: float = 0.0
    hpc_kwp: float = 0.0
    hpc_ken: float = 0.0
    hpc_kep: float = 0.0
    hpt_kwp: float = 0.0
    hpt_kep: float = 0.0
    lpt_kwp: float = 0.0
    lpt_kep: float = 0.0

    def with_values(self, values: dict[str, float]) -> ClmParams:
        known = {f.name for f in fields(self)}
        bad = sorted(set(values) - known)
        if bad:
            raise ConfigError(f"{FIT_FILE.name}: unknown CLM parameter {bad[0]!r}")
        return replace(self, **{k: float(v) for k, v in values.items()})

    @classmethod
    def fitted(cls, path: Path = FIT_FILE) -> ClmParams:
        """The defaults with the stored fit applied (fit.json's ``params``)."""
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{path}: cannot read the CLM fit ({exc}); run python -m nodes.plant.clm.fit") from None
        return cls().with_values(data["params"])

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


@dataclass(frozen=True)
class DesignTargets:
    """The rig's design point ([plant.engine]) that the CLM is solved for."""

    pi_t: float = 4.0
    p_out_pa: float = 250e3
    t_gas_k: float = 1050.0
    a8_m2: float = 0.09712
    a125_m2: float = 0.01370

    @classmethod
    def from_engine(cls, p) -> DesignTargets:
        return cls(pi_t=p.pi_t_design, p_out_pa=p.p_out_design_kpa * 1e3, t_gas_k=p.t_gas_design_k,
                   a8_m2=p.a8_design_m2, a125_m2=p.a125_design_m2)


@dataclass(frozen=True)
class Design:
    """The solved design point: stations (Pa, K), flows (kg/s), powers (W)."""

    p2: float
    t2: float
    pr_fan: float
    p13: float
    t13: float
    p21: float
    t21: float
    p3: float
    t3: float
    p4: float
    t4: float
    p45: float
    t45: float
    p6: float
    t5: float
    t6: float
    cp6: float
    wf: float
    w2: float
    w_ob: float
    w_cdfs: float
    w_ib: float
    w_core: float
    w4: float
    w6: float
    pr_hpt: float
    pr_lpt: float
    pw_fan: float
    pw_cdfs: float
    pw_hpc: float


def compressor_exit(t_in: float, pr: float, eff: float) -> float:
    """Exit total temperature of a compressor (air)."""
    return t_in * (1.0 + (pr ** ((gamma(CP_AIR) - 1.0) / gamma(CP_AIR)) - 1.0) / eff)


def turbine_exit(t_in: float, pr: float, eff: float) -> float:
    """Exit total temperature of a turbine (gas)."""
    k = (gamma(CP_GAS) - 1.0) / gamma(CP_GAS)
    return t_in * (1.0 - eff * (1.0 - pr ** (-k)))


def orifice_flux(p_up: float, t_up: float, p_down: float, g: float) -> float:
    """Mass flow per unit effective area (kg/s/m2) of an isentropic convergent passage.

    .. math:: W / A = \\frac{p_0}{\\sqrt{T_0}} \\sqrt{\\frac{2\\gamma}{R(\\gamma-1)}
              (r^{2/\\gamma} - r^{(\\gamma+1)/\\gamma})}, \\quad r = \\max(p/p_0, r^*)

    Negative (reverse flow) when ``p_down > p_up``.
    """
    if p_down > p_up:
        return -orifice_flux(p_down, t_up, p_up, g)
    r = p_down / p_up
    r_crit = (2.0 / (g + 1.0)) ** (g / (g - 1.0))
    if r < r_crit:
        r = r_crit
    phi = math.sqrt(2.0 * g / (R_GAS * (g - 1.0)) * (r ** (2.0 / g) - r ** ((g + 1.0) / g)))
    return p_up / math.sqrt(t_up) * phi


def _cycle(cp: ClmParams, tg: DesignTargets, t4: float, wf: float) -> Design:
    p2, t2 = cp.p_amb_pa, cp.t_amb_k
    p6 = tg.p_out_pa
    p4 = tg.pi_t * p6
    p3 = p4 / (1.0 - cp.dp_burner)
    pr_fan = p3 / (p2 * cp.pr_cdfs * cp.pr_hpc)
    p13 = p2 * pr_fan
    p21 = p13 * cp.pr_cdfs
    t13 = compressor_exit(t2, pr_fan, cp.eff_fan)
    t21 = compressor_exit(t13, cp.pr_cdfs, cp.eff_cdfs)
    t3 = compressor_exit(t21, cp.pr_hpc, cp.eff_hpc)
    q = wf * LHV * cp.eta_burner
    w_core = (q - wf * CP_GAS * t4) / (CP_GAS * t4 - CP_AIR * t3)
    w4 = w_core + wf
    w_cdfs = w_core / (1.0 - cp.ib_frac)
    w_ib = w_cdfs - w_core
    pw_cdfs = w_cdfs * CP_AIR * (t21 - t13)
    pw_hpc = w_core * CP_AIR * (t3 - t21)
    t45 = t4 - (pw_cdfs + pw_hpc) / (cp.eta_mech * w4 * CP_GAS)
    k = (gamma(CP_GAS) - 1.0) / gamma(CP_GAS)
    pr_hpt = (1.0 - (1.0 - t45 / t4) / cp.eff_hpt) ** (-1.0 / k)
    pr_lpt = tg.pi_t / pr_hpt
    t5 = turbine_exit(t45, pr_lpt, cp.eff_lpt)
    pw_fan = cp.eta_mech * w4 * CP_GAS * (t45 - t5)
    w2 = pw_fan / (CP_AIR * (t13 - t2))
    w_ob = w2 - w_cdfs
    w6 = w_ob + w_ib + w4
    cp6 = ((w_ob + w_ib) * CP_AIR + w4 * CP_GAS) / w6
    t6 = (w_ob * CP_AIR * t13 + w_ib * CP_AIR * t21 + w4 * CP_GAS * t5) / (w6 * cp6)
    return Design(p2=p2, t2=t2, pr_fan=pr_fan, p13=p13, t13=t13, p21=p21, t21=t21, p3=p3, t3=t3, p4=p4, t4=t4,
                  p45=p4 / pr_hpt, t45=t45, p6=p6, t5=t5, t6=t6, cp6=cp6, wf=wf, w2=w2, w_ob=w_ob, w_cdfs=w_cdfs,
                  w_ib=w_ib, w_core=w_core, w4=w4, w6=w6, pr_hpt=pr_hpt, pr_lpt=pr_lpt, pw_fan=pw_fan,
                  pw_cdfs=pw_cdfs, pw_hpc=pw_hpc)


def solve_design(cp: ClmParams, tg: DesignTargets) -> Design:
    """The design point (see the module docstring); a ConfigError if the targets admit none."""
    try:
        t4 = brentq(lambda t: _cycle(cp, tg, t, 1.0).t5 - tg.t_gas_k, tg.t_gas_k + 50.0, 2400.0, xtol=1e-10)
    except ValueError:
        raise ConfigError(f"CLM design: no combustor temperature gives an LPT outlet of {tg.t_gas_k} K "
                          f"at pi_t = {tg.pi_t}") from None
    unit = _cycle(cp, tg, t4, 1.0)
    # the engine's size: the nozzle at design area passes the design flow (flows scale with wf)
    w6 = cp.cd_nozzle * tg.a8_m2 * orifice_flux(unit.p6, unit.t6, cp.p_amb_pa, gamma(unit.cp6))
    d = _cycle(cp, tg, t4, w6 / unit.w6)
    if not (d.w_ob > 0.0 and d.p13 > d.p6 and d.p21 > d.p6 and d.pr_fan > 1.0 and d.p45 > d.p6):
        raise ConfigError(f"CLM design: an inconsistent cycle (outer bypass {d.w_ob:.3g} kg/s, P13 {d.p13:.4g} Pa, "
                          f"P21 {d.p21:.4g} Pa, P6 {d.p6:.4g} Pa); change pr_cdfs, pr_hpc or ib_frac")
    return d
