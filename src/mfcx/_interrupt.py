"""Graceful stops: SIGINT (Ctrl-C) and SIGTERM end a solve after its current iteration.

Inside :class:`GracefulStop` the first SIGINT or SIGTERM only sets a flag, which the solver polls after each
outer iteration (``should_stop``); it then writes a final checkpoint and a summary marked interrupted. A second
SIGINT raises :class:`KeyboardInterrupt` at once, for a user who does not want to wait for the iteration to end.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType

SIGNAL_NAMES = {signal.SIGINT: "SIGINT", signal.SIGTERM: "SIGTERM"}


class GracefulStop:
    """A context manager that turns SIGINT/SIGTERM into a stop request; call it to ask whether one came."""

    def __init__(self, on_signal=None) -> None:
        self.signal: int | None = None
        self._old: dict[int, object] = {}
        self._on_signal = on_signal

    def __call__(self) -> bool:
        return self.signal is not None

    @property
    def name(self) -> str | None:
        return None if self.signal is None else SIGNAL_NAMES.get(self.signal, str(self.signal))

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.signal is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signal = signum
        if self._on_signal is not None:
            self._on_signal(SIGNAL_NAMES.get(signum, str(signum)))

    def __enter__(self) -> GracefulStop:
        if threading.current_thread() is threading.main_thread():
            for s in SIGNAL_NAMES:
                self._old[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, old in self._old.items():
            signal.signal(s, old)  # type: ignore[arg-type]
        self._old.clear()
