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


class _InterruptedFinalizer:
    """An object whose finalizer is where a Ctrl-C lands (as on a Popen collected at that moment)."""

    def __del__(self):
        signal.raise_signal(signal.SIGINT)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # (the dropped one: the point)
def test_an_interrupt_swallowed_by_a_finalizer_is_raised_when_the_block_ends():
    with pytest.raises(KeyboardInterrupt):
        with Signals(reraise=True) as sig:
            obj = _InterruptedFinalizer()
            del obj  # the KeyboardInterrupt raised in __del__ is dropped by Python ("Exception ignored")
            assert sig.interrupted
    # without reraise the block runs to its end as if nothing had come: what `rig run` did
    with Signals() as sig:
        obj = _InterruptedFinalizer()
        del obj
    assert sig.interrupted
