"""Campaign files: the grid (product, listed cells, ranges, scales), the shipped campaigns, the
metrics, and bad specs (one ``error:`` line naming the file and the key, exit 2)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from rig import campaign as cp
from rig.campaign import metrics as cm
from rig.cli.main import main

ROOT = Path(__file__).resolve().parents[2]
SWEEP = ROOT / "config" / "scenarios" / "a8-loe-sweep.toml"


def write(tmp_path: Path, body: str, name: str = "c.toml") -> Path:
    p = tmp_path / name
    p.write_text(f'[campaign]\nname = "t"\nbase = "{SWEEP}"\n' + body)
    return p


def test_product_of_a_range_and_a_list_with_labels_and_overrides(tmp_path):
    p = write(tmp_path, """
[[axes]]
name = "f"
key = "actions.0.fault.value"
range = { start = 0.0, stop = 0.3, step = 0.1 }
[[axes]]
name = "law"
key = "config.controller.law"
values = ["smc", "asmc"]
""")
    cells = cp.expand(cp.load_campaign(p))
    assert [c.key for c in cells[:3]] == ["f=0 law=smc", "f=0 law=asmc", "f=0.1 law=smc"]
    assert len(cells) == 8
    c = cells[7]
    assert c.values == {"f": 0.3, "law": "asmc"}
    assert c.scenario.actions[0].fault.value == 0.3
    assert c.overrides == {"controller.law": "asmc"}
    assert c.scenario.scenario.sweep is None  # the axes take the base's sweep's place
    assert c.seed == 1


def test_listed_cells_times_the_other_axes_and_table_values_and_scale(tmp_path):
    p = write(tmp_path, """
[[actions]]
at_s = 3.0
mark = "extra"
[[axes]]
name = "fault"
key = "actions.0.fault"
values = [{ name = "loe", target = "a8", value = 0.5 }, { name = "lock", target = "a8" }]
[[axes]]
name = "onset_s"
key = "actions.0.at_s"
values = [1.0, 4.0]
[[axes]]
name = "b_scale"
key = "config.plant.engine.b"
values = [0.5, 1.0]
scale = true
[[cells]]
fault = { name = "lock", target = "a8" }
b_scale = 0.5
""")
    cells = cp.expand(cp.load_campaign(p))
    assert [c.key for c in cells] == ["fault=lock@a8 onset_s=1 b_scale=0.5", "fault=lock@a8 onset_s=4 b_scale=0.5"]
    sc = cells[0].scenario
    assert sc.actions[0].fault.name == "lock" and sc.actions[0].fault.value is None
    assert sc.actions[-1].mark == "extra"
    assert cells[0].overrides["plant.engine.b"] == [[0.8145, 0.9625, 0.304], [0.409, 1.1655, -0.4285]]


@pytest.mark.parametrize("body, key", [
    ('[[axes]]\nname = "x"\nkey = "bogus.value"\nvalues = [1.0]\n', "axes[0].key"),
    ('[[axes]]\nname = "x"\nkey = "actions.0.fault.valu"\nvalues = [1.0]\n', "axes[0].key"),
    ('[[axes]]\nname = "x"\nkey = "actions.9.at_s"\nvalues = [1.0]\n', "axes[0].key"),
    ('[[axes]]\nname = "x"\nkey = "config.controller.lawx"\nvalues = ["smc"]\n', "controller.lawx"),
    ('[[axes]]\nname = "x"\nkey = "actions.0.fault.value"\nvalues = []\n', "axes[0].values"),
    ('[[axes]]\nname = "x"\nkey = "actions.0.fault.value"\nvalues = [0.5, "half"]\n', "axes[0].values[1]"),
    ('[[axes]]\nname = "x"\nkey = "config.controller.law"\nvalues = ["smc", 3]\n', "controller.law"),
    ('[[axes]]\nname = "x"\nkey = "actions.0.fault.value"\nvalues = [7.0]\n', "actions[0].fault"),
    ('[[axes]]\nname = "x"\nkey = "actions.0.at_s"\nrange = { start = 1.0, stop = 0.0, step = 0.5 }\n', "range.stop"),
    ('[[axes]]\nname = "x"\nkey = "actions.0.at_s"\nvalues = [1.0]\n[[cells]]\ny = 1\n', "cells[0].y"),
])
def test_bad_spec_is_one_error_line_naming_the_file_and_the_key(tmp_path, capsys, body, key):
    p = write(tmp_path, body, name="bad.toml")
    assert main(["campaign", str(p), "--list"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("error: ") and "bad.toml" in err[0] and key in err[0], err[0]


def test_no_such_base_and_no_axes(tmp_path, capsys):
    p = tmp_path / "nobase.toml"
    p.write_text('[campaign]\nname = "t"\nbase = "nope.toml"\n[[axes]]\nname = "x"\nkey = "actions.0.at_s"\n'
                 'values = [1.0]\n')
    assert main(["campaign", str(p), "--list"]) == 2
    assert "campaign.base" in capsys.readouterr().err
    p.write_text(f'[campaign]\nname = "t"\nbase = "{SWEEP}"\n')
    assert main(["campaign", str(p), "--list"]) == 2
    assert "nobase.toml: axes" in capsys.readouterr().err


def test_scheduler_without_dask_says_so_in_one_line(tmp_path, capsys, monkeypatch):
    import sys

    p = write(tmp_path, '[[axes]]\nname = "x"\nkey = "actions.0.at_s"\nvalues = [1.0]\n')
    monkeypatch.setitem(sys.modules, "distributed", None)  # as if the cluster extra were not installed
    assert main(["campaign", str(p), "-o", str(tmp_path / "o"), "--scheduler", "tcp://127.0.0.1:1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == "error: --scheduler needs Dask distributed: pip install -e '.[cluster]'"


def test_shipped_campaigns_expand():
    a8 = cp.load_campaign(ROOT / "config" / "campaigns" / "a8-loe-onset.toml")
    cells = cp.expand(a8)
    assert len(cells) == 21 * 11 * 3
    assert {c.values["law"] for c in cells} == {"smc", "asmc", "ca"}
    assert sorted({c.values["f"] for c in cells})[:3] == [0.0, 0.05, 0.1]
    every = cp.load_campaign(ROOT / "config" / "campaigns" / "faults-all.toml")
    cells = cp.expand(every)
    from rig.config import load_config
    from rig.faults import catalogue_for_config

    cat = catalogue_for_config(load_config(every.config_path))
    want = {(f.name, t.name) for f in cat.faults("plant") for t in cat.targets() if f.applies_to(t)}
    got = {(c.values["fault"]["name"], c.values["fault"]["target"]) for c in cells}
    assert got == want  # every plant fault of `rig fault list`, on every one of its targets
    assert {c.values["law"] for c in cells} == {"smc", "asmc", "ca"}
    assert len({c.values["onset_s"] for c in cells}) == 2


def test_select_cells():
    cells = list(range(10))
    fake = [type("C", (), {"index": i}) for i in cells]
    assert [c.index for c in cp.select(fake, "0-2,7")] == [0, 1, 2, 7]
    with pytest.raises(cp.spec.ConfigError, match="outside"):
        cp.select(fake, "5-12")


def test_metrics_by_hand():
    t = np.array([0.0, 1.0, 2.0, 3.0])
    v = np.array([0.0, 2.0, 2.0, 0.0])
    # |v - ref| with ref held at 1 from t = 1: 0..1: (0+1)/2 = 0.5, 1..2: 1, 2..3: (1+1)/2 = 1
    assert cm.iae(t, v, np.array([0.0, 1.0]), np.array([0.0, 1.0]), 0.0, 3.0) == pytest.approx(2.5)
    assert cm.time_at_limit([(t, v), (t, np.array([0.0, 0.0, 0.0, 5.0]))], 2.0, 0.0, 3.0) == pytest.approx(2.0)
    assert cm.time_at_limit([(t, v), (t, np.array([0.0, 3.0, 0.0, 0.0]))], 2.0, 0.0, 3.0) == pytest.approx(2.0)
    m = cp.Metric(name="x", kind="peak", signal="nh", max=1.0)
    assert cm.within(m, 0.5) and not cm.within(m, 1.5) and not cm.within(m, None)
    assert cm.within(cp.Metric(name="y", signal="nh"), None)
    assert math.isnan(cm.iae(t[:1], v[:1], t, v, 0.0, 1.0))
