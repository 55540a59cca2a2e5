"""The mapping of ``[plant.engine] model = "fmu"``: plant quantities <-> the FMU's variables.

``config/fmu.toml`` maps the shipped engine FMU (``rig fmu build``)::

    [plant.engine]
    model = "fmu"
    fmu = "../build/engine.fmu"          # relative to the configuration file
    fmu_step = "plant"                   # or "default_experiment"

    [plant.engine.fmu_inputs]            # what the engine sees of each actuator
    wf = { variable = "Wf", unit = "kg/s" }
    a8 = { variable = "A8", unit = "m2" }
    a125 = { variable = "A125", unit = "m2" }

    [plant.engine.fmu_outputs]           # what the sensors measure
    nh_pct = { variable = "nh", unit = "%" }
    pi_t = { variable = "pi_t", unit = "1" }
    ...

- Inputs (``wf``, ``a8``, ``a125``) are the effective actuator positions in the plant's units (kg/s,
  m2); the FMU gets ``scale * value + offset``. All three are required.
- Outputs (:data:`nodes.plant.engine.OUTPUTS`) are ``scale * fmu_value + offset`` in the plant's
  units (%, 1, kPa, kPa, K). ``nh_pct`` and ``pi_t`` are required; without ``p_out_kpa`` the
  turbine outlet pressure is held at ``p_out_design_kpa``, without ``p_in_kpa`` it is ``pi_t``
  times that, and without ``t_gas_k`` the gas temperature is the static map of ``t_gas_dx`` and
  ``t_gas_du`` (as the Python engine's).
- ``unit``, when given, must be the FMU variable's declared unit.
- ``fmu_parameters`` sets FMU parameters (name = number) before initialisation; ``fmu_x0``
  names the two parameters that take the initial normalised state ``[dn_h, dpi_t]``.
- ``fmu_step``: ``"plant"`` steps the FMU at the plant's step (``1 / step_rate_hz``);
  ``"default_experiment"`` at the FMU's ``DefaultExperiment stepSize``, which must divide the
  plant's step into a whole number of FMU steps.

These checks need no FMU (:func:`check_static`, at load); :mod:`nodes.plant.fmu.engine` checks
names, causality, type and unit against the FMU's model description when it opens it.
"""

from __future__ import annotations

from dataclasses import dataclass

from rig.config import num

#: Plant inputs (the actuators, in model input order) and their units.
INPUT_UNITS = {"wf": "kg/s", "a8": "m2", "a125": "m2"}
#: Plant outputs and their units; the first two are required.
OUTPUT_UNITS = {"nh_pct": "%", "pi_t": "1", "p_in_kpa": "kPa", "p_out_kpa": "kPa", "t_gas_k": "K"}
REQUIRED_OUTPUTS = ("nh_pct", "pi_t")
STEP_MODES = ("plant", "default_experiment")


@dataclass(frozen=True)
class FmuVariable:
    """``{ variable = "NAME", unit = "...", scale = 1.0, offset = 0.0 }``: one mapped variable."""

    variable: str = num(expect="the name of a variable of the FMU")
    unit: str = ""
    scale: float = num(1.0, check=lambda v: v != 0.0, expect="a non-zero number")
    offset: float = 0.0


def check_static(eng, where) -> None:
    """The checks of an FMU mapping that need no FMU; raises ``where.child(...).error``."""
    fmu_keys = ("fmu_inputs", "fmu_outputs", "fmu_parameters", "fmu_x0")
    if eng.model != "fmu":
        if eng.fmu:
            raise where.child("fmu").error(f'no fmu with model = {eng.model!r} (set model = "fmu")', eng.fmu)
        for k in fmu_keys:
            if getattr(eng, k):
                raise where.child(k).error(f'nothing with model = {eng.model!r} (set model = "fmu")', getattr(eng, k))
        return
    if not eng.fmu:
        raise where.child("fmu").error('the path of an .fmu file (model = "fmu")')
    if eng.fmu_step not in STEP_MODES:
        raise where.child("fmu_step").error(" or ".join(f'"{s}"' for s in STEP_MODES), eng.fmu_step)
    for key, names, required in (("fmu_inputs", INPUT_UNITS, tuple(INPUT_UNITS)),
                                 ("fmu_outputs", OUTPUT_UNITS, REQUIRED_OUTPUTS)):
        table = getattr(eng, key)
        for k in table:
            if k not in names:
                raise where.child(key).child(k).error(f"one of {', '.join(names)}", k, raw=(
                    f"unknown plant quantity (known: {', '.join(names)})"))
        for k in required:
            if k not in table:
                raise where.child(key).child(k).error(f'a mapping {{ variable = "..." }} for {k} ({names[k]})')
    if eng.fmu_x0 and len(eng.fmu_x0) != 2:
        raise where.child("fmu_x0").error("2 parameter names (initial dn_h, dpi_t)", eng.fmu_x0)
