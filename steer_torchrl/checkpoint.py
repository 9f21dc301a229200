"""Checkpoints: atomic writes, ``weights_only`` reads, one-line errors for missing artifacts."""

from __future__ import annotations

import pickle
import re
from pathlib import Path
from typing import Any

import torch

from steer_torchrl.atomic import atomic_path
from steer_torchrl.errors import UserError

__all__ = ["ArtifactError", "load_artifact", "save_atomic"]


class ArtifactError(UserError, FileNotFoundError):
    """A stage's input artifact is missing or unreadable; the message says which and what to do."""


def save_atomic(obj: Any, path: str | Path) -> Path:
    """``torch.save`` to a temp file beside ``path``, then rename: a crash never leaves half a file.

    The folder is made if missing; see :func:`steer_torchrl.atomic.atomic_path`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)
    return path


def load_artifact(path: str | Path, what: str = "artifact", hint: str = "") -> dict:
    """Load a checkpoint written by :func:`save_atomic` with ``weights_only=True``."""
    path = Path(path)
    if not path.exists():
        raise ArtifactError(
            f"{path}: {what} not found; {hint or 'run the stage that makes it first'}"
        )
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # a truncated, foreign or tampered file
        blocked = re.search(r"GLOBAL ([\w.]+)", str(err))  # weights_only refused a callable
        if isinstance(err, pickle.UnpicklingError) and blocked:
            raise ArtifactError(
                f"{path}: refused to load {what}: it holds Python objects ({blocked[1]}), not "
                "only tensors and numbers, and loading them could run code (torch.load "
                "weights_only=True); delete it and re-run its stage"
            ) from None
        raise ArtifactError(
            f"{path}: cannot read {what} ({type(err).__name__}); re-run its stage"
        ) from None
