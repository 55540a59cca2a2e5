"""The configuration loader: typed objects, strict keys, one-line errors that name file and key."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from rig.config import load_config
from rig.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "rig.toml"


def base() -> dict:
    return tomllib.loads(CONFIG.read_text())


def load(data: dict, path: Path = CONFIG):
    return load_config(path, data=data)


def test_shipped_config_loads():
    cfg = load_config(CONFIG)
    assert set(cfg.bus) == {"dcs", "harness"}
    assert cfg.bus["dcs"].bitrate == 500_000
    assert cfg.bus["harness"].bitrate == 1_000_000
    assert cfg.bus["dcs"].dbc_path.is_file()
    assert cfg.nodes["core"].node_id == 1
    assert cfg.nodes["daq1"].args == {"role": "spool"}
    assert cfg.supervisor.grace_s > 0


def test_wrong_type_names_file_key_expected_and_found():
    d = base()
    d["supervisor"]["grace_s"] = "ten"
    with pytest.raises(ConfigError) as e:
        load(d)
    assert str(e.value).endswith('supervisor.grace_s: expected a positive number, got "ten"')
    assert "rig.toml" in str(e.value)


def test_negative_value_refused():
    d = base()
    d["bus"]["dcs"]["bitrate"] = -5
    with pytest.raises(ConfigError, match=r"bus\.dcs\.bitrate: expected a positive number, got -5$"):
        load(d)


def test_bool_is_not_a_number():
    d = base()
    d["nodes"]["core"]["rate_hz"] = True
    with pytest.raises(ConfigError, match=r"nodes\.core\.rate_hz: expected a positive number, got true$"):
        load(d)


def test_unknown_key_refused_with_suggestion():
    d = base()
    d["bus"]["dcs"]["bitrat"] = 5
    with pytest.raises(ConfigError, match=r"bus\.dcs\.bitrat: unknown key \(did you mean 'bitrate'\?\)$"):
        load(d)


def test_unknown_section_refused():
    d = base()
    d["supervisr"] = {}
    with pytest.raises(ConfigError, match=r"supervisr: unknown section \(did you mean \[supervisor\]\?\)"):
        load(d)


def test_missing_required_key():
    d = base()
    del d["nodes"]["core"]["impl"]
    with pytest.raises(ConfigError, match=r"nodes\.core\.impl: expected a string, got nothing"):
        load(d)


def test_literal_choice_with_suggestion():
    d = base()
    d["bus"]["dcs"]["backend"] = "rigbuss"
    with pytest.raises(ConfigError, match=r'bus\.dcs\.backend: expected one of .*got "rigbuss" \(did you mean "rigbus"\?\)'):
        load(d)


def test_node_on_unknown_bus():
    d = base()
    d["nodes"]["core"]["buses"] = ["dsc"]
    with pytest.raises(ConfigError, match=r'nodes\.core\.buses\[0\]: expected one of "dcs", "harness", got "dsc" \(did you mean "dcs"\?\)'):
        load(d)


def test_duplicate_node_id():
    d = base()
    d["nodes"]["daq1"]["node_id"] = 1
    with pytest.raises(ConfigError, match=r"nodes\.daq1\.node_id: expected an id no other node has, got 1 \(also nodes\.core\)"):
        load(d)


def test_missing_dbc_file():
    d = base()
    d["bus"]["dcs"]["dbc"] = "nope.dbc"
    with pytest.raises(ConfigError, match=r'bus\.dcs\.dbc: expected an existing DBC file, got "nope.dbc"'):
        load(d)


def test_array_element_type():
    d = base()
    d["supervisor"]["restart_backoff_s"] = [0.1, "x"]
    with pytest.raises(ConfigError, match=r'supervisor\.restart_backoff_s\[1\]: expected a number, got "x"'):
        load(d)


def test_bad_toml_and_missing_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[rig\nname=1")
    with pytest.raises(ConfigError, match=r"bad.toml: not valid TOML"):
        load_config(bad)
    with pytest.raises(ConfigError, match=r"missing.toml: no such file"):
        load_config(tmp_path / "missing.toml")


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "rig.cli.main", *args], capture_output=True, text=True, cwd=ROOT)


def test_cli_config_check_ok():
    r = run_cli("config", "check", str(CONFIG))
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "ok"


def test_cli_config_check_error_is_one_line_exit_2(tmp_path):
    text = CONFIG.read_text().replace("grace_s = 2.0", 'grace_s = "ten"')
    text = text.replace('"../dbc/', f'"{ROOT}/dbc/')
    f = tmp_path / "rig.toml"
    f.write_text(text)
    r = run_cli("config", "check", str(f))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0] == f'error: {f}: supervisor.grace_s: expected a positive number, got "ten"'
    assert "Traceback" not in r.stderr
