"""Helpers of the FMU tests: build the shipped engine FMU from source, map it, spoil it."""

from __future__ import annotations

import re
import zipfile
from pathlib import Path

from nodes.plant.fmu.build import SHIPPED_MAPPING, build_fmu
from nodes.plant.fmu.mapping import FmuVariable
from nodes.plant.params import EngineParams


def built(tmp_dir: Path, fmi: int, step_s: float = 0.001) -> Path:
    """The engine FMU for FMI ``fmi``, compiled from nodes/plant/fmu/ into ``tmp_dir``."""
    return build_fmu(tmp_dir / f"engine-fmi{fmi}-{step_s:g}.fmu", fmi, step_s=step_s)


def engine_params(fmu: Path, **kw) -> EngineParams:
    """The default [plant.engine] with the shipped FMU mapping (config/rig.toml's design point)."""
    m = SHIPPED_MAPPING
    args = dict(model="fmu", fmu=str(fmu), fmu_step=m["fmu_step"],
                fmu_inputs={k: FmuVariable(**v) for k, v in m["fmu_inputs"].items()},
                fmu_outputs={k: FmuVariable(**v) for k, v in m["fmu_outputs"].items()})
    return EngineParams(**{**args, **kw})


def respin(src: Path, dst: Path, rename=None, description=None, drop=()) -> Path:
    """A copy of the FMU ``src`` with members renamed (``rename(name) -> name``), its model
    description rewritten (``description(text) -> text``) or members left out."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            if item.filename in drop:
                continue
            data = zin.read(item.filename)
            name = rename(item.filename) if rename else item.filename
            if item.filename == "modelDescription.xml" and description:
                data = description(data.decode()).encode()
            zout.writestr(name, data)
    return dst


def model_exchange_only(text: str) -> str:
    """The model description with its co-simulation interface turned into model exchange."""
    text = re.sub(r"<CoSimulation ([^>]*?)canHandleVariableCommunicationStepSize=\"true\" ", r"<ModelExchange \1", text)
    return text.replace("</CoSimulation>", "</ModelExchange>").replace("<CoSimulation", "<ModelExchange")
