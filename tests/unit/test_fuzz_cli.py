"""Fuzzed command lines, with no rig running: one ``error: ...`` line and exit 2, never a traceback.

For every subcommand (every leaf of the ``rig`` parser, found by walking it), hypothesis builds
argument lists from the subcommand's own options and choices, values that break parsers (empty,
``nan``, ``inf``, huge, negative, ``%s`` format strings, unicode, path-like words, ``RIG/BUS``
names, cansend-like frames) and random text. Each command line runs in this process through
:func:`rig.cli.main.main` (stdout and stderr captured, a watchdog against hangs):

- exit 2 prints exactly one stderr line, starting ``error:``;
- exit 0 or 1 (a valid invocation: ``--help``, ``fault list``, ``design``...) prints at most one;
- nothing prints ``Traceback``, and no exception other than argparse's exit leaves ``main``.

Commands that start real work when their arguments are valid (``up``, ``demo``, ``run``,
``sim``, ``bench``, ``vcan``) run only when the parsed arguments must be refused before
anything starts (a broken ``--config``, an unknown backend, node, figure or scenario); otherwise
only their parser is exercised. ``--wait`` (dump, record) is left out: it watches a bus that is
not up, by design, until stopped.

A few command lines also run as real processes (``python -m rig.cli.main``) to check the entry
point itself. Known bugs of commands whose owners are still working are strict xfails below.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from rig.cli.main import build_parser, main

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = int(os.environ.get("RIG_FUZZ_EXAMPLES", "50"))  # per subcommand
#: A command line that runs longer than this is a hang.
HANG_S = 20.0

# ---------------------------------------------------------------------------- the parser's leaves


def _leaves(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield path, parser
        return
    for name, sp in subs[0].choices.items():
        yield from _leaves(sp, path + (name,))


PARSER = build_parser()  # for the guard's own parsing (main() builds a fresh one every run)
LEAVES = {path: p for path, p in _leaves(PARSER)}
PATHS = sorted(LEAVES)

#: Commands that do real work (start a rig, simulate, benchmark, boot a VM) when their arguments
#: are valid.
GUARDED = {"up", "demo", "run", "sim", "bench", "vcan"}
#: Options left out of the vocabulary (see the module docstring).
EXCLUDED = {("dump",): {"--wait"}, ("record",): {"--wait"}}
# rig cmd: its known bugs (help text, non-finite or huge --timeout) are strict xfails below; the
# fuzz keeps to finite short timeouts so that a valid command waits at most a moment
for _p in PATHS:
    if _p[0] == "cmd":
        EXCLUDED[_p] = {"-h", "--help", "--timeout"}

WORDS = [
    "", " ", "-", "--", "-x", "--no-such-option", "0", "1", "-1", "2", "10", "0.5", "1e309", "-1e309", "nan", "inf",
    "-inf", "1e-300", "99999999999999999999", "0x10", "1_000", "+1.85%", "%", "%s", "%(prog)s", "%d%%", "{}",
    "a b", "\u00e9\u00e8", "\u2603", "\t", "\\", "'", '"', ";", "$(id)", "`id`", "*", "?", "..", "../..",
    "dcs", "harness", "vcan0", "can0", "nosuch", "RIG/dcs", "x/dcs", "/dcs", "dcs/", "a/b/c", "dcs,100:7F0",
    "100:7F0", "100~7F0", "#0", "123#", "#", "123#11", "123#R", "123#R9", "123##1AA", "12345678#11", "1234567890#11",
    "123#GG", "123#1", "7FF#0011223344556677", "800#00", "core", "daq1", "plant", "act_a8", "supervisor",
    "bus-dcs", "loe", "lock", "bias", "a8", "wf", "p_hi", "A8=0.4", "a8=", "=0.4", "observer", "smc", "lqr",
    "fig4", "fig99", "all", "eq34", "min_effort", "1,1,1", "1,0.4", "nan,1,1", "500ms", "2s", "-2s", "100/50",
    "SIGKILL", "SIGFOO", "9", "-9", "x.log", "x.asc", "x.blf", "x.mf4", "x.txt", "x", "/nonexistent/dir/x.log",
    "/dev/null", "/", "/proc/self/status", "README.md", "config/rig.toml", "dbc/dcs.dbc",
    "PI_T", "DAQ_GASPATH.PI_T", "NO.SUCH", "rigbus", "socketcan", "udp_multicast", "virtual", "auto", "bogus",
]


def _vocabulary(path: tuple[str, ...]) -> tuple[list[tuple[str, bool]], list[str]]:
    """(options with "takes a value", path-specific words) of one leaf."""
    p = LEAVES[path]
    excluded = EXCLUDED.get(path, set())
    opts, words = [], []
    for a in p._actions:
        if a.choices:
            words += [str(c) for c in a.choices]
        for s in a.option_strings:
            if s not in excluded:
                opts.append((s, a.nargs != 0))
    return opts, words


@pytest.fixture(scope="module")
def poison(tmp_path_factory) -> dict[str, str]:
    """Configuration files that every command must refuse before it starts anything."""
    d = tmp_path_factory.mktemp("poison")
    (d / "garbage.toml").write_text("[bus.dcs\nthis is = = not toml\n")
    (d / "unknown.toml").write_text((ROOT / "config" / "rig.toml").read_text() + "\n[no_such_section]\nx = 1\n")
    (d / "typed.toml").write_text((ROOT / "config" / "rig.toml").read_text().replace("bitrate = 500000",
                                                                                      'bitrate = "fast"'))
    (d / "binary.toml").write_bytes(b"\xff\xfe\x00\x01garbage")
    return {"garbage": str(d / "garbage.toml"), "unknown": str(d / "unknown.toml"), "typed": str(d / "typed.toml"),
            "binary": str(d / "binary.toml"), "missing": str(d / "missing.toml"), "dir": str(d)}


def argv_strategy(path: tuple[str, ...], poison: dict[str, str]):
    opts, words = _vocabulary(path)
    value = st.one_of(
        st.sampled_from(WORDS + words + list(poison.values())),
        # any character but NUL (argv cannot hold it) and line breaks (a strict xfail below)
        st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00\n\r"), max_size=12),
        st.integers(-10**12, 10**12).map(str),
        st.floats(allow_nan=True, allow_infinity=True).map(repr),
    )
    if path[0] == "cmd":  # finite, short timeouts only (see EXCLUDED)
        timeout = st.sampled_from(["0", "-1", "0.1", "0.2", "abc", "", "1e-9"])
        token = st.one_of(value.map(lambda v: [v]), st.sampled_from([o for o, _ in opts]).map(lambda o: [o]),
                          st.tuples(st.sampled_from([o for o, v in opts if v] or ["--x"]), value).map(list),
                          timeout.map(lambda v: ["--timeout", v]))
        tail = st.just(["--timeout", "0.1"])
    else:
        token = st.one_of(value.map(lambda v: [v]), st.sampled_from([o for o, _ in opts]).map(lambda o: [o]),
                          st.tuples(st.sampled_from([o for o, v in opts if v] or ["--x"]), value).map(list))
        tail = st.just([])
    return st.tuples(st.lists(token, max_size=5), st.one_of(tail, st.just([]))).map(
        lambda x: list(path) + [w for t in x[0] for w in t] + x[1])


# ---------------------------------------------------------------------------- running one command line


def run_in_process(argv: list[str]) -> tuple[int, str, str]:
    """``main(argv)`` with stdout/stderr captured and stdin empty; (code, stdout, stderr).

    Runs in a worker thread so that a hang fails the test instead of stopping it.
    """
    out, err = io.StringIO(), io.StringIO()
    result: dict = {}

    def target():
        try:
            result["rc"] = main(argv)
        except SystemExit as exc:  # argparse's own exits: --help, --version, a bad option
            code = exc.code
            result["rc"] = code if isinstance(code, int) else (0 if code is None else 2)
            if isinstance(code, str):
                err.write(code + "\n")
        except BaseException as exc:  # noqa: BLE001 - the property is that nothing escapes
            result["exc"] = exc

    saved_in = sys.stdin
    sys.stdin = io.StringIO("")
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            t = threading.Thread(target=target, daemon=True, name="cli-fuzz")
            t.start()
            t.join(HANG_S)
    finally:
        sys.stdin = saved_in
    if t.is_alive():
        pytest.fail(f"rig {' '.join(argv)!r}: still running after {HANG_S:g} s (a hang)")
    if "exc" in result:
        exc = result["exc"]
        raise AssertionError(f"rig {argv!r}: {type(exc).__name__} escaped main(): {exc}") from exc
    return result["rc"], out.getvalue(), err.getvalue()


def check_outcome(argv: list[str], rc: int, out: str, err: str) -> None:
    shown = f"rig {argv!r} -> exit {rc}; stderr: {err[-2000:]!r}"
    assert "Traceback" not in err and "Traceback" not in out, shown
    assert rc in (0, 1, 2), shown
    lines = [ln for ln in err.split("\n") if ln.strip()]  # lines as a shell counts them (wc -l)
    if rc == 2:
        assert len(lines) == 1 and lines[0].startswith("error:"), shown
    else:
        assert len(lines) <= 1, shown


def _must_refuse_early(path: tuple[str, ...], argv: list[str], poison: dict[str, str]) -> bool:
    """For a GUARDED command with valid syntax: are its arguments refused before anything starts?"""
    from rig.config import BACKENDS, load_config
    from rig.errors import RigError
    from rig.paths import _NAME_RE

    ns = PARSER.parse_args(argv)
    config = getattr(ns, "config", None)
    if config is not None:
        if config in poison.values():
            return True
        try:
            load_config(config)
        except RigError:
            return True  # any broken configuration is refused first
    if path == ("up",):
        name = ns.name
        if name is not None and not _NAME_RE.match(name):
            return True
        if ns.bus is not None and ns.bus not in BACKENDS:
            return True
        nodes = [n for o in (ns.only or []) for n in o.split(",")]
        known = set(load_config(config).nodes)
        return any(n.strip() and n.strip() not in known for n in nodes)
    if path == ("sim",):
        from nodes.cli.sim import FIGURE_CHOICES

        return ns.figure not in FIGURE_CHOICES or not (0.01 <= ns.dt_ms <= 10.0)
    if path == ("run",):
        return not Path(ns.scenario).is_file()
    return False


def fuzz_one(path: tuple[str, ...], argv: list[str], poison: dict[str, str]) -> None:
    if path[0] in GUARDED and not _parse_exits(argv):
        if not _must_refuse_early(path, argv, poison):
            return  # valid arguments of a command that starts real work: its parser only
        rc, out, err = run_in_process(argv)
        check_outcome(argv, rc, out, err)
        assert rc == 2, f"rig {argv!r}: expected a refusal (exit 2), got {rc}"
        return
    check_outcome(argv, *run_in_process(argv))


def _parse_exits(argv: list[str]) -> bool:
    """Does the parser itself end this command line (an error, --help)?"""
    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        try:
            PARSER.parse_args(argv)
        except SystemExit:
            return True
    return False


# ---------------------------------------------------------------------------- the fuzz


def _stop_brokers() -> None:
    """``rig cmd`` opens the bus it sends on (its broker starts and idles out): stop it now."""
    from rig.bus import rigbus_control
    from rig.errors import BusError

    for bus in ("dcs", "harness"):
        try:
            rigbus_control(None, bus, {"op": "stop"}, timeout=2.0)
        except BusError:
            pass
    deadline = time.monotonic() + 10
    from rig import paths

    d = paths.run_dir(create=False)
    while list(d.glob("bus-*.pid")) and time.monotonic() < deadline:
        time.sleep(0.1)


@pytest.mark.parametrize("path", PATHS, ids=[" ".join(p) for p in PATHS])
def test_fuzzed_arguments_give_one_line_and_exit_2(path, poison, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # outputs of valid commands (plots, reports) land here
    monkeypatch.setenv("RIG_CONFIG", str(ROOT / "config" / "rig.toml"))

    @settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=True,
              phases=(Phase.explicit, Phase.generate), suppress_health_check=list(HealthCheck))
    @given(argv=argv_strategy(path, poison))
    def fuzz(argv):
        fuzz_one(path, argv, poison)

    try:
        fuzz()
    finally:
        if path[0] == "cmd":
            _stop_brokers()


# explicit command lines, run through main(): each is bad input and must be refused in one line
BAD = [
    ["config", "check", "/nonexistent.toml"], ["config", "check", "/"], ["config", "check", "/dev/null"],
    ["config", "check", "README.md"], ["send", "%s#%s"], ["send", "123#11", "dcs", "harness"], ["send"],
    ["dump", "-t", "q"], ["dump", "-n", "-5"], ["record", "x.wav"], ["record", "x.log", "--duration", "-1"],
    ["replay", "/nonexistent.log", "--speed", "nan"], ["plot", "x.log"], ["kill", "core", "-s", "SIGFOO"],
    ["logs", "nosuch"], ["fault", "inject", "nosuch", "a8"], ["fault", "inject", "loe", "a8", "7"],
    ["fault", "clear"], ["bus", "fault", "dcs", "--drop", "nan"], ["schedule", "check", "--config", "/"],
    ["design", "--fhat", "2,2,2"], ["sim", "fig99"], ["sim", "fig4", "--dt-ms", "inf"],
    ["up", "--bus", "bogus"], ["up", "--only", "nosuch"], ["up", "--name", "a/b"], ["demo", "--bus", "bogus"],
    ["run", "/nonexistent.toml", "--lockstep"], ["fuzz", "--rate", "0"], ["fuzz", "--kinds", "bogus"],
    ["fuzz", "--weights", "random=x"], ["fuzz", "--weights", "random=-1"], ["fuzz", "nosuch"],
    ["cmd", "setpoint"], ["cmd", "setpoint", "--pi-t", "nan%"], ["cmd", "law", "bogus"], ["cmd", "fhat", "a8=9"],
    ["status", "--name", "%(prog)s"], ["bench", "nosuch"], ["vcan", "up", "--txqueuelen", "x"],
]


@pytest.mark.parametrize("argv", BAD, ids=[" ".join(a) or "-" for a in BAD])
def test_bad_command_lines_are_refused_in_one_line(argv, tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    rc, out, err = run_in_process(argv)
    check_outcome(argv, rc, out, err)
    assert rc == 2, (argv, rc, err)


@pytest.mark.parametrize("argv", [
    ["send", "123#GG"], ["config", "check", "/dev/null"], ["up", "--only", "nosuch,core"],
    ["fuzz", "--duration", "nan"], ["dump", "--no-such-option"], ["fault", "inject", "loe", "a8", "nan"],
])
def test_the_entry_point_as_a_process_gives_one_line_and_exit_2(argv):
    r = subprocess.run([sys.executable, "-m", "rig.cli.main", *argv], capture_output=True, text=True, timeout=120,
                       cwd=ROOT)
    check_outcome(argv, r.returncode, r.stdout, r.stderr)
    assert r.returncode == 2 and r.stdout == ""


def test_a_valid_invocation_without_a_rig_is_refused_not_started():
    # the commands that need a running rig say so in one line
    for argv in (["status"], ["down"], ["kill", "core"], ["send", "123#11"], ["dump", "-n", "1"],
                 ["record", "x.log"], ["fault", "status"], ["fuzz", "--duration", "0.1"]):
        rc, out, err = run_in_process(argv)
        check_outcome(argv, rc, out, err)
        assert rc == 2 and "not up" in err, (argv, err)


# ---------------------------------------------------------------------------- known bugs (rig cmd)

CMD_BUG = ("rig/cli/cmd.py add_subparser: the 'setpoint' help string has an unescaped '%' ('in %: --pi-t'), "
           "so `rig cmd --help` raises ValueError in argparse's help formatter (a traceback); fix: 'in %%:'")


def test_cmd_help_is_printed():
    rc, out, err = run_in_process(["cmd", "--help"])
    check_outcome(["cmd", "--help"], rc, out, err)
    assert rc == 0 and "setpoint" in out


def test_cmd_infinite_timeout_is_refused():
    rc, out, err = run_in_process(["cmd", "setpoint", "--pi-t", "1%", "--timeout", "inf"])
    _stop_brokers()
    check_outcome(["cmd", "--timeout", "inf"], rc, out, err)
    assert rc == 2


def test_cmd_nan_timeout_is_refused():
    r = None
    p = subprocess.Popen([sys.executable, "-m", "rig.cli.main", "cmd", "setpoint", "--pi-t", "1%", "--timeout", "nan"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        out, err = p.communicate(timeout=15)
        r = p.returncode
    except subprocess.TimeoutExpired:
        p.kill()
        p.communicate()
    finally:
        _stop_brokers()
    assert r == 2, "still waiting after 15 s"
    check_outcome(["cmd", "--timeout", "nan"], r, out, err)


def test_cmd_without_a_rig_says_it_is_not_up():
    try:
        rc, out, err = run_in_process(["cmd", "setpoint", "--pi-t", "1%", "--timeout", "0.2"])
    finally:
        _stop_brokers()
    check_outcome(["cmd"], rc, out, err)
    assert rc == 2 and "not up" in err, err


def test_an_argument_with_a_line_break_is_still_one_line():
    rc, out, err = run_in_process(["status", "first\nsecond"])  # "unrecognized arguments: first<LF>second"
    check_outcome(["status", "first\nsecond"], rc, out, err)
