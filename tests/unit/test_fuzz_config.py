"""Fuzzed configuration files: ``rig config check`` gives "ok" or one ``error:`` line, exit 2.

Hypothesis mutates the shipped config/rig.toml (its file names made absolute, so the copy can
live anywhere) and runs ``rig config check FILE`` in this process:

- a **type swap** (a value of another TOML kind: string, number, boolean, array, table), an
  **unknown key** in any table, a **non-finite number** (nan, inf) anywhere a number is, and
  **garbage TOML** (text that does not parse) must be refused: exit 2 with one line;
- a **removed key** or table and an **out-of-range number** (negative, zero, huge, tiny) may be
  valid (defaults, ranges): "ok" with exit 0, or one ``error:`` line with exit 2;
- several mutations at once: either outcome, one line;
- never a traceback, never a warning or a second line on stderr.

``rig config check`` builds every node as well (node arguments, the core's control design), so
numbers that make a design numerically singular are refused here, not in a node process.
"""

from __future__ import annotations

import copy
import math
import sys
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from rig.processes import absolutise_paths, dump_toml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_fuzz_cli import run_in_process  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "rig.toml"
BASE = absolutise_paths(tomllib.loads(CONFIG.read_text()), CONFIG.parent)
BASE_TEXT = dump_toml(BASE)
EXAMPLES = 120


def _kind(v) -> str:
    if isinstance(v, bool):
        return "bool"
    if isinstance(v, (int, float)):
        return "num"
    if isinstance(v, str):
        return "str"
    if isinstance(v, list):
        return "array"
    return "table"


def _walk(d, path=()):
    """(path, value) of every value, tables and arrays included (not the root)."""
    if isinstance(d, dict):
        for k, v in d.items():
            yield path + (k,), v
            yield from _walk(v, path + (k,))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            yield path + (i,), v
            yield from _walk(v, path + (i,))


ALL = list(_walk(BASE))
LEAVES = [p for p, v in ALL if not isinstance(v, (dict, list))]
NUMBERS = [p for p, v in ALL if _kind(v) == "num"]
TABLES = [()] + [p for p, v in ALL if isinstance(v, dict)]
KEYED = [p for p, v in ALL if not isinstance(p[-1], int)]  # removable keys (not array items)


def _get(d, path):
    for p in path:
        d = d[p]
    return d


def _set(d, path, v):
    _get(d, path[:-1])[path[-1]] = v


SAMPLES = {"bool": [True, False], "num": [0, 1, -3, 2.5, 500000], "str": ["", "x", "dcs", "1.0", "true"],
           "array": [[], [1, 2], ["a"], [[1.0]]], "table": [{}, {"k": 1}]}
keys = st.from_regex(r"\A[a-z][a-z0-9_]{0,14}\Z")
scalars = st.one_of(st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=False, allow_infinity=False),
                    st.text(max_size=8))
EXTREMES = [-1, 0, 1, -1e300, 1e300, 2**63, -2**63, 10**30, 1e-300, -1e-300, 0.5, -0.0, 65536, 2**31]


@st.composite
def swap(draw):
    path = draw(st.sampled_from([p for p, _ in ALL]))
    cur = _kind(_get(BASE, path))
    kind = draw(st.sampled_from([k for k in SAMPLES if k != cur]))
    return ("swap", path, draw(st.sampled_from(SAMPLES[kind])))


@st.composite
def unknown_key(draw):
    path = draw(st.sampled_from(TABLES))
    table = _get(BASE, path)
    key = draw(keys.filter(lambda k: k not in table))
    return ("unknown", path + (key,), draw(scalars))


@st.composite
def nonfinite(draw):
    return ("nonfinite", draw(st.sampled_from(NUMBERS)), draw(st.sampled_from([math.nan, math.inf, -math.inf])))


@st.composite
def removed(draw):
    return ("remove", draw(st.sampled_from(KEYED)), None)


@st.composite
def out_of_range(draw):
    path = draw(st.sampled_from(NUMBERS))
    v = _get(BASE, path)
    new = draw(st.one_of(st.sampled_from(EXTREMES + [-v, v * 1000, v / 1000, v + 1]),
                         st.floats(allow_nan=False, allow_infinity=False), st.integers(-2**64, 2**64)))
    return ("range", path, new)


DEFINITE = {"swap", "unknown", "nonfinite"}


def apply(data: dict, mutation) -> None:
    kind, path, value = mutation
    try:
        parent = _get(data, path[:-1])
    except (KeyError, IndexError, TypeError):  # an earlier mutation removed or replaced the parent
        return
    if not isinstance(parent, (dict, list)):  # an earlier swap replaced the table by a value
        return
    if kind == "remove":
        if isinstance(parent, dict) and path[-1] in parent:
            del parent[path[-1]]
        return
    if isinstance(parent, list) and not (isinstance(path[-1], int) and path[-1] < len(parent)):
        return
    _set(data, path, copy.deepcopy(value))


@st.composite
def text_garbage(draw):
    """The TOML text with bytes inserted, removed or replaced, lines cut or doubled."""
    text = BASE_TEXT
    lines = text.split("\n")
    op = draw(st.sampled_from(["truncate", "insert", "delete_line", "dup_line", "replace", "unbalance"]))
    if op == "truncate":
        text = text[: draw(st.integers(0, len(text) - 1))]
    elif op == "insert":
        at = draw(st.integers(0, len(text)))
        junk = draw(st.one_of(st.sampled_from(["=", "[", "]", '"', "'", "[[", "]]", "\n[", "= =", "\\", "#", ",",
                                               "\n=\n", "{", "}", "\x01", "\u00e9", "\ufeff"]),
                              st.text(max_size=6)))
        text = text[:at] + junk + text[at:]
    elif op == "delete_line":
        i = draw(st.integers(0, len(lines) - 1))
        text = "\n".join(lines[:i] + lines[i + 1:])
    elif op == "dup_line":
        i = draw(st.integers(0, len(lines) - 1))
        text = "\n".join(lines[: i + 1] + [lines[i]] + lines[i + 1:])
    elif op == "replace":
        at = draw(st.integers(0, len(text) - 1))
        text = text[:at] + draw(st.characters(blacklist_categories=("Cs",))) + text[at + 1:]
    else:
        i = draw(st.integers(0, len(lines) - 1))
        lines[i] = lines[i].replace("]", "", 1) if "]" in lines[i] else lines[i] + " ["
        text = "\n".join(lines)
    return text


def check_file(path: Path, definite: bool) -> tuple[int, str]:
    rc, out, err = run_in_process(["config", "check", str(path)])
    shown = f"rig config check -> exit {rc}; stdout {out[-300:]!r}; stderr {err[-3000:]!r}"
    assert "Traceback" not in err and "Warning" not in err, shown
    lines = [ln for ln in err.split("\n") if ln.strip()]
    if rc == 0:
        assert out == "ok\n" and not lines, shown
        assert not definite, "a definitely invalid configuration passed the check: " + shown
    else:
        assert rc == 2, shown
        assert len(lines) == 1 and lines[0].startswith("error: "), shown
        assert out == "", shown
    return rc, err


SETTINGS = dict(deadline=None, database=None, derandomize=True, phases=(Phase.explicit, Phase.generate),
                suppress_health_check=list(HealthCheck))


def test_the_base_copy_is_ok(tmp_path):
    p = tmp_path / "rig.toml"
    p.write_text(BASE_TEXT)
    assert check_file(p, definite=False)[0] == 0


@pytest.mark.parametrize("family", ["swap", "unknown", "nonfinite"])
def test_definitely_invalid_mutations_are_refused_in_one_line(family, tmp_path):
    strat = {"swap": swap(), "unknown": unknown_key(), "nonfinite": nonfinite()}[family]

    @settings(max_examples=EXAMPLES, **SETTINGS)
    @given(m=strat)
    def fuzz(m):
        data = copy.deepcopy(BASE)
        apply(data, m)
        p = tmp_path / "rig.toml"
        p.write_text(dump_toml(data))
        rc, err = check_file(p, definite=True)
        if family == "unknown":  # the message names the key
            assert repr(m[1][-1]) in err or f".{m[1][-1]}:" in err or f"{m[1][-1]}:" in err, (m, err)

    fuzz()


@pytest.mark.parametrize("family", ["remove", "range"])
def test_possibly_valid_mutations_are_ok_or_one_line(family, tmp_path):
    strat = {"remove": removed(), "range": out_of_range()}[family]

    @settings(max_examples=EXAMPLES, **SETTINGS)
    @given(m=strat)
    def fuzz(m):
        data = copy.deepcopy(BASE)
        apply(data, m)
        p = tmp_path / "rig.toml"
        p.write_text(dump_toml(data))
        check_file(p, definite=False)

    fuzz()


def test_several_mutations_at_once(tmp_path):
    @settings(max_examples=EXAMPLES, **SETTINGS)
    @given(ms=st.lists(st.one_of(swap(), unknown_key(), nonfinite(), removed(), out_of_range()), min_size=2,
                       max_size=4))
    def fuzz(ms):
        data = copy.deepcopy(BASE)
        for m in ms:
            apply(data, m)
        p = tmp_path / "rig.toml"
        p.write_text(dump_toml(data))
        check_file(p, definite=False)

    fuzz()


def test_garbage_toml_is_refused_in_one_line(tmp_path):
    @settings(max_examples=EXAMPLES, **SETTINGS)
    @given(text=text_garbage())
    def fuzz(text):
        p = tmp_path / "rig.toml"
        p.write_text(text, encoding="utf-8")
        try:
            tomllib.loads(text)
            parses = True
        except tomllib.TOMLDecodeError:
            parses = False
        rc, err = check_file(p, definite=not parses)
        if not parses:
            assert "not valid TOML" in err, err

    fuzz()


@pytest.mark.parametrize("content", [b"", b"\xff\xfe\x00garbage", b"\x00" * 64, b"[rig]\nname = \"\xe9\"\n",
                                     b"[[bus]]\n", b"bus = 5\n", b"[bus.dcs]\n", b"[nodes.core]\nimpl = 1\n"])
def test_odd_files_are_refused_in_one_line(content, tmp_path):
    p = tmp_path / "rig.toml"
    p.write_bytes(content)
    check_file(p, definite=True)


def test_numerically_singular_designs_are_refused_in_one_line(tmp_path):
    # found by this fuzz: a weight of 1e300 or a model entry of 1e-300 made numpy raise
    # LinAlgError out of the core's design (and print overflow warnings)
    for path, value in ((("controller", "weights", 2), 1e300), (("controller", "model_b", 1, 1), 1e-300),
                        (("controller", "model_a", 0, 0), 1e300)):
        data = copy.deepcopy(BASE)
        _set(data, path, value)
        p = tmp_path / "rig.toml"
        p.write_text(dump_toml(data))
        rc, err = check_file(p, definite=True)
        assert "design" in err, err


def test_node_arguments_and_classes_are_checked(tmp_path):
    for path, value, words in ((("nodes", "daq1", "args", "role"), 5, "nodes.daq1.args.role"),
                               (("nodes", "act_a8", "args", "actuator"), "zz", "nodes.act_a8.args.actuator"),
                               (("nodes", "core", "impl"), "nodes.nosuch:X", "nodes.core.impl"),
                               (("nodes", "core", "impl"), "nodes.core.node:Nope", "nodes.core.impl")):
        data = copy.deepcopy(BASE)
        _set(data, path, value)
        p = tmp_path / "rig.toml"
        p.write_text(dump_toml(data))
        rc, err = check_file(p, definite=True)
        assert words in err, err
