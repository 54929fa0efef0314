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
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from typing import Any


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
            return self._cond.wait_for(lambda: self.stopped, timeout=timeout_s)
