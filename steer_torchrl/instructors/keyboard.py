"""The keyboard instructor: a person at the keyboard, in a live pygame-ce window.

Three sessions, as in the paper:

* ``mode="drive"`` (demonstrations): hold the left/right arrow keys to steer; the cruise
  control holds the speed.
* ``mode="label"`` (reward labels): watch a policy drive and hold **G** while the state is
  good and **B** while it is bad; samples with neither key held stay unlabelled.
* ``mode="safety"`` (safety labels, paper 5.1): drive with the arrows, alternating edge
  conditions and safe driving, and hold **B** while the state is unsafe; every other sample
  is labelled safe (+1), as the paper labels "all other states".

**P** pauses and resumes (nothing is recorded while paused); **Esc** or closing the window
ends the session, and what was recorded is kept. Below the game's screen a status panel
shows what is being recorded, the keys, the frame count and the elapsed time, and in the
labelling sessions the label held right now (green good / red bad). The panel is drawn on
the window only: what the session records is the game's screen, untouched.

The window is real wherever there is a display (:mod:`steer_torchrl.display` decides the SDL
driver). Keys are tracked from KEYDOWN/KEYUP events, so a test can also drive it headless by
posting events (``SDL_VIDEODRIVER=offscreen``).

Examples:
    >>> import pygame
    >>> from steer_torchrl.instructors.keyboard import KeyboardInstructor
    >>> from steer_torchrl.envs import make_env
    >>> env = make_env()
    >>> kb = KeyboardInstructor(mode="drive", realtime=False)
    >>> pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_LEFT))
    True
    >>> int(kb(env.reset())["action"].argmax())  # left
    1
    >>> kb.frames_done, kb.paused
    (1, False)
"""

from __future__ import annotations

import os
import time

import numpy as np
import torch
from tensordict import TensorDictBase

from steer_torchrl.display import use_video_driver
from steer_torchrl.game.dynamics import STEER_LEFT, STEER_NONE, STEER_RIGHT
from steer_torchrl.instructors.kinds import KEYBOARD

__all__ = ["GOOD_COLOUR", "BAD_COLOUR", "KeyboardInstructor", "MODES"]

#: What each mode records, as the window's panel names it.
MODES = {"drive": "demos", "label": "reward labels", "safety": "safety labels"}
_KEYS = {
    "drive": "Left/Right steer   P pause   Esc end",
    "label": "hold G good / B bad   P pause   Esc end",
    "safety": "Left/Right steer, hold B while unsafe   P pause   Esc end",
}
GOOD_COLOUR, BAD_COLOUR = (40, 200, 60), (220, 40, 40)
_PANEL_BG, _TEXT, _DIM = (24, 24, 28), (235, 235, 235), (150, 150, 150)
_REC, _PAUSE = (255, 90, 90), (240, 200, 40)
_LINE = 20  # panel line height [px]
_STEER_NAMES = {STEER_NONE: "none", STEER_LEFT: "LEFT", STEER_RIGHT: "RIGHT"}


class KeyboardInstructor:
    """A human instructor at the keyboard (see the module docstring for the keys).

    Args:
        mode: ``"drive"`` (demos), ``"label"`` (reward labels) or ``"safety"`` (safety labels).
        policy: in ``label`` mode, the policy being watched (``td -> td``); default a scripted
            driver on a wandering line (needs ``env``).
        env: the env, for the default watched policy.
        scale: the game's screen size in the window, as a multiple of the screen.
        realtime: pace the session at the decision rate (10 Hz); off for tests.
        frames: the session's budget in samples, shown as ``frame n / frames``.
        start: samples of this session recorded before (an earlier file of a session that
            is being continued): the panel counts from there.

    Attributes:
        frames_done: samples given so far (the recorder records each of them).
        paused: whether P paused the session.
        stopped: whether Esc (or closing the window) ended it.
    """

    name = KEYBOARD

    def __init__(
        self,
        mode: str = "drive",
        policy=None,
        env=None,
        scale: int = 2,
        realtime: bool = True,
        frames: int | None = None,
        start: int = 0,
    ):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {list(MODES)}, got {mode!r}")
        use_video_driver(window=True)
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        import pygame

        self.pg = pygame
        pygame.display.init()
        pygame.font.init()
        self.mode, self.scale, self.realtime, self.frames = mode, int(scale), realtime, frames
        self.start = int(start)
        self.policy = policy
        if mode == "label" and policy is None and env is not None:
            from steer_torchrl.instructors.scripted import ScriptedDriver

            self.policy = ScriptedDriver(env)
        self.held: set[int] = set()
        self.stopped = self.paused = False
        self.frames_done = 0
        self._active_s, self._since = 0.0, None  # session time, pauses excluded
        self._window = self._frame = None
        self._font = pygame.font.Font(None, 22)
        self._big = pygame.font.Font(None, 30)
        self._clock = pygame.time.Clock()

    @property
    def needs_observation(self) -> bool:
        """The watched policy reads the network input (a network does; a scripted driver not)."""
        p = self.policy
        return bool(getattr(p, "needs_observation", False)) or "observation" in getattr(
            p, "in_keys", ()
        )

    @property
    def elapsed(self) -> float:
        """Seconds of session so far, paused time excluded."""
        running = 0.0 if self._since is None else time.perf_counter() - self._since
        return self._active_s + running

    def _pump(self) -> None:
        pg = self.pg
        for event in pg.event.get():
            if event.type == pg.QUIT or (event.type == pg.KEYDOWN and event.key == pg.K_ESCAPE):
                self.stopped = True
            elif event.type == pg.KEYDOWN and event.key == pg.K_p:
                self._set_paused(not self.paused)
            elif event.type == pg.KEYDOWN:
                self.held.add(event.key)
            elif event.type == pg.KEYUP:
                self.held.discard(event.key)

    def _set_paused(self, paused: bool) -> None:
        if paused and self._since is not None:
            self._active_s += time.perf_counter() - self._since
            self._since = None
        elif not paused and self._since is None and self.frames_done:
            self._since = time.perf_counter()
        self.paused = paused

    def _show(self) -> None:
        """Draw the game's screen, scaled, and the status panel below it."""
        pg = self.pg
        h, w = self._frame.shape[:2]
        if self._window is None:
            size = (w * self.scale, h * self.scale + 3 * _LINE + 8)
            self._window = pg.display.set_mode(size)
            pg.display.set_caption(
                f"steer-torchrl: recording {MODES[self.mode]} ({_KEYS[self.mode]})"
            )
        surf = pg.image.frombuffer(self._frame.tobytes(), (w, h), "RGB")
        game_h = h * self.scale
        if self.scale == 1:
            self._window.blit(surf, (0, 0))
        else:
            self._window.blit(pg.transform.scale(surf, (w * self.scale, game_h)), (0, 0))
        self._draw_panel(game_h)
        pg.display.flip()

    def _draw_panel(self, top: int) -> None:
        pg, win = self.pg, self._window
        width = win.get_width()
        win.fill(_PANEL_BG, pg.Rect(0, top, width, win.get_height() - top))
        x, y = 8, top + 4
        if self.paused:
            status, colour = "PAUSED (P resumes)", _PAUSE
        else:
            status, colour = "REC", _REC
        left = self._font.render(f"{status}  {MODES[self.mode]}", True, colour)
        win.blit(left, (x, y))
        budget = f" / {self.frames}" if self.frames else ""
        secs = self.elapsed
        clock = (
            f"frame {self.start + self.frames_done}{budget}   {int(secs // 60)}:{secs % 60:04.1f}"
        )
        right = self._font.render(clock, True, _TEXT)
        win.blit(right, (max(x + left.get_width() + 12, width - right.get_width() - 8), y))
        win.blit(self._font.render(_KEYS[self.mode], True, _DIM), (x, y + _LINE))
        y += 2 * _LINE
        if self.mode in ("drive", "safety"):
            steer = self._font.render(f"steer: {_STEER_NAMES[self.steer_key()]}", True, _TEXT)
            win.blit(steer, (x, y))
            x += 120
        if self.mode != "drive":
            label = self.label()
            if label is None:
                text, fill = "no label (hold G or B)", None
            elif self.mode == "safety":
                text, fill = ("SAFE", GOOD_COLOUR) if label > 0 else ("B  UNSAFE", BAD_COLOUR)
            else:
                text, fill = ("G  GOOD", GOOD_COLOUR) if label > 0 else ("B  BAD", BAD_COLOUR)
            rendered = self._big.render(text, True, (255, 255, 255) if fill else _DIM)
            box = pg.Rect(x - 4, y - 2, rendered.get_width() + 12, _LINE + 2)
            if fill is not None:
                win.fill(fill, box)
            win.blit(rendered, (x + 2, y))

    def steer_key(self) -> int:
        left, right = self.pg.K_LEFT in self.held, self.pg.K_RIGHT in self.held
        if left == right:
            return STEER_NONE
        return STEER_LEFT if left else STEER_RIGHT

    def label(self) -> int | None:
        """The label held right now: +1, -1, or None (label mode with neither G nor B)."""
        good, bad = self.pg.K_g in self.held, self.pg.K_b in self.held
        if self.mode == "safety":
            return -1 if bad else 1
        if good == bad:
            return None
        return 1 if good else -1

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._frame = np.ascontiguousarray(tensordict.get("pixels").cpu().numpy())
        self._pump()
        self._show()
        while self.paused and not self.stopped:  # hold this state until P again
            self._clock.tick(30)
            self._pump()
            self._show()
        if self.mode == "label":
            if self.policy is None:
                raise ValueError("label mode needs the policy to watch (policy=) or env=")
            tensordict = self.policy(tensordict)
        else:
            tensordict.set("action", torch.nn.functional.one_hot(torch.tensor(self.steer_key()), 3))
        label = self.label()
        if label is not None and self.mode != "drive":
            tensordict.set("label", torch.tensor(label))
        if not self.stopped:
            self.frames_done += 1
            if self._since is None:
                self._since = time.perf_counter()
        if self.realtime:
            self._clock.tick(10)
        return tensordict

    def close(self) -> None:
        self.pg.display.quit()
