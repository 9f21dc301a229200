"""The keyboard instructor: a person at the keyboard, in a live pygame-ce window.

Two ways to teach, as in the paper:

* ``mode="drive"`` (demonstrations): hold the left/right arrow keys to steer; the cruise
  control holds the speed.
* ``mode="label"`` (reward or safety labels): watch a policy drive and hold **G** while the
  state is good (or safe) and **B** while it is bad (unsafe); samples with neither key held
  stay unlabelled.

**Esc** or closing the window ends the session; what was recorded is kept. Keys are tracked
from KEYDOWN/KEYUP events, so a test can drive it headless by posting events
(``SDL_VIDEODRIVER=offscreen``).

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
"""

from __future__ import annotations

import os

import numpy as np
import torch
from tensordict import TensorDictBase

from steer_torchrl.game.dynamics import STEER_LEFT, STEER_NONE, STEER_RIGHT

__all__ = ["KeyboardInstructor"]


class KeyboardInstructor:
    """A human instructor at the keyboard (see the module docstring for the keys).

    Args:
        mode: ``"drive"`` or ``"label"``.
        policy: in ``label`` mode, the policy being watched (``td -> td``); default a scripted
            driver on a wandering line (needs ``env``).
        env: the env, for the default watched policy.
        scale: window size as a multiple of the screen.
        realtime: pace the session at the decision rate (10 Hz); off for tests.
    """

    name = "keyboard"

    def __init__(
        self, mode: str = "drive", policy=None, env=None, scale: int = 2, realtime: bool = True
    ):
        if mode not in ("drive", "label"):
            raise ValueError(f"mode must be 'drive' or 'label', got {mode!r}")
        os.environ.setdefault(
            "SDL_VIDEODRIVER", "offscreen" if not os.environ.get("DISPLAY") else ""
        )
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        import pygame

        self.pg = pygame
        pygame.display.init()
        self.mode, self.scale, self.realtime = mode, int(scale), realtime
        self.policy = policy
        if mode == "label" and policy is None and env is not None:
            from steer_torchrl.instructors.scripted import ScriptedDriver

            self.policy = ScriptedDriver(env)
        self.held: set[int] = set()
        self.stopped = False
        self._window = None
        self._clock = pygame.time.Clock()

    def _pump(self) -> None:
        pg = self.pg
        for event in pg.event.get():
            if event.type == pg.QUIT or (event.type == pg.KEYDOWN and event.key == pg.K_ESCAPE):
                self.stopped = True
            elif event.type == pg.KEYDOWN:
                self.held.add(event.key)
            elif event.type == pg.KEYUP:
                self.held.discard(event.key)

    def _show(self, pixels: torch.Tensor) -> None:
        pg = self.pg
        frame = np.ascontiguousarray(pixels.cpu().numpy())
        h, w = frame.shape[:2]
        if self._window is None:
            self._window = pg.display.set_mode((w * self.scale, h * self.scale))
            caption = (
                "steer-torchrl: arrows steer, Esc ends"
                if self.mode == "drive"
                else ("steer-torchrl: hold G good / B bad, Esc ends")
            )
            pg.display.set_caption(caption)
        surf = pg.image.frombuffer(frame.tobytes(), (w, h), "RGB")
        self._window.blit(pg.transform.scale(surf, self._window.get_size()), (0, 0))
        pg.display.flip()

    def steer_key(self) -> int:
        left, right = self.pg.K_LEFT in self.held, self.pg.K_RIGHT in self.held
        if left == right:
            return STEER_NONE
        return STEER_LEFT if left else STEER_RIGHT

    def label(self) -> int | None:
        good, bad = self.pg.K_g in self.held, self.pg.K_b in self.held
        if good == bad:
            return None
        return 1 if good else -1

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._pump()
        self._show(tensordict.get("pixels"))
        if self.mode == "drive":
            tensordict.set("action", torch.nn.functional.one_hot(torch.tensor(self.steer_key()), 3))
        else:
            if self.policy is None:
                raise ValueError("label mode needs the policy to watch (policy=) or env=")
            tensordict = self.policy(tensordict)
            label = self.label()
            if label is not None:
                tensordict.set("label", torch.tensor(label))
        if self.realtime:
            self._clock.tick(10)
        return tensordict

    def close(self) -> None:
        self.pg.display.quit()
