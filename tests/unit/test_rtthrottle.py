"""rig.rtthrottle on a stand-in knob file: off while any holder lives, the first value found
restored by the last one to leave, dead holders dropped, and a knob that cannot be written is
said, not fatal."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from rig.rtthrottle import OFF, RtThrottling, throttling_off


@pytest.fixture
def knob(tmp_path):
    f = tmp_path / "sched_rt_runtime_us"
    f.write_text("950000\n")
    return RtThrottling(f, tmp_path / "state")


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_one_holder_turns_it_off_and_back(knob):
    assert knob.acquire(os.getpid()) == 950000
    assert knob.value() == OFF and knob.holders() == [os.getpid()]
    assert knob.release(os.getpid()) == 950000
    assert knob.value() == 950000 and knob.holders() == []


def test_the_last_of_two_holders_restores_what_the_first_found(knob):
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        knob.acquire(other.pid)
        assert knob.acquire(os.getpid()) == 950000  # the second sees -1, but -1 is not what it restores
        assert knob.release(os.getpid()) is None and knob.value() == OFF
        assert knob.release(other.pid) == 950000 and knob.value() == 950000
    finally:
        other.kill()
        other.wait()


def test_a_dead_holder_is_dropped_and_the_value_it_found_comes_back(knob):
    dead = _dead_pid()
    knob.acquire(dead)
    assert knob.value() == OFF
    # rig down of any rig: nobody alive holds it, so the saved value is written back
    assert knob.tidy() == 950000 and knob.value() == 950000
    # and a new holder after a dead one does not take -1 for the value to restore
    knob.acquire(_dead_pid())
    assert knob.acquire(os.getpid()) == 950000
    assert knob.release(os.getpid()) == 950000


def test_a_machine_already_unthrottled_stays_so(knob):
    knob.sysctl.write_text("-1\n")
    with throttling_off(True, knob=knob) as how:
        assert "was -1" in how and knob.value() == OFF
    assert knob.value() == OFF


def test_keep_leaves_the_knob_and_a_knob_that_cannot_be_written_is_said(knob, tmp_path, caplog):
    with throttling_off(False, knob=knob) as how:
        assert how.startswith("kept") and knob.value() == 950000
    bad = RtThrottling(tmp_path / "no" / "such" / "knob", tmp_path / "state2")
    with throttling_off(True, knob=bad) as how:
        assert how.startswith("on (cannot turn it off")
    assert "cannot turn it off" in caplog.text
