"""SIGTERM / SIGINT during training: finish the current iteration, checkpoint, stop (``--resume`` loses nothing).

A second SIGINT interrupts at once (KeyboardInterrupt). DataLoader workers ignore both signals, so only the main
process decides when to stop (a worker killed by a signal would otherwise end the run with a loader error).
"""
from __future__ import annotations

import signal
import threading

SIGNALS = (signal.SIGTERM, signal.SIGINT)


class StopRequest:
    """Context manager: while active, SIGTERM / SIGINT set ``self.signal`` (the first signal's name) instead of
    ending the process. Inactive outside the main thread (Python delivers signals there only)."""

    def __init__(self):
        self.signal: str | None = None
        self._old: dict = {}

    def _handle(self, signum, frame):
        if self.signal is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signal = signal.Signals(signum).name

    def __enter__(self) -> "StopRequest":
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._handle) for s in SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old = {}


def ignore_in_worker(worker_id: int) -> None:
    """DataLoader ``worker_init_fn``: the worker ignores SIGTERM / SIGINT (the main process stops the run)."""
    for s in SIGNALS:
        signal.signal(s, signal.SIG_IGN)
