"""rig.signals: SIGTERM ends a long command like Ctrl-C; its cleanup is not cut short."""

from __future__ import annotations

import os
import signal

import pytest

from rig.signals import Signals, deferred_interrupts


def test_sigterm_is_a_keyboard_interrupt_inside_and_restored_after():
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):
        with Signals():
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(1000):  # the handler runs between bytecodes
                pass
    assert signal.getsignal(signal.SIGTERM) is before


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_deferred_interrupts_finish_the_block_then_raise(sig):
    done = []
    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt):
        with deferred_interrupts():
            os.kill(os.getpid(), sig)
            for _ in range(1000):
                pass
            done.append("cleanup finished")
    assert done == ["cleanup finished"]
    assert signal.getsignal(signal.SIGINT) is before


def test_deferred_interrupts_without_a_signal_raise_nothing():
    with deferred_interrupts():
        pass
