"""Write ``pycycle_maps.npz`` from the map modules of NASA's pyCycle (Apache-2.0).

The arrays are copied unchanged from ``pycycle/maps/{Fan_map,LPC_map,HPC_map,HPT_map,LPT_map}.py``
of om-pycycle 4.4.0 (the HBTF example's maps, themselves NPSS maps): for the compressors the
``alphaMap = 0`` slice of ``WcMap``, ``PRmap`` and ``effMap`` over ``NcMap`` x ``RlineMap``,
for the turbines the ``alphaMap = 1`` slice of ``WpMap`` and ``effMap`` over ``NpMap`` x
``PRmap``, with each map's design-point defaults. See NOTICE beside this file.

Run once, offline, against an unpacked om-pycycle wheel (``pip download om-pycycle==4.4.0
--no-deps`` and unzip it)::

    python -m nodes.plant.clm.maps.convert /path/to/unpacked/wheel
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
#: npz prefix -> (pyCycle module, object, kind)
SOURCES = {
    "fan": ("Fan_map", "FanMap", "compressor"),
    "cdfs": ("LPC_map", "LPCMap", "compressor"),
    "hpc": ("HPC_map", "HPCMap", "compressor"),
    "hpt": ("HPT_map", "HPTMap", "turbine"),
    "lpt": ("LPT_map", "LPTMap", "turbine"),
}


def convert(wheel_dir: str, out: Path = HERE / "pycycle_maps.npz") -> Path:
    sys.path.insert(0, str(Path(wheel_dir).resolve()))
    arrays: dict[str, np.ndarray] = {}
    for key, (mod, obj, kind) in SOURCES.items():
        m = getattr(importlib.import_module(f"pycycle.maps.{mod}"), obj)
        if kind == "compressor":
            arrays[f"{key}_nc"] = np.asarray(m.NcMap, dtype=float)
            arrays[f"{key}_rline"] = np.asarray(m.RlineMap, dtype=float)
            for name in ("WcMap", "PRmap", "effMap"):
                arrays[f"{key}_{name}"] = np.asarray(getattr(m, name), dtype=float)[0]
        else:
            arrays[f"{key}_np"] = np.asarray(m.NpMap, dtype=float)
            arrays[f"{key}_pr"] = np.asarray(m.PRmap, dtype=float)
            for name in ("WpMap", "effMap"):
                arrays[f"{key}_{name}"] = np.asarray(getattr(m, name), dtype=float)[0]
        arrays[f"{key}_source"] = np.array(f"om-pycycle 4.4.0 pycycle/maps/{mod}.py:{obj}")
    np.savez_compressed(out, **arrays)
    return out


if __name__ == "__main__":  # pragma: no cover - offline tool
    print(convert(sys.argv[1]))
