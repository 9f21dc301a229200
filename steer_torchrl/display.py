"""Which SDL video driver a process uses: a real window for a person, offscreen otherwise.

Only the keyboard instructor draws with pygame (the game renders with OpenCV), so this is
decided where it opens its window and by every entry point that may: one rule, here.

* An explicit ``SDL_VIDEODRIVER`` in the environment is respected (the headless tests set
  ``offscreen`` and drive the window with posted events).
* A window for a person, with a display (``DISPLAY`` or ``WAYLAND_DISPLAY``): SDL picks
  its own driver (x11 or wayland), so the window is real.
* A window for a person without a display: :class:`NoDisplayError` (nothing to steer with).
* No window needed: ``offscreen`` (pygame-ce's ``dummy`` driver renders black frames).

Examples:
    >>> from steer_torchrl.display import choose_video_driver
    >>> choose_video_driver(window=True, environ={"DISPLAY": ":0"}) is None  # SDL's choice
    True
    >>> choose_video_driver(window=False, environ={"DISPLAY": ":0"})
    'offscreen'
    >>> choose_video_driver(window=True, environ={"SDL_VIDEODRIVER": "offscreen"})
    'offscreen'
"""

from __future__ import annotations

import os
from collections.abc import Mapping, MutableMapping

from steer_torchrl.errors import UserError

__all__ = ["NoDisplayError", "choose_video_driver", "has_display", "use_video_driver"]


class NoDisplayError(UserError):
    """A person's window was asked for where there is no display."""


def has_display(environ: Mapping[str, str] = os.environ) -> bool:
    """Whether an X11 or Wayland display is there to open windows on."""
    return bool(environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY"))


def choose_video_driver(window: bool, environ: Mapping[str, str] = os.environ) -> str | None:
    """The ``SDL_VIDEODRIVER`` to use; ``None`` lets SDL pick the display's own driver.

    Args:
        window: a person will look at the window and type into it (the keyboard instructor).
        environ: the environment to decide from.

    Raises:
        NoDisplayError: ``window`` without a display and without an explicit driver.
    """
    explicit = environ.get("SDL_VIDEODRIVER")
    if explicit:
        return explicit
    if not window:
        return "offscreen"
    if has_display(environ):
        return None
    raise NoDisplayError(
        "the keyboard instructor needs a display to open its window, and there is none "
        "(DISPLAY and WAYLAND_DISPLAY are unset); run it on a desktop, over `ssh -X`, or under "
        "`xvfb-run`, or record with --instructor scripted"
    )


def use_video_driver(
    window: bool = False, environ: MutableMapping[str, str] | None = None
) -> str | None:
    """Apply :func:`choose_video_driver` to the environment (before pygame opens a display).

    Returns:
        The driver set, or ``None`` where SDL picks the display's driver.
    """
    environ = os.environ if environ is None else environ
    driver = choose_video_driver(window, environ)
    if driver is None:
        environ.pop("SDL_VIDEODRIVER", None)  # an empty value is no choice either
    else:
        environ["SDL_VIDEODRIVER"] = driver
    return driver
