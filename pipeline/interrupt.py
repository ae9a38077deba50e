"""Stopping long runs with Ctrl-C (SIGINT) or SIGTERM without losing work.

A run wraps its loop in `StopRequests`; the first signal asks it to stop at its next safe point
(the end of an iteration), where it saves what `--resume` needs and raises `Interrupted`; the
console script turns that into one line on stderr and exit status 128 + signal (130 for
Ctrl-C, 143 for SIGTERM). A second signal stops at once.
"""

from __future__ import annotations

import shlex
import signal
import sys
import threading


class Interrupted(Exception):
    """A run stopped by a signal after saving its state; `exit_code` is 128 + the signal."""

    def __init__(self, signum: int, message: str):
        super().__init__(message)
        self.exit_code = 128 + signum


class SignalExit(KeyboardInterrupt):
    """SIGTERM (or a second signal) where no state is left to save: unwinds like Ctrl-C, so
    `finally` blocks run, and the console ends with one line and exit status 128 + signal."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum
        self.exit_code = 128 + signum


def raise_on_sigterm() -> None:
    """Make SIGTERM unwind the stack as Ctrl-C does (the console script installs this first,
    so a SIGTERM while the modules load, or in a stage without a resumable loop, still ends
    with one line; `StopRequests` takes over inside the long loops)."""

    def handler(signum, frame) -> None:
        raise SignalExit(signum)

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, handler)


class StopRequests:
    """Context manager: SIGINT and SIGTERM set `signum` instead of killing the process."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, on_signal: str = "saving a checkpoint at the end of this iteration") -> None:
        self.on_signal = on_signal  # what the first signal makes the run do, for the message
        self.signum: int | None = None
        self._previous: dict[int, object] = {}

    def _handle(self, signum, frame) -> None:
        if self.signum is not None:  # the second one: stop now
            raise SignalExit(signum)
        self.signum = signum
        name = signal.Signals(signum).name
        print(
            f"\npipeline: {name}: {self.on_signal} (again to stop at once)",
            file=sys.stderr,
            flush=True,
        )

    def __enter__(self) -> StopRequests:
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous.clear()

    @property
    def name(self) -> str:
        return "" if self.signum is None else signal.Signals(self.signum).name


def resume_command(add: bool = True) -> str:
    """This process's `pipeline` command line, with `--resume` added (`add`) or as it was."""
    args = [a for a in sys.argv[1:] if a != "--resume"]
    return shlex.join(["pipeline", *args, *(["--resume"] if add else [])])
