"""The house's boundary rules (docs/architecture.md), each checked against the source itself.

- ``rig/`` never imports ``nodes``: the engine reaches the bench only through its profile.
- Nothing reads another object's underscore attributes: a class that needs them is asking for a
  public method.
- A node talks to the runtime only through ``step``, ``status`` and the documented hooks: no
  module of ``nodes/`` imports the runtime, the supervisor or a bus.
- No function of ``rig/`` or ``nodes/`` is over 80 lines and no module over 800: a longer one is
  split into named helpers (or rooms).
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

#: The size rules: lines of a function from its ``def`` to its last line (docstring and comments
#: included, decorators not), and lines of a module (as ``wc -l``).
MAX_FUNCTION_LINES = 80
MAX_MODULE_LINES = 800
#: Functions ("path:Qual.name") and modules ("path") allowed to be longer, each with its reason.
#: None: every offender so far read better split.
ALLOWED_LONG: dict[str, str] = {}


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


def _functions(tree: ast.AST, prefix: str = ""):
    """(qualified name, node) of every function and method, nested ones included."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            name = prefix + node.name
            if not isinstance(node, ast.ClassDef):
                yield name, node
            yield from _functions(node, name + ".")
        else:
            yield from _functions(node, prefix)


def _oversized(path: Path, root: Path = ROOT) -> list[str]:
    """The module itself when over MAX_MODULE_LINES, and each function over MAX_FUNCTION_LINES."""
    rel = path.relative_to(root).as_posix()
    text = path.read_text(encoding="utf-8")
    out = []
    n = len(text.splitlines())
    if n > MAX_MODULE_LINES and rel not in ALLOWED_LONG:
        out.append(f"{rel}: module of {n} lines (at most {MAX_MODULE_LINES})")
    for name, node in _functions(ast.parse(text, str(path))):
        n = node.end_lineno - node.lineno + 1
        if n > MAX_FUNCTION_LINES and f"{rel}:{name}" not in ALLOWED_LONG:
            out.append(f"{rel}:{node.lineno}: {name} is {n} lines (at most {MAX_FUNCTION_LINES})")
    return out


def test_no_function_over_80_lines_and_no_module_over_800():
    bad = [line for p in _sources("rig", "nodes") for line in _oversized(p)]
    assert not bad, "split these into named helpers (docs/architecture.md, the size rules):\n" + "\n".join(bad)


def test_the_checks_see_a_violation(tmp_path):
    """The scanners themselves find what they look for (a test that cannot fail proves nothing)."""
    p = tmp_path / "bad.py"
    p.write_text("import nodes.plant\nfrom nodes import x\nimport importlib\nimportlib.import_module('nodes.core')\n"
                 "def f(bus):\n    return bus._sock, self._ok, getattr(bus, '_fd', None)\n")
    assert [m for _, m in _imports(_tree(p))] == ["nodes.plant", "nodes", "importlib", "nodes.core"]
    found = [ln.split(": ", 1)[1] for ln in _private_reads(p, root=tmp_path)]
    assert found == ["bus._sock", "bus._fd"]


def test_the_size_check_sees_a_violation(tmp_path):
    """Functions (methods and nested ones too) one line over the limit and a module one line over
    are reported, by qualified name; exactly at the limits is fine."""

    def fn(name: str, lines: int, indent: str = "") -> str:  # a function of exactly `lines` lines
        return f"{indent}def {name}():\n" + "".join(f"{indent}    x{i} = {i}\n" for i in range(lines - 1))

    limit = MAX_FUNCTION_LINES
    src = (fn("fits", limit) + "class C:\n" + fn("m", limit + 1, "    ")
           + "def outer():\n" + fn("inner", limit + 1, "    "))
    long = tmp_path / "long.py"
    long.write_text(src + "\n" * (MAX_MODULE_LINES + 1 - len(src.splitlines())))
    found = [ln.split(": ", 1)[1].split(" (")[0] for ln in _oversized(long, root=tmp_path)]
    assert found == [f"module of {MAX_MODULE_LINES + 1} lines", f"C.m is {limit + 1} lines",
                     f"outer is {limit + 2} lines", f"outer.inner is {limit + 1} lines"]
    fits = tmp_path / "fits.py"
    fits.write_text("x = 1\n" * MAX_MODULE_LINES)
    assert _oversized(fits, root=tmp_path) == []
