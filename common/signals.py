"""The one way a node stops on SIGTERM/SIGINT: :class:`SignalStop`.

Every long-running node (router, recorder, coordinator, replay) runs inside a
``SignalStop`` block and waits on it; a signal (or :meth:`SignalStop.request`, for a caller
that stops the node from another thread) ends the wait.

Use::

    from signalfree.common.signals import SignalStop

    with SignalStop(on_signal=recorder.interrupt) as stop:   # handlers set in the main thread
        ...                                                  # start the node
        stop.wait()                                          # until a signal or request()
    stop.received                                            # the signal number, or None

Outside the main thread (a node run from a test's thread) no handler is installed; the
block then ends only by :meth:`request`.

A signal sent to a process lands on any of its threads that does not block it, often one of
Zenoh's; Python then only sets a flag, and runs the handler when the main thread next
executes bytecode. A main thread asleep in an untimed ``Condition.wait`` would never run it
(a recorder once outlived its killed launcher so, its SIGTERM taken by a Zenoh thread).
:func:`wait_for` is ``Condition.wait_for`` for the main thread of a node that has handlers:
it sleeps in slices of :data:`HANDLER_LATENCY_S`, so a handler runs within one slice of its
signal. Every wait of a node's main thread that a handler should end goes through it.

    with cond:
        done = wait_for(cond, lambda: finished or interrupted, timeout_s)
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable
from typing import Any

HANDLER_LATENCY_S = 0.1  # [s wall] at most this long from a signal to its handler's run


def wait_for(cond: threading.Condition, predicate: Callable[[], Any],
             timeout_s: float | None = None) -> Any:
    """``cond.wait_for(predicate, timeout_s)`` (``cond`` held by the caller) that lets a
    signal's handler run within :data:`HANDLER_LATENCY_S` when called from the main thread
    (module docstring); elsewhere exactly ``cond.wait_for``. Returns the last value of
    ``predicate``."""
    if threading.current_thread() is not threading.main_thread():
        return cond.wait_for(predicate, timeout=timeout_s)
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    result = predicate()
    while not result:
        slice_s = HANDLER_LATENCY_S
        if deadline is not None:
            slice_s = min(slice_s, deadline - time.monotonic())
            if slice_s <= 0:
                break
        cond.wait(slice_s)  # a timed wait: the handler of a signal caught meanwhile runs here
        result = predicate()
    return result


class SignalStop:
    """SIGTERM/SIGINT request a stop while inside the ``with`` block. ``wait()`` blocks until
    then; ``on_signal`` is also called from the handler.

    Not a ``threading.Event``: ``Event.set`` takes a plain lock, and a handler that runs while
    the main thread holds that lock (inside ``Event.wait``) would deadlock; this Condition is
    on an RLock.
    """

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self, on_signal: Callable[[], None] | None = None) -> None:
        self._cond = threading.Condition(threading.RLock())
        self._on_signal = on_signal
        self._old: dict[int, Any] = {}
        self._requested = False
        self.received: int | None = None  # the signal number, once one came

    def __enter__(self) -> SignalStop:
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()

    def _handle(self, signum: int, _frame: object) -> None:
        with self._cond:
            self.received = signum
            self._cond.notify_all()
        if self._on_signal is not None:
            self._on_signal()

    def request(self) -> None:
        """Stop as a signal would (from any thread), without calling ``on_signal``."""
        with self._cond:
            self._requested = True
            self._cond.notify_all()

    @property
    def stopped(self) -> bool:
        return self.received is not None or self._requested

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until a signal came or :meth:`request` was called (True), or ``timeout_s``
        passed (False)."""
        with self._cond:
            return wait_for(self._cond, lambda: self.stopped, timeout_s)
