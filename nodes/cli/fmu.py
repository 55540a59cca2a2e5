"""``rig fmu build | bench``: the plant's engine as an FMU (FMI 2.0 / 3.0 co-simulation).

``rig fmu build [--fmi 2|3] [-o FILE] [--config FILE]`` compiles the eq. 45 engine of
``nodes/plant/fmu/`` with the machine's C compiler and fmpy's FMI headers (no download) into
``build/engine.fmu``, checks it with fmpy's validation, and writes ``build/rig-fmu.toml`` beside
it: the configuration (default config/rig.toml) with ``[plant.engine] model = "fmu"`` and the
mapping of the shipped FMU. Then ``rig up --config build/rig-fmu.toml`` runs the rig on it.

``rig fmu bench [--config FILE] [-n N]`` measures the cost of one plant engine step, the FMU's
(set inputs, ``doStep``, get outputs, through the plant's adapter) against the Python engine's,
on this machine, as a best-of-batches figure and the median.
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

from rig.config import PROJECT_ROOT, display_path, load_config
from rig.errors import ConfigError


def add_subparser(sub) -> None:
    p = sub.add_parser("fmu", help="plants as FMUs: build the shipped engine FMU, measure its step")
    s = p.add_subparsers(dest="fmu_cmd", metavar="ACTION", required=True, parser_class=type(p))
    b = s.add_parser("build", help="compile the eq. 45 engine into build/engine.fmu and write build/rig-fmu.toml")
    b.add_argument("--fmi", type=int, choices=(2, 3), default=2, help="FMI version (default 2)")
    b.add_argument("-o", "--output", metavar="FILE", help="the FMU file (default: build/engine.fmu)")
    b.add_argument("--config", metavar="FILE", help="configuration the written rig-fmu.toml starts from "
                   "(default: config/rig.toml)")
    b.set_defaults(func=run_build)
    c = s.add_parser("bench", help="cost of one engine step: the configured FMU against the Python engine")
    c.add_argument("--config", metavar="FILE", help="configuration with [plant.engine] model = \"fmu\" "
                   "(default: build/rig-fmu.toml)")
    c.add_argument("-n", type=int, default=20000, metavar="N", help="steps per engine (default 20000)")
    c.add_argument("--json", action="store_true", help="print the figures as JSON")
    c.set_defaults(func=run_bench)


def run_build(args) -> int:
    from fmpy.validation import validate_fmu

    from nodes.plant.fmu.build import build_fmu, write_config
    from rig.config import default_config_path

    out = build_fmu(args.output or PROJECT_ROOT / "build" / "engine.fmu", args.fmi)
    problems = validate_fmu(str(out))
    if problems:
        raise ConfigError(f"rig fmu build: {display_path(out)}: fmpy validate: {problems[0]}"
                          + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""))
    cfg = write_config(args.config or default_config_path(), out, out.with_name("rig-fmu.toml"))
    load_config(cfg)  # the written configuration loads (and its plant opens the FMU: rig config check)
    print(f"{display_path(out)}: FMI {args.fmi}.0 co-simulation, fmpy validate: no problems")
    print(f"{display_path(cfg)}: the configuration with this FMU as the plant's engine "
          f"(rig up --config {display_path(cfg)})")
    return 0


def _per_step_us(engine, n: int, batch: int = 1000) -> tuple[float, float]:
    """Best and median µs per step over batches of ``batch`` steps (inputs varying, as in a run)."""
    per = []
    k = 0
    for _ in range(max(n // batch, 1)):
        t0 = time.perf_counter_ns()
        for _ in range(batch):
            engine.step(0.001, (1e-4 * (k % 97), -1e-4 * (k % 89), 1e-4 * (k % 83)))
            engine.outputs()
            k += 1
        per.append((time.perf_counter_ns() - t0) / batch / 1e3)
    return min(per), statistics.median(per)


def run_bench(args) -> int:
    from nodes.plant.engine import LinearEngine, build_engine
    from nodes.plant.fmu.engine import FmuEngine

    cfg = load_config(args.config or PROJECT_ROOT / "build" / "rig-fmu.toml")
    plant = getattr(cfg, "plant", None)
    if plant is None or plant.engine.model != "fmu":
        raise ConfigError(f"{display_path(cfg.path)}: plant.engine.model: expected \"fmu\" for rig fmu bench")
    eng = build_engine(plant.engine.resolved(cfg.path), plant.step_s)
    assert isinstance(eng, FmuEngine)
    py = LinearEngine.from_params(plant.engine)
    fmu_best, fmu_med = _per_step_us(eng, args.n)
    py_best, py_med = _per_step_us(py, args.n)
    info = eng.info()
    eng.close()
    res = {"fmu": info["fmu"], "fmi_version": info["fmi_version"], "steps": args.n,
           "fmu_step_us": {"best": round(fmu_best, 3), "median": round(fmu_med, 3)},
           "python_step_us": {"best": round(py_best, 3), "median": round(py_med, 3)}}
    if args.json:
        print(json.dumps(res, indent=1))
        return 0
    print(f"engine step (inputs, step, outputs), {args.n} steps each, us per step, best / median of batches of 1000")
    print(f"  FMU {info['fmi_version']} ({display_path(Path(info['fmu']))}): {fmu_best:.2f} / {fmu_med:.2f}")
    print(f"  Python engine (eq. 45, LinearEngine): {py_best:.2f} / {py_med:.2f}")
    return 0
