"""``rig fmu build``: the eq. 45 engine as an FMI 2.0 or 3.0 co-simulation FMU, from source.

The sources beside this module (``engine_model.c``, ``fmi2_engine.c``, ``fmi3_engine.c``) are
compiled with the machine's C compiler (``$CC``, else ``cc``, ``gcc``, ``clang``) against the FMI
headers that fmpy ships (``fmpy/c-code``: nothing is downloaded), and zipped with a model
description generated from :data:`VARIABLES` (the one table of names, value references, units
and start values; the C side has the same value references in ``engine_model.h``). The FMU
carries its sources too (``sources/``), so another tool can rebuild it for its own platform.

The start values are the defaults of ``config/rig.toml`` ``[plant.engine]``: with the mapping of
``config/fmu.toml`` the FMU plant is the Python engine (to 1e-9, tests/unit/test_plant_fmu.py).
"""

from __future__ import annotations

import os
import platform
import shutil
import subprocess
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

from rig.errors import ConfigError

SOURCE_DIR = Path(__file__).resolve().parent
MODEL_IDENTIFIER = "engine"
MODEL_NAME = "vce_engine_eq45"
#: FMI 2 GUID and FMI 3 instantiation token (the C wrappers check them).
TOKENS = {2: "{5f0e7a52-45e0-4c1b-9a62-7d2c1b3e4501}", 3: "{5f0e7a52-45e0-4c1b-9a62-7d2c1b3e4503}"}
SOURCES = {2: ("engine_model.c", "fmi2_engine.c"), 3: ("engine_model.c", "fmi3_engine.c")}
DESCRIPTION = ("The linear engine model of Yuan et al. 2021, eq. 45 (with the ERRATA of the paper: "
               "0.1 normalised = 1.85 %), integrated exactly for inputs held over each step")


@dataclass(frozen=True)
class Variable:
    """One model variable of the FMU."""

    name: str
    vr: int
    causality: str  #: input, output or parameter
    unit: str
    start: float | None
    description: str


def _params(prefix: str, vr0: int, values: list[float], what: str, unit: str = "1") -> list[Variable]:
    return [Variable(f"{prefix}{i}", vr0 + k, "parameter", unit, v, f"{what} {i}") for k, (i, v) in enumerate(values)]


#: Inputs, outputs and parameters, in model-description order (value references as engine_model.h).
VARIABLES: tuple[Variable, ...] = (
    Variable("Wf", 1, "input", "kg/s", 1.0, "fuel flow the engine sees (effective actuator position)"),
    Variable("A8", 2, "input", "m2", 0.09712, "nozzle throat area the engine sees"),
    Variable("A125", 3, "input", "m2", 0.01370, "front VABI area the engine sees"),
    Variable("nh", 10, "output", "%", None, "high-pressure spool speed"),
    Variable("pi_t", 11, "output", "1", None, "turbine expansion ratio"),
    Variable("p_in", 12, "output", "kPa", None, "turbine inlet pressure (pi_t p_out)"),
    Variable("p_out", 13, "output", "kPa", None, "turbine outlet pressure (held at design)"),
    Variable("T_gas", 14, "output", "K", None, "gas temperature at the thermocouple (assumed static map)"),
    *_params("a", 20, [(11, -6.746), (12, -0.306), (21, 0.128), (22, -6.594)], "eq. 45: A, row and column"),
    *_params("b", 30, [(11, 1.629), (12, 1.925), (13, 0.608), (21, 0.818), (22, 2.331), (23, -0.857)],
             "eq. 45: B, row and column (columns Wf, A8, A125)"),
    Variable("unit_fraction", 40, "parameter", "1", 0.185, "one normalised unit as a fraction of design (ERRATA 11)"),
    Variable("nh_design", 41, "parameter", "%", 100.0, "n_h at design"),
    Variable("pi_t_design", 42, "parameter", "1", 4.0, "pi_t at design (assumption)"),
    Variable("p_out_design", 43, "parameter", "kPa", 250.0, "turbine outlet pressure at design (assumption)"),
    Variable("T_gas_design", 44, "parameter", "K", 1050.0, "gas temperature at design (assumption)"),
    Variable("Wf_design", 45, "parameter", "kg/s", 1.0, "fuel flow at design (assumption)"),
    Variable("A8_design", 46, "parameter", "m2", 0.09712, "A8 at design"),
    Variable("A125_design", 47, "parameter", "m2", 0.01370, "A125 at design"),
    *_params("t_gas_dx", 50, [(1, 0.3), (2, 0.0)], "gas temperature map: weight of state"),
    *_params("t_gas_du", 52, [(1, 0.5), (2, 0.0), (3, 0.0)], "gas temperature map: weight of input"),
    Variable("x0_nh", 60, "parameter", "1", 0.0, "initial dn_h, normalised"),
    Variable("x0_pi_t", 61, "parameter", "1", 0.0, "initial dpi_t, normalised"),
)

#: Units: name -> SI base unit exponents and factor.
UNITS = {"kg/s": 'kg="1" s="-1"', "m2": 'm="2"', "%": 'factor="0.01"', "kPa": 'kg="1" m="-1" s="-2" factor="1000"',
         "K": 'K="1"', "1": ""}


def _units_xml() -> list[str]:
    out = ["  <UnitDefinitions>"]
    for name, base in UNITS.items():
        out.append(f"    <Unit name={quoteattr(name)}><BaseUnit {base}/></Unit>" if base
                   else f"    <Unit name={quoteattr(name)}/>")
    out.append("  </UnitDefinitions>")
    return out


def model_description(fmi: int, step_s: float = 0.001) -> str:
    """The modelDescription.xml of the engine FMU for FMI ``fmi`` (2 or 3)."""
    src = "".join(f'<File name="{s}"/>' for s in SOURCES[fmi])
    if fmi == 2:
        head = [f'<fmiModelDescription fmiVersion="2.0" modelName="{MODEL_NAME}" guid="{TOKENS[2]}"',
                f'  description={quoteattr(DESCRIPTION)} generationTool="vce-hil-rig: rig fmu build"',
                '  variableNamingConvention="flat" numberOfEventIndicators="0">',
                f'  <CoSimulation modelIdentifier="{MODEL_IDENTIFIER}" canHandleVariableCommunicationStepSize="true"'
                ' canGetAndSetFMUstate="true" canSerializeFMUstate="false">',
                f"    <SourceFiles>{src}</SourceFiles>", "  </CoSimulation>"]
    else:
        head = [f'<fmiModelDescription fmiVersion="3.0" modelName="{MODEL_NAME}" instantiationToken="{TOKENS[3]}"',
                f'  description={quoteattr(DESCRIPTION)} generationTool="vce-hil-rig: rig fmu build"',
                '  variableNamingConvention="flat">',
                f'  <CoSimulation modelIdentifier="{MODEL_IDENTIFIER}" canHandleVariableCommunicationStepSize="true"'
                ' canGetAndSetFMUState="true" canSerializeFMUState="false" hasEventMode="false"/>']
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', *head, *_units_xml(),
             f'  <DefaultExperiment startTime="0" stepSize="{step_s!r}"/>', "  <ModelVariables>"]
    if fmi == 3:
        lines.append('    <Float64 name="time" valueReference="0" causality="independent" variability="continuous"'
                     ' description="simulation time"/>')
    for v in VARIABLES:
        kind = {"input": ' variability="continuous"', "output": ' variability="continuous"',
                "parameter": ' variability="fixed" initial="exact"'}[v.causality]
        start = f' start="{v.start!r}"' if v.start is not None else ""
        attrs = f'name={quoteattr(v.name)} valueReference="{v.vr}" causality="{v.causality}"{kind}'
        desc = f" description={quoteattr(v.description)}"
        if fmi == 2:
            lines.append(f'    <ScalarVariable {attrs}{desc}><Real unit={quoteattr(v.unit)}{start}/></ScalarVariable>')
        else:
            lines.append(f"    <Float64 {attrs}{desc} unit={quoteattr(v.unit)}{start}/>")
    lines.append("  </ModelVariables>")
    outputs = [(i, v) for i, v in enumerate(VARIABLES, start=1) if v.causality == "output"]
    if fmi == 2:
        unknowns = "".join(f'<Unknown index="{i}"/>' for i, _ in outputs)
        lines += ["  <ModelStructure>", f"    <Outputs>{unknowns}</Outputs>",
                  f"    <InitialUnknowns>{unknowns}</InitialUnknowns>", "  </ModelStructure>"]
    else:
        lines += ["  <ModelStructure>", *(f'    <Output valueReference="{v.vr}"/>' for _, v in outputs),
                  *(f'    <InitialUnknown valueReference="{v.vr}"/>' for _, v in outputs), "  </ModelStructure>"]
    lines.append("</fmiModelDescription>")
    return "\n".join(lines) + "\n"


def build_description() -> str:
    """sources/buildDescription.xml of the FMI 3 FMU."""
    files = "".join(f'<SourceFile name="{s}"/>' for s in SOURCES[3])
    return ('<?xml version="1.0" encoding="UTF-8"?>\n<fmiBuildDescription fmiVersion="3.0">\n'
            f'  <BuildConfiguration modelIdentifier="{MODEL_IDENTIFIER}">\n'
            f'    <SourceFileSet language="C99">{files}</SourceFileSet>\n'
            "  </BuildConfiguration>\n</fmiBuildDescription>\n")


def compiler() -> str:
    """The machine's C compiler: ``$CC``, else cc, gcc or clang; ConfigError when there is none."""
    cand = [os.environ["CC"]] if os.environ.get("CC") else ["cc", "gcc", "clang"]
    for c in cand:
        path = shutil.which(c)
        if path:
            return path
    raise ConfigError(f"rig fmu build: no C compiler ({', '.join(cand)} not found); install one "
                      "(Debian: apt-get install gcc libc6-dev) or set CC")


def fmi_headers() -> Path:
    """The FMI 2 and 3 headers that fmpy ships; ConfigError without fmpy (the ``fmi`` extra)."""
    try:
        import fmpy
    except ImportError:
        raise ConfigError("rig fmu build: needs fmpy for the FMI headers: pip install -e '.[fmi]'") from None
    inc = Path(fmpy.__file__).resolve().parent / "c-code"
    if not (inc / "fmi2Functions.h").is_file() or not (inc / "fmi3Functions.h").is_file():
        raise ConfigError(f"rig fmu build: no FMI headers in {inc} (fmpy {fmpy.__version__})")
    return inc


def platform_dir(fmi: int) -> str:
    """The binaries/ folder of this machine: ``linux64`` (FMI 2), ``x86_64-linux`` (FMI 3)."""
    import fmpy

    return fmpy.platform if fmi == 2 else fmpy.platform_tuple


def build_fmu(out: str | os.PathLike, fmi: int = 2, *, step_s: float = 0.001) -> Path:
    """Compile the engine and write the FMU to ``out``; returns its path. Raises ConfigError."""
    if fmi not in SOURCES:
        raise ConfigError(f"rig fmu build --fmi: expected 2 or 3, got {fmi}")
    if platform.system() != "Linux":
        raise ConfigError(f"rig fmu build: builds for Linux only, this is {platform.system()}")
    cc, inc = compiler(), fmi_headers()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="rig-fmu-") as tmp:
        lib = Path(tmp) / f"{MODEL_IDENTIFIER}.so"
        cmd = [cc, "-std=c99", "-O2", "-fPIC", "-shared", "-ffp-contract=off", "-Wall", "-Wextra",
               f"-I{inc}", f"-I{SOURCE_DIR}", *(str(SOURCE_DIR / s) for s in SOURCES[fmi]), "-o", str(lib), "-lm"]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0 or not lib.is_file():
            first = (res.stderr.strip().splitlines() or ["no output"])[0]
            raise ConfigError(f"rig fmu build: {Path(cc).name} failed (exit {res.returncode}): {first}")
        tmp_out = out.with_name(out.name + ".tmp")
        with zipfile.ZipFile(tmp_out, "w", zipfile.ZIP_DEFLATED) as zf:
            zf.writestr("modelDescription.xml", model_description(fmi, step_s))
            zf.write(lib, f"binaries/{platform_dir(fmi)}/{MODEL_IDENTIFIER}.so")
            for s in (*SOURCES[fmi], "engine_model.h"):
                zf.write(SOURCE_DIR / s, f"sources/{s}")
            if fmi == 3:
                zf.writestr("sources/buildDescription.xml", build_description())
        os.replace(tmp_out, out)
    return out


#: ``[plant.engine]`` for the shipped FMU: the keys ``rig fmu build`` sets in the configuration it
#: writes (the rest of ``[plant.engine]``, the design point, stays as it is). The README shows it.
SHIPPED_MAPPING = {
    "model": "fmu",
    "fmu_step": "plant",
    "fmu_inputs": {"wf": {"variable": "Wf", "unit": "kg/s"}, "a8": {"variable": "A8", "unit": "m2"},
                   "a125": {"variable": "A125", "unit": "m2"}},
    "fmu_outputs": {"nh_pct": {"variable": "nh", "unit": "%"}, "pi_t": {"variable": "pi_t", "unit": "1"},
                    "p_in_kpa": {"variable": "p_in", "unit": "kPa"}, "p_out_kpa": {"variable": "p_out", "unit": "kPa"},
                    "t_gas_k": {"variable": "T_gas", "unit": "K"}},
}


def write_config(source: str | os.PathLike, fmu: str | os.PathLike, out: str | os.PathLike) -> Path:
    """Write ``out``: the configuration ``source`` with its plant's engine the FMU ``fmu``, mapped
    by :data:`SHIPPED_MAPPING` (file names made absolute, so that it loads from anywhere)."""
    from nodes.plant.engine import write_engine_config

    fmu_path = Path(fmu).resolve()
    return write_engine_config(source, out, {**SHIPPED_MAPPING, "fmu": str(fmu_path)},
                               f"# Written by `rig fmu build` from {Path(source).resolve()}: its plant runs the FMU {fmu_path}.\n"
                               "# Rewritten by every `rig fmu build`.")
