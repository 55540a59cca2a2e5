"""Golden tests of the CLI's surface: ``rig --help`` and every subcommand's help, to the letter.

The redesign moves code between rooms; these texts say that no option, default or help line
moved with it. To accept an intended change of the CLI, regenerate the files with
``RIG_UPDATE_GOLDEN=1 python -m pytest tests/unit/test_cli_golden.py`` and review the diff.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

from rig.cli.main import main

GOLDEN = Path(__file__).resolve().parents[1] / "golden" / "cli"
UPDATE = os.environ.get("RIG_UPDATE_GOLDEN") == "1"


def _help(argv: list[str], capsys, monkeypatch) -> str:
    monkeypatch.setenv("COLUMNS", "100")
    with pytest.raises(SystemExit) as ex:
        main([*argv, "--help"])
    assert ex.value.code == 0, f"rig {' '.join(argv)} --help exited {ex.value.code}"
    return capsys.readouterr().out


def _choices(text: str) -> list[str]:
    """Sub-subcommands named in a usage line's ``{a,b,c}`` positional."""
    if "positional arguments:" not in text:
        return []
    section = text.split("positional arguments:", 1)[1].split("\n\n", 1)[0]
    m = re.search(r"^  \{([a-z0-9_,-]+)\}", section, flags=re.M)
    if m:
        return m.group(1).split(",")
    if not re.search(r"^  COMMAND", section, flags=re.M):
        return []
    return re.findall(r"^    ([a-z][a-z0-9_-]*)(?:\s|$)", section, flags=re.M)


def _walk(capsys, monkeypatch) -> dict[str, str]:
    out: dict[str, str] = {}
    todo: list[list[str]] = [[]]
    while todo:
        argv = todo.pop(0)
        text = _help(argv, capsys, monkeypatch)
        out["rig" + "".join("-" + a for a in argv)] = text
        todo.extend([*argv, c] for c in _choices(text))
    return out


def test_every_help_text_is_as_recorded(capsys, monkeypatch):
    texts = _walk(capsys, monkeypatch)
    assert len(texts) > 20, sorted(texts)
    if UPDATE:
        for old in GOLDEN.glob("*.txt"):
            old.unlink()
        for key, text in texts.items():
            (GOLDEN / f"{key}.txt").write_text(text)
    recorded = {p.stem: p.read_text() for p in GOLDEN.glob("*.txt")}
    assert sorted(texts) == sorted(recorded), "subcommands added or gone"
    for key, text in texts.items():
        assert text == recorded[key], f"{key}: help text changed"
