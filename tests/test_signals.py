"""memnav_rl.trainers.signals: a stop signal interrupts between updates, never inside one.

Signals are sent to this process itself (``signal.raise_signal``); no worker is started.
"""

import signal

import pytest

from memnav_rl.trainers import TrainingInterrupted
from memnav_rl.trainers.signals import _StopSignals, _uninterrupted


@pytest.fixture
def signals():
    stop = _StopSignals()
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    stop.install()
    yield stop
    stop.restore()
    assert {s: signal.getsignal(s) for s in before} == before  # the old handlers are back


def test_a_signal_outside_a_deferred_block_raises_at_once_with_its_number(signals):
    with pytest.raises(TrainingInterrupted) as info:
        signal.raise_signal(signal.SIGTERM)
    assert info.value.signum == signal.SIGTERM and signals.received == signal.SIGTERM
    assert isinstance(info.value, KeyboardInterrupt)
    assert str(info.value) == "training stopped by SIGTERM"


def test_a_deferred_signal_is_raised_when_the_outermost_block_ends(signals):
    done = []
    with pytest.raises(TrainingInterrupted) as info:
        with signals.deferred():
            with signals.deferred():
                signal.raise_signal(signal.SIGINT)
                signal.raise_signal(signal.SIGTERM)  # the first one pending wins
                done.append("inner")
            done.append("outer")  # the inner block's end does not raise
    assert done == ["inner", "outer"] and info.value.signum == signal.SIGINT
    assert signals.pending is None and signals.depth == 0
    with signals.deferred():  # nothing pending any more
        pass


def test_an_error_inside_the_block_wins_and_cleanup_ignores_signals(signals):
    with pytest.raises(ZeroDivisionError):
        with signals.deferred():
            signal.raise_signal(signal.SIGINT)
            raise ZeroDivisionError("inside the update")
    assert signals.depth == 0 and signals.pending == signal.SIGINT  # not raised over the error
    signals.clear()
    signals.stopping = True
    signal.raise_signal(signal.SIGTERM)  # ignored while stopping
    with signals.deferred():
        pass
    assert signals.received is None and signals.pending is None


def test_an_uninterrupted_method_finishes_before_the_signal_is_raised(signals):
    class Loop:
        _signals = signals
        steps = 0

        @_uninterrupted
        def update(self):
            signal.raise_signal(signal.SIGINT)
            self.steps += 1
            return "updated"

    loop = Loop()
    with pytest.raises(TrainingInterrupted):
        loop.update()
    assert loop.steps == 1  # the update was not cut in half
