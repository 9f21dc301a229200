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

__all__ = ["UserError"]


class UserError(Exception):
    """An error the user can fix; its message is one line saying what is wrong and what to do."""
