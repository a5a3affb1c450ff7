"""Stop signals of a training run: ``SIGINT`` and ``SIGTERM`` end it between updates.

:class:`~memnav_rl.trainers.AsyncDAgger` installs :class:`_StopSignals`' handlers while it
runs (``with trainer:``): a stop signal raises :class:`TrainingInterrupted` in the learner,
except inside a deferred block (an update of ``theta`` and its counters, the start of the
workers), where it is only noted and raised when the outermost block ends, so that no
update is cut in half. Worker processes are started with ``SIGINT`` blocked
(:func:`_children_block_sigint`), so a Ctrl-C of the process group reaches the learner
only, which then stops them.

>>> import signal
>>> err = TrainingInterrupted(signal.SIGTERM)
>>> err.signum == signal.SIGTERM, str(err), isinstance(err, KeyboardInterrupt)
(True, 'training stopped by SIGTERM', True)
"""

from __future__ import annotations

import contextlib
import functools
import signal
import threading
from collections.abc import Callable, Iterator
from typing import Any

__all__ = ["TrainingInterrupted"]

_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class TrainingInterrupted(KeyboardInterrupt):
    """Raised in the learner when ``SIGINT`` or ``SIGTERM`` stops a training run.

    A subclass of ``KeyboardInterrupt``, so ``except Exception`` does not swallow it.
    ``signum`` is the signal's number (``signal.SIGINT`` or ``signal.SIGTERM``).
    """

    def __init__(self, signum: int) -> None:
        self.signum = int(signum)
        super().__init__(f"training stopped by {signal.Signals(self.signum).name}")


class _StopSignals:
    """The stop-signal state of one trainer: its handlers, deferral depth and signals seen.

    ``received``: the signal that interrupted the run (``None`` if none did);
    ``stopping``: set while the trainer cleans up, when further signals are ignored.
    """

    def __init__(self) -> None:
        self.depth = 0
        self.pending: int | None = None
        self.received: int | None = None
        self.stopping = False
        self._saved_handlers: dict[int, Any] = {}

    def clear(self) -> None:
        """Forget the signals of an earlier run."""
        self.received, self.pending, self.stopping = None, None, False

    @contextlib.contextmanager
    def deferred(self) -> Iterator[None]:
        """While active, a stop signal is only noted; it is raised when the outermost block
        ends (so an update of ``theta`` and the counters is never cut in half)."""
        self.depth += 1
        try:
            yield
        except BaseException:
            self.depth -= 1
            raise
        self.depth -= 1
        pending = self.pending
        if self.depth == 0 and pending is not None:
            self.pending = None
            if not self.stopping:
                raise TrainingInterrupted(pending)

    def install(self) -> None:
        """Handle ``SIGINT`` and ``SIGTERM`` here (main thread only: elsewhere Python
        cannot install handlers), keeping the previous handlers for :meth:`restore`."""
        if threading.current_thread() is not threading.main_thread() or self._saved_handlers:
            return
        for signum in _STOP_SIGNALS:
            self._saved_handlers[signum] = signal.signal(signum, self._on_signal)

    def restore(self) -> None:
        """Put the handlers back that :meth:`install` replaced."""
        for signum, handler in self._saved_handlers.items():
            signal.signal(signum, handler if handler is not None else signal.SIG_DFL)
        self._saved_handlers = {}

    def _on_signal(self, signum: int, frame: Any) -> None:
        if self.stopping:
            return
        if self.depth > 0:
            if self.pending is None:
                self.pending = signum
            return
        self.received = signum
        raise TrainingInterrupted(signum)


def _uninterrupted(method: Callable) -> Callable:
    """Run a trainer's ``method`` with stop signals deferred to its end (the trainer keeps
    its :class:`_StopSignals` as ``_signals``)."""

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        with self._signals.deferred():
            return method(self, *args, **kwargs)

    return wrapper


@contextlib.contextmanager
def _children_block_sigint() -> Iterator[None]:
    """Processes started inside the block have ``SIGINT`` blocked from their first
    instruction, so a spawned worker never raises ``KeyboardInterrupt`` (inside a numba
    kernel that became a cascade of ``SystemError``); this process still handles it.

    A signal mask survives ``fork`` and ``exec``, and the threads a worker starts inherit
    it. Only the calling thread's mask changes, so a ``SIGINT`` meanwhile reaches this
    process's handler through another thread. The resource tracker is started first:
    starting it inside the block would unblock ``SIGINT`` (CPython's ``resource_tracker``
    unblocks instead of restoring the caller's mask) and the workers would be born with
    an empty mask. Main thread only; elsewhere the block changes nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    from multiprocessing import resource_tracker

    resource_tracker.ensure_running()
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
