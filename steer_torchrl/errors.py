"""The one error type for mistakes a user can fix: a bad name, a missing file, no display.

The CLI prints a :class:`UserError`'s message as one line and exits with 2; anything else is
a bug in steer-torchrl, reported as such (exit 1, ``--debug`` for the traceback). The
project's own user-facing errors derive from it (``RecipeError``, ``RecordingError``,
``ArtifactError``), each also keeping the builtin type callers may already catch.

Examples:
    >>> from steer_torchrl.errors import UserError
    >>> from steer_torchrl.checkpoint import ArtifactError
    >>> issubclass(ArtifactError, UserError) and issubclass(ArtifactError, FileNotFoundError)
    True
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

__all__ = ["RunStopped", "Terminated", "UserError", "sigterm_as_interrupt"]


class UserError(Exception):
    """An error the user can fix; its message is one line saying what is wrong and what to do."""


class RunStopped(Exception):
    """A run stopped before its end, not by the user's input: a collector worker died, or
    the run was interrupted (Ctrl-C, SIGTERM). Its message is one line: what happened,
    where the checkpoint is and how to resume. ``exit_code``: what the CLI exits with
    (1 for a fault, 128 + the signal's number for a signal)."""

    def __init__(self, message: str, exit_code: int = 1) -> None:
        super().__init__(message, exit_code)
        self.exit_code = exit_code

    def __str__(self) -> str:
        return str(self.args[0])


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread as Ctrl-C's ``KeyboardInterrupt`` is, so that the
    same clean-up runs (the CLI's ``run`` installs the handler that raises it)."""


def _raise_terminated(signum, frame) -> None:
    raise Terminated()


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`Terminated` in the main thread, so that a
    run unwinds as on Ctrl-C (its workers shut down, it says where its checkpoint is); the
    previous handler comes back after. Outside the main thread it changes nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
