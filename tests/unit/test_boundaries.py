"""The house's boundary rules (docs/architecture.md), each checked against the source itself.

- ``rig/`` never imports ``nodes``: the engine reaches the bench only through its profile.
- Nothing reads another object's underscore attributes: a class that needs them is asking for a
  public method.
- A node talks to the runtime only through ``step``, ``status`` and the documented hooks: no
  module of ``nodes/`` imports the runtime, the supervisor or a bus.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

#: Underscore names that are public API of their types: namedtuple's, and the stdlib's own.
PUBLIC_UNDERSCORE = {"_replace", "_asdict", "_fields", "_make", "_field_defaults", "_exit", "_getframe"}
#: Reads of a third party's insides, each with its reason.
ALLOWED_PRIVATE = {
    # cantools has no public codec tree; the compiled fast path reads it, and
    # tests/unit/test_dbc_fast.py holds every frame of both DBCs bit-for-bit against cantools.
    ("rig/dbc.py", "_codecs"),
    ("rig/dbc.py", "_conversion"),
    # The config loader's documented per-section hooks (rig/config.py's docstring): the
    # public-method, private-hook shape of python-can's BusABC.recv/_recv_internal.
    ("rig/config.py", "_check"),
    ("rig/config.py", "_check_config"),
}


def _sources(*dirs: str) -> list[Path]:
    return sorted(p for d in dirs for p in (ROOT / d).rglob("*.py"))


def _tree(path: Path) -> ast.AST:
    return ast.parse(path.read_text(encoding="utf-8"), str(path))


def _imports(tree: ast.AST) -> list[tuple[int, str]]:
    """(line, module) of every import, and of every ``import_module("...")`` with a literal name."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.extend((node.lineno, a.name) for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module))
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            out.append((node.lineno, node.args[0].value))
    return out


def _rel(p: Path) -> str:
    return p.relative_to(ROOT).as_posix()


def test_rig_imports_no_nodes():
    bad = [f"{_rel(p)}:{line}: {mod}" for p in _sources("rig") for line, mod in _imports(_tree(p))
           if mod == "nodes" or mod.startswith("nodes.")]
    assert not bad, "rig/ imports nodes/:\n" + "\n".join(bad)


@pytest.mark.parametrize("forbidden", ["rig.runtime", "rig.supervisor", "rig.bus", "rig.rigctl"])
def test_nodes_do_not_reach_into_the_runtime(forbidden):
    bad = [f"{_rel(p)}:{line}: {mod}" for p in _sources("nodes") if "cli" not in p.relative_to(ROOT / "nodes").parts
           for line, mod in _imports(_tree(p)) if mod == forbidden or mod.startswith(forbidden + ".")]
    assert not bad, f"a node imports {forbidden}:\n" + "\n".join(bad)


def _private_reads(path: Path, root: Path = ROOT) -> list[str]:
    rel = path.relative_to(root).as_posix()
    out = []
    for node in ast.walk(_tree(path)):
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("getattr", "hasattr")
                and len(node.args) >= 2 and isinstance(node.args[1], ast.Constant)
                and isinstance(node.args[1].value, str)):
            node = ast.Attribute(value=node.args[0], attr=node.args[1].value, lineno=node.lineno)  # getattr(x, "_y")
        if not isinstance(node, ast.Attribute):
            continue
        name = node.attr
        if not name.startswith("_") or name.startswith("__") or name in PUBLIC_UNDERSCORE:
            continue
        v = node.value
        if isinstance(v, ast.Name) and v.id in ("self", "cls"):
            continue
        if isinstance(v, ast.Call) and isinstance(v.func, ast.Name) and v.func.id == "super":
            continue
        if (rel, name) in ALLOWED_PRIVATE:
            continue
        out.append(f"{rel}:{node.lineno}: {ast.unparse(v)}.{name}")
    return out


def test_no_code_reads_another_objects_private_attributes():
    bad = [line for p in _sources("rig", "nodes") for line in _private_reads(p)]
    assert not bad, "reads of another object's underscore attributes:\n" + "\n".join(bad)


def test_the_checks_see_a_violation(tmp_path):
    """The scanners themselves find what they look for (a test that cannot fail proves nothing)."""
    p = tmp_path / "bad.py"
    p.write_text("import nodes.plant\nfrom nodes import x\nimport importlib\nimportlib.import_module('nodes.core')\n"
                 "def f(bus):\n    return bus._sock, self._ok, getattr(bus, '_fd', None)\n")
    assert [m for _, m in _imports(_tree(p))] == ["nodes.plant", "nodes", "importlib", "nodes.core"]
    found = [ln.split(": ", 1)[1] for ln in _private_reads(p, root=tmp_path)]
    assert found == ["bus._sock", "bus._fd"]
