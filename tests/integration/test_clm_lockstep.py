"""The component-level engine as the lockstep twin's plant (``[plant.engine] model = "clm"``): the
whole rig's nodes in simulated time close the loop on it, as on the linear plant."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from nodes.plant.clm.engine import write_clm_config
from rig.config import load_config
from rig.lockstep import Lockstep

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]

ROOT = Path(__file__).resolve().parents[2]


def test_the_controller_closes_the_loop_on_the_clm_in_lockstep(tmp_path):
    cfg = load_config(write_clm_config(ROOT / "config" / "rig.toml", tmp_path / "rig-clm.toml"))
    assert cfg.plant.engine.model == "clm"
    ls = Lockstep(cfg, seed=5)
    plant = ls.nodes["plant"]
    ls.at(0.4, lambda: ls.send("MON_CMD", {"CMD": 1, "SP_NH_DPCT": 0.0, "SP_PI_T_DPCT": 1.85}))
    rows = []
    t = 0.0
    while t < 4.0 - 1e-9:
        t = round(t + 0.01, 6)
        ls.run_until(t)
        rows.append([t, *plant.x_norm])
    x = np.array(rows)
    st = plant.status()
    assert st["engine_model"]["model"] == "clm" and st["engine_model"]["failure"] is None
    assert all(ls.metrics(n)["lost_slots"] == 0 for n in ls.nodes)
    # pi_t goes up towards its +1.85 % (0.1 normalised) step and n_h is held within +-0.5 %; on
    # the CLM pi_t has not settled 3.6 s after the command (docs/clm.md: 0.124 here)
    assert 0.05 < x[-1, 2] < 0.15, x[-1]
    assert np.abs(x[:, 1]).max() < 0.5 / 18.5, np.abs(x[:, 1]).max()
