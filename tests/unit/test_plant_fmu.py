"""The plant's engine as an FMU: the shipped eq. 45 FMU built from source (FMI 2.0 and 3.0), its
equivalence with the Python engine to 1e-9 (engine, plant node, lockstep twin), the mapping's
checks in `rig config check`, bad FMUs at start and an FMU that fails mid-run."""

from __future__ import annotations

import dataclasses
import json
import re
import tomllib
import zipfile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("fmpy")

from fmpy.validation import validate_fmu  # noqa: E402
from fmu_helpers import built, engine_params, model_exchange_only, respin  # noqa: E402

from nodes.plant.engine import OUTPUTS, LinearEngine, build_engine  # noqa: E402
from nodes.plant.fmu.build import write_config  # noqa: E402
from nodes.plant.fmu.engine import FmuEngine  # noqa: E402
from nodes.plant.node import PlantNode  # noqa: E402
from nodes.plant.params import EngineParams, PlantParams  # noqa: E402
from rig.cli.main import main  # noqa: E402
from rig.errors import ConfigError  # noqa: E402
from rig.lockstep import Lockstep  # noqa: E402
from rig.processes import dump_toml  # noqa: E402
from test_plant import PiLoop, drive, run  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "rig.toml"
TOL = 1e-9


@pytest.fixture(scope="module")
def fmus(tmp_path_factory) -> dict[int, Path]:
    d = tmp_path_factory.mktemp("fmu")
    return {2: built(d, 2), 3: built(d, 3)}


def inputs(k: int) -> tuple[float, float, float]:
    """A rich input sequence (normalised), as the servos would give."""
    return 0.2 * np.sin(k / 310.0), 0.3 * np.cos(k / 170.0) - 0.1, -0.15 * np.sin(k / 53.0)


def worst_difference(a, b, n: int = 6000) -> float:
    worst = 0.0
    for k in range(n):
        u = inputs(k)
        xa, xb = a.step(0.001, u), b.step(0.001, u)
        ya, yb = a.outputs(), b.outputs()
        worst = max(worst, float(np.abs(xa - xb).max()), *(abs(ya[o] - yb[o]) for o in OUTPUTS))
    return worst


@pytest.mark.parametrize("fmi", [2, 3])
def test_the_built_fmu_passes_fmpy_validate(fmus, fmi):
    assert validate_fmu(str(fmus[fmi])) == []
    with zipfile.ZipFile(fmus[fmi]) as zf:
        names = set(zf.namelist())
    assert {"sources/engine_model.c", "sources/engine_model.h", f"sources/fmi{fmi}_engine.c"} <= names


@pytest.mark.parametrize("fmi", [2, 3])
def test_fmu_engine_is_the_python_engine_to_1e9(fmus, fmi):
    fmu = build_engine(engine_params(fmus[fmi]), 0.001)
    assert isinstance(fmu, FmuEngine) and fmu.info()["fmi_version"] == f"{fmi}.0"
    py = LinearEngine.from_params(EngineParams())
    assert worst_difference(fmu, py) < TOL
    # the trajectory moved well away from design, so the agreement is not trivial
    assert abs(py.x[0]) > 0.01 and fmu.failure is None and fmu.info()["step_calls"] == 6000
    fmu.close()


def test_fmu_substeps_at_its_default_experiment(tmp_path):
    half = built(tmp_path, 2, step_s=0.0005)
    fmu = FmuEngine(engine_params(half, fmu_step="default_experiment"), 0.001)
    assert fmu.info()["substeps"] == 2
    assert worst_difference(fmu, LinearEngine.from_params(EngineParams()), 2000) < TOL
    odd = built(tmp_path, 2, step_s=0.0003)
    with pytest.raises(ConfigError, match=r"plant\.engine\.fmu_step: the FMU's step 0\.0003 s does not divide"):
        FmuEngine(engine_params(odd, fmu_step="default_experiment"), 0.001)


def test_reset_to_a_state_through_the_x0_parameters(fmus):
    fmu = FmuEngine(engine_params(fmus[2], fmu_x0=["x0_nh", "x0_pi_t"]))
    py = LinearEngine.from_params(EngineParams())
    fmu.reset([0.1, -0.2])
    py.reset([0.1, -0.2])
    assert np.allclose(fmu.x, [0.1, -0.2], atol=TOL)
    assert worst_difference(fmu, py, 500) < TOL
    plain = FmuEngine(engine_params(fmus[2]))
    with pytest.raises(ConfigError, match=r"plant\.engine\.fmu_x0"):
        plain.reset([0.1, 0.0])


def test_unmapped_outputs_fall_back_to_the_design_point(fmus):
    p = engine_params(fmus[2])
    p = dataclasses.replace(p, fmu_outputs={k: v for k, v in p.fmu_outputs.items() if k in ("nh_pct", "pi_t")})
    fmu, py = FmuEngine(p), LinearEngine.from_params(EngineParams())
    assert worst_difference(fmu, py, 1000) < TOL


# --------------------------------------------------------------------------- plant and lockstep
def plant_pair(fmu: Path) -> tuple[PlantNode, PlantNode]:
    base = dataclasses.replace(PlantParams(), noise=True, seed=4)
    return PlantNode(params=base), PlantNode(params=dataclasses.replace(base, engine=engine_params(fmu)))


@pytest.mark.parametrize("fmi", [2, 3])
def test_plant_node_with_the_fmu_sends_the_same_frames(fmus, fmi):
    py, fm = plant_pair(fmus[fmi])
    loops = lambda: [PiLoop("wf", py.cal, 5.0), PiLoop("a8", py.cal, -20.0), PiLoop("a125", py.cal, 10.0)]  # noqa: E731
    log_py, log_fm = run(py, 1.5, loops=loops()), run(fm, 1.5, loops=loops())
    frames = lambda log: [(t, tx.name, tx.signals) for t, out in log for tx in out]  # noqa: E731
    assert frames(log_py) == frames(log_fm)
    assert np.abs(py.x_norm - fm.x_norm).max() < TOL and abs(py.x_norm[1]) > 0.01
    assert fm.status()["engine_model"]["model"] == "fmu" and fm.status()["engine_model"]["failure"] is None


def lockstep_trajectory(cfg, t_end: float = 2.0) -> np.ndarray:
    ls = Lockstep(cfg, seed=5)
    plant = ls.nodes["plant"]
    ls.at(0.3, lambda: plant.inject("lock", "a8"))
    ls.at(0.4, lambda: ls.send("MON_CMD", {"CMD": 1, "SP_NH_DPCT": 0.0, "SP_PI_T_DPCT": 1.85}))
    rows = []
    t = 0.0
    while t < t_end - 1e-9:
        t = round(t + 0.01, 6)
        ls.run_until(t)
        eng = plant.engineering()
        rows.append([*plant.x_norm, eng["wf_kg_s"], eng["a8_m2"], eng["a125_m2"], *plant.u_seen])
    assert all(ls.metrics(n)["lost_slots"] == 0 for n in ls.nodes)
    return np.array(rows)


def test_lockstep_twin_with_the_fmu_is_the_python_one_to_1e9(fmus, tmp_path):
    from rig.config import load_config

    fmu_cfg = load_config(write_config(CONFIG, fmus[2], tmp_path / "rig-fmu.toml"))
    assert fmu_cfg.plant.engine.model == "fmu"
    a, b = lockstep_trajectory(load_config(CONFIG)), lockstep_trajectory(fmu_cfg)
    assert np.abs(a - b).max() < TOL
    assert 0.05 < a[-1, 1] < 0.12  # pi_t on its way up to its 1.85 % step (0.1): the loop was closed


# --------------------------------------------------------------------------- config check
def write(tmp_path: Path, fmu: Path, edit=None) -> Path:
    path = write_config(CONFIG, fmu, tmp_path / "rig-fmu.toml")
    if edit is not None:
        raw = tomllib.loads(path.read_text())
        edit(raw["plant"]["engine"])
        path.write_text(dump_toml(raw))
    return path


def check(path: Path, capsys) -> tuple[int, str]:
    rc = main(["config", "check", str(path)])
    cap = capsys.readouterr()
    return rc, (cap.out + cap.err).strip()


def test_config_check_opens_the_fmu(fmus, tmp_path, capsys):
    assert check(write(tmp_path, fmus[2]), capsys) == (0, "ok")
    assert check(write(tmp_path, fmus[3]), capsys) == (0, "ok")


@pytest.mark.parametrize("edit, text", [
    (lambda e: e["fmu_inputs"]["a8"].update(variable="A_8"),
     r'plant\.engine\.fmu_inputs\.a8\.variable: expected a variable of the FMU, got "A_8" \(did you mean "A8"\?\)'),
    (lambda e: e["fmu_inputs"]["wf"].update(variable="nh"),
     r'plant\.engine\.fmu_inputs\.wf\.variable: "nh" has causality output, expected input'),
    (lambda e: e["fmu_outputs"]["pi_t"].update(variable="A8"),
     r'plant\.engine\.fmu_outputs\.pi_t\.variable: "A8" has causality input, expected output'),
    (lambda e: e["fmu_outputs"]["nh_pct"].update(unit="rpm"),
     r'plant\.engine\.fmu_outputs\.nh_pct\.unit: "nh" is in %, the mapping says "rpm"'),
    (lambda e: e["fmu_outputs"].pop("pi_t"), r"plant\.engine\.fmu_outputs\.pi_t: expected a mapping"),
    (lambda e: e["fmu_outputs"].update(n_l={"variable": "nh"}), r"plant\.engine\.fmu_outputs\.n_l: unknown plant quantity"),
    (lambda e: e.update(fmu_parameters={"pi_t_desing": 4.0}),
     r'plant\.engine\.fmu_parameters\.pi_t_desing\.variable: expected a variable of the FMU, got "pi_t_desing" '
     r'\(did you mean "pi_t_design"\?\)'),
    (lambda e: e.update(fmu_parameters={"nh": 4.0}),
     r'plant\.engine\.fmu_parameters\.nh\.variable: "nh" has causality output, expected parameter'),
    (lambda e: e.update(fmu_step="fmu"), r'plant\.engine\.fmu_step: expected "plant" or "default_experiment"'),
    (lambda e: e.update(model="nodes.plant.engine:LinearEngine"), r'plant\.engine\.fmu: expected no fmu with model'),
    (lambda e: e.pop("fmu"), r'plant\.engine\.fmu: expected the path of an \.fmu file'),
])
def test_mapping_errors_are_one_line_naming_the_key(fmus, tmp_path, capsys, edit, text):
    rc, out = check(write(tmp_path, fmus[2], edit), capsys)
    assert rc == 2 and len(out.splitlines()) == 1 and out.startswith("error: "), out
    assert "rig-fmu.toml" in out
    assert re.search(text, out), out


def test_a_relative_fmu_path_is_relative_to_the_config_file(fmus, tmp_path, capsys):
    local = tmp_path / "models"
    local.mkdir()
    (local / "e.fmu").write_bytes(fmus[2].read_bytes())
    path = write(tmp_path, fmus[2], lambda e: e.update(fmu="models/e.fmu"))
    assert check(path, capsys) == (0, "ok")


# --------------------------------------------------------------------------- bad FMUs
def junk_binary(src: Path, dst: Path) -> Path:
    respin(src, dst, drop=("binaries/linux64/engine.so",))
    with zipfile.ZipFile(dst, "a") as zf:
        zf.writestr("binaries/linux64/engine.so", b"\x7fELF, but not a library")
    return dst


@pytest.mark.parametrize("make, text", [
    (lambda f, d: (d / "x.fmu").write_text("not a zip") and d / "x.fmu", r"x\.fmu is not an FMU: not a zip file"),
    (lambda f, d: respin(f, d / "x.fmu", drop=("modelDescription.xml",)), r"x\.fmu is not an FMU: no modelDescription\.xml"),
    (lambda f, d: respin(f, d / "x.fmu", description=model_exchange_only),
     r"x\.fmu has no co-simulation interface \(it has model exchange\)"),
    (lambda f, d: respin(f, d / "x.fmu", rename=lambda n: n.replace("linux64", "win64").replace(".so", ".dll")),
     r"x\.fmu has no binary for this machine \(binaries/linux64/engine\.so\); it has win64"),
    (lambda f, d: junk_binary(f, d / "x.fmu"), r"x\.fmu: cannot start the FMU: Failed to load shared library"),
    (lambda f, d: d / "missing.fmu", r'expected an existing FMU file, got ".*missing\.fmu"'),
])
def test_bad_fmus_are_one_line_at_start(fmus, tmp_path, capsys, make, text):
    bad = make(fmus[2], tmp_path)
    rc, out = check(write(tmp_path, fmus[2], lambda e: e.update(fmu=str(bad))), capsys)
    assert rc == 2 and len(out.splitlines()) == 1, out
    assert re.search(r"^error: .*rig-fmu\.toml: plant\.engine\.fmu: .*" + text, out), out


@pytest.mark.parametrize("fmi", [2, 3])
def test_a_dostep_error_mid_run_is_a_plant_fault_and_the_plant_keeps_running(fmus, fmi, caplog):
    plant = PlantNode(params=dataclasses.replace(PlantParams(), noise=False, engine=engine_params(fmus[fmi])))
    plant.step(10.0, [drive("wf", 0.1, 10.0), drive("a8", 0.15, 10.0), drive("a125", 0.1, 10.0)])
    plant.inject("drift", "wf", -0.3)  # what the engine sees of Wf creeps below 0 after about 3.3 s
    status_frames = []
    for k in range(1, 2200):
        t = 10.0 + k * 0.002
        out = plant.step(t, [drive(a, 0.1 if a != "a8" else 0.15, t) for a in ("wf", "a8", "a125")])
        status_frames += [tx.signals for tx in out if tx.name == "PLANT_STATUS"]
        assert any(tx.name == "HS_SPEED" for tx in out)  # the sensors keep sending
    st = plant.status()
    why = st["engine_model"]["failure"]
    assert why and "doStep" in why and "Wf = -" in why and "fuel flow >= 0" in why
    row = st["faults"][-1]
    assert row["fault"] == "engine_model" and row["reason"] == why and 13.0 < row["start_s"] < 13.6
    assert st["fault_mask"] & 1 and st["active_faults"] == 2  # the drift and the engine
    first, last = status_frames[0], status_frames[-1]
    assert not first["FAULT_MASK"] & 1 and last["FAULT_MASK"] & 1 and last["ACTIVE_FAULTS"] == 2
    held = plant.engine.outputs()
    plant.step(10.0 + 2200 * 0.002, [])
    assert plant.engine.outputs() == held  # the outputs hold; the FMU is not called again
    assert sum("plant engine failed" in r.getMessage() for r in caplog.records) == 1


# --------------------------------------------------------------------------- rig fmu
def test_rig_fmu_build_writes_a_valid_fmu_and_a_config_that_loads(tmp_path, capsys):
    out = tmp_path / "b" / "engine.fmu"
    assert main(["fmu", "build", "--fmi", "3", "-o", str(out), "--config", str(CONFIG)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].endswith("engine.fmu: FMI 3.0 co-simulation, fmpy validate: no problems"), lines
    assert "rig-fmu.toml" in lines[1] and validate_fmu(str(out)) == []
    assert check(out.with_name("rig-fmu.toml"), capsys) == (0, "ok")
    assert main(["fmu", "bench", "--config", str(out.with_name("rig-fmu.toml")), "-n", "2000", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["fmi_version"] == "3.0" and res["fmu_step_us"]["best"] > 0 and res["python_step_us"]["best"] > 0


def test_rig_fmu_build_without_a_compiler_is_one_error_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("CC", "no-such-cc")
    assert main(["fmu", "build", "-o", str(tmp_path / "e.fmu")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: rig fmu build: no C compiler (no-such-cc not found)") and "\n" not in err
