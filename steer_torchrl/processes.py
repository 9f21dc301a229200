"""Child processes that do not outlive their parent.

Only the standard library: the recording's writer process imports this module without
``steer_torchrl``'s packages (see :mod:`steer_torchrl.data.recording.writer_process`).
"""

from __future__ import annotations

import os
import signal
import sys

__all__ = ["die_with_parent"]


def die_with_parent(ppid: int | None = None, exit_code: int = 1) -> bool:
    """Ask Linux to SIGKILL this process when its parent dies (``PR_SET_PDEATHSIG``).

    Then a child never goes on working (writing a file, training into a checkpoint) after the
    process that started it was killed, even by SIGKILL. If the parent died before the request
    took effect, the process exits at once with ``exit_code``: its parent is no longer ``ppid``
    (the parent's pid, as the parent passed it), or with ``ppid=None`` it has been re-parented
    to init (pid 1). Call it first thing in the child (a pool's ``initializer`` can be this
    function itself).

    Returns:
        Whether Linux took the request: False on other systems, or where ``prctl`` is not
        reachable, where the caller has to notice its parent's death another way.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(1, signal.SIGKILL, 0, 0, 0) != 0:  # 1: PR_SET_PDEATHSIG
            return False
    except (OSError, AttributeError):
        return False
    parent = os.getppid()
    if (parent == 1) if ppid is None else (parent != ppid):  # it died before the prctl
        os._exit(exit_code)
    return True
