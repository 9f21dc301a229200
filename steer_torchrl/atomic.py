"""Atomic file writes: write a temp file beside the target, then ``os.replace`` it into place.

A reader (or a rerun after a crash or a kill) finds either the old file or the whole new one,
never half a file. The temp file is ``.<name>.tmp<pid>`` in the target's folder (the same file
system, so the rename is atomic); it is removed if the write fails, and only a kill leaves one
behind. The folder must exist.

Examples:
    >>> import tempfile
    >>> from pathlib import Path
    >>> d = Path(tempfile.mkdtemp())
    >>> atomic_write(d / "a.txt", "hello").read_text()
    'hello'
    >>> with atomic_open(d / "b.csv", "w", newline="") as f:
    ...     _ = f.write("x,y\\n")
    >>> write_json(d / "c.json", {"n": 1})
    PosixPath('...c.json')
    >>> sorted(p.name for p in d.iterdir())  # no temp file left
    ['a.txt', 'b.csv', 'c.json']
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

__all__ = ["atomic_open", "atomic_path", "atomic_write", "write_json"]


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """A temp path beside ``path`` to write to (by name: ``torch.save``, ``savefig``, ...).

    When the block ends, the temp file replaces ``path``; when it raises, the temp file is
    removed and ``path`` is left as it was.

    Examples:
        >>> import shutil, tempfile
        >>> from pathlib import Path
        >>> d = Path(tempfile.mkdtemp())
        >>> with atomic_path(d / "copy.txt") as tmp:
        ...     _ = shutil.copyfile(__file__, tmp)
        >>> tmp.exists(), (d / "copy.txt").exists()
        (False, True)
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w", **kwargs: Any) -> Iterator[IO]:
    """``open(path, mode, **kwargs)`` for writing, atomically (see :func:`atomic_path`).

    ``mode`` is a write mode (``"w"``, ``"wb"``, ...); the file is closed before it replaces
    ``path``.
    """
    if "w" not in mode or set(mode) & set("rax"):
        raise ValueError(f"atomic_open writes a new file: mode 'w' or 'wb', not {mode!r}")
    with atomic_path(path) as tmp, open(tmp, mode, **kwargs) as f:
        yield f


def atomic_write(path: str | os.PathLike, data: bytes | str, encoding: str = "utf-8") -> Path:
    """Write ``data`` (bytes, or text in ``encoding``) to ``path`` atomically; returns the path."""
    if isinstance(data, str):
        with atomic_open(path, "w", encoding=encoding) as f:
            f.write(data)
    else:
        with atomic_open(path, "wb") as f:
            f.write(data)
    return Path(path)


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """``obj`` as JSON (indent 1; what JSON has no type for, as ``str``), written atomically."""
    return atomic_write(path, json.dumps(obj, indent=1, default=str))
