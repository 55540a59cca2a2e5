"""rig.owner: the process whose death stops a rig (``rig up --owner PID``, ``$RIG_OWNER``)."""

from __future__ import annotations

import os
import select
import subprocess
import sys

import pytest

from rig import owner as owner_mod
from rig.errors import UsageError
from rig.owner import OwnerWatch, owner_from, parse_owner


def _child() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE)


def _end(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.kill()
    p.wait(10)
    p.stdin.close()


def test_parse_owner_takes_a_running_pid_and_names_what_is_wrong():
    assert parse_owner(None) is None and parse_owner("") is None
    assert parse_owner(str(os.getpid())) == os.getpid() == parse_owner(os.getpid())
    for bad in ("abc", "-5", "0", "1.5"):
        with pytest.raises(UsageError, match=r"^rig up --owner: expected a process id \(a positive integer\), got "):
            parse_owner(bad)
    p = _child()
    pid = p.pid
    _end(p)
    with pytest.raises(UsageError, match=rf"^rig up --owner: no process {pid} is running$"):
        parse_owner(pid)


def test_owner_comes_from_the_argument_else_the_environment():
    me = str(os.getpid())
    assert owner_from(None, {}) is None
    assert owner_from(None, {"RIG_OWNER": me}) == os.getpid()
    assert owner_from(me, {"RIG_OWNER": "junk"}) == os.getpid()  # --owner wins
    with pytest.raises(UsageError, match=r"^\$RIG_OWNER: expected a process id"):
        owner_from(None, {"RIG_OWNER": "junk"})


def _watch_sees_the_death(sig_kill: bool) -> None:
    p = _child()
    try:
        w = OwnerWatch(p.pid)
        assert not w.gone()
        if sig_kill:
            p.kill()
        else:
            p.stdin.close()  # it exits by itself
        p.wait(10)
        fd = w.fileno()
        if fd is not None:  # the pidfd is readable once the process has exited
            assert select.select([fd], [], [], 5.0)[0] == [fd]
        assert w.gone()
        w.close()
        assert w.fileno() is None
    finally:
        if not p.stdin.closed:
            _end(p)


@pytest.mark.parametrize("how", ["SIGKILL", "exit"])
def test_watch_through_a_pidfd_sees_the_owner_exit(how):
    _watch_sees_the_death(how == "SIGKILL")


def test_watch_without_pidfds_polls_the_pid_and_its_start_time(monkeypatch):
    def no_pidfd(pid, flags=0):
        raise OSError(38, "Function not implemented")

    monkeypatch.setattr(owner_mod.os, "pidfd_open", no_pidfd)
    w = OwnerWatch(os.getpid())
    assert w.fileno() is None and not w.gone()
    _watch_sees_the_death(sig_kill=True)


def test_a_pid_that_was_never_there_is_gone():
    p = _child()
    pid = p.pid
    _end(p)
    assert OwnerWatch(pid).gone()
