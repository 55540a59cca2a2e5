"""rig.cpuprofile: samples come from the CPU a process uses, not from the time it sleeps; the
folded form round-trips; ``rig cpuprofile`` prints the tables and refuses what is not a profile."""

from __future__ import annotations

import json
import subprocess
import sys
import time

from rig import cpuprofile


def _burn(seconds: float) -> int:
    end = time.process_time() + seconds
    n = 0
    while time.process_time() < end:
        n += 1
    return n


def test_a_busy_function_takes_the_samples_and_a_sleep_takes_none():
    s = cpuprofile.CpuSampler().start()
    try:
        _burn(0.3)
        busy = sum(s.stacks.values())
        time.sleep(0.3)
        asleep = sum(s.stacks.values()) - busy
    finally:
        s.stop()
    # ITIMER_PROF fires at the scheduler's tick (100-1000 Hz): 0.3 s of CPU is 30-300 samples
    assert busy >= 20, busy
    assert asleep <= 2, asleep
    hot = [st for st in s.stacks if any(f.startswith("_burn (tests/unit/test_cpuprofile.py:") for f in st)]
    assert sum(s.stacks[st] for st in hot) >= 0.9 * busy
    # stopped: no more samples, and SIGPROF is back to what it was
    n = sum(s.stacks.values())
    _burn(0.05)
    assert sum(s.stacks.values()) == n


def test_folded_stacks_round_trip_and_the_tables_count_self_and_inclusive(tmp_path):
    s = cpuprofile.CpuSampler()
    s.stacks[("main (a.py:1)", "loop (a.py:5)", "recv (b.py:9)")] = 6
    s.stacks[("main (a.py:1)", "loop (a.py:6)")] = 3
    s.stacks[("main (a.py:1)", "other (c.py:2)")] = 1
    p = tmp_path / "node.folded"
    s.write(p)
    back = cpuprofile.read_folded(p)
    assert back == s.stacks
    total, own, incl = cpuprofile.tables(back)
    assert total == 10
    assert own[0] == ("recv (b.py:9)", 6)
    # loop's two lines are one function; main is in every sample and is left out
    assert dict(incl) == {"loop (a.py)": 9, "recv (b.py)": 6, "other (c.py)": 1}
    text = cpuprofile.render("node", back)
    assert text.splitlines()[0] == "node: 10 samples" and " 90.0% loop (a.py)" in text


def _rig(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rig.cli.main", *args], capture_output=True, text=True, timeout=60)


def test_rig_cpuprofile_prints_each_process_largest_first(tmp_path):
    for name, n in (("small", 2), ("big", 7)):
        (tmp_path / f"{name}.folded").write_text(f"main (m.py:1);work (w.py:3) {n}\nmain (m.py:1) 1\n")
    r = _rig("cpuprofile", str(tmp_path), "--top", "3")
    assert r.returncode == 0, r.stderr
    assert r.stdout.index("big: 8 samples") < r.stdout.index("small: 3 samples")
    r = _rig("cpuprofile", str(tmp_path), "--process", "small", "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert list(doc) == ["small"] and doc["small"]["self"][0] == {"line": "work (w.py:3)", "samples": 2}


def test_rig_cpuprofile_refuses_a_directory_without_profiles_and_an_unknown_process(tmp_path):
    r = _rig("cpuprofile", str(tmp_path))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no CPU profiles" in r.stderr
    (tmp_path / "a.folded").write_text("main (m.py:1) 1\n")
    r = _rig("cpuprofile", str(tmp_path), "--process", "zz")
    assert r.returncode == 2 and "zz" in r.stderr
    r = _rig("cpuprofile", str(tmp_path / "nope"))
    assert r.returncode == 2 and "nope" in r.stderr
