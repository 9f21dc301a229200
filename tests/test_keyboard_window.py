"""The keyboard instructor in a real window: Xvfb, the real CLI, real key events from xdotool.

Each test starts its own X server (``Xvfb -displayfd``, so parallel runs never share one),
runs ``steer-torchrl record ... --instructor keyboard`` with ``DISPLAY`` set and
``SDL_VIDEODRIVER`` unset, presses keys through XTEST (``xdotool keydown/keyup``), ends the
session with Esc, and checks the MCAP file against what was pressed and when: every sample's
publish time is the wall clock when it was recorded, so each sample is compared with the keys
held at that moment, with a few frames of slack after each key event. A screenshot of the X
screen (``xwd -root``) is saved as PNG beside the recording and checked for the window's
status panel.

The tools come from Debian's packages ``xvfb xdotool x11-apps``; ``.ci/run`` installs them
and sets ``STEER_TORCHRL_REQUIRE_X=1``, so in CI a missing tool fails these tests instead of
skipping them.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from steer_torchrl.data import read_recordings
from steer_torchrl.instructors.keyboard import BAD_COLOUR, GOOD_COLOUR

TOOLS = ("Xvfb", "xdotool", "xwd")
SLACK_NS = 400_000_000  # after a key event, 4 frames may still show the previous state
GRASS = (56, 128, 40)  # the game's ground colour (steer_torchrl.game.screen.GRASS)


@pytest.fixture
def display():
    """A fresh Xvfb server; its DISPLAY string."""
    missing = [t for t in TOOLS if shutil.which(t) is None]
    if missing:
        msg = f"{missing} not found: apt-get install -y xvfb xdotool x11-apps"
        if os.environ.get("STEER_TORCHRL_REQUIRE_X"):
            pytest.fail(f"the X window tests cannot run in CI: {msg}", pytrace=False)
        pytest.skip(msg)
    read, write = os.pipe()
    # -noreset: without it Xvfb resets when its last client leaves (a session's window closing
    # between a recipe's three windows), and an xdotool call in that moment finds no display
    server = subprocess.Popen(
        [
            "Xvfb",
            "-displayfd",
            str(write),
            "-screen",
            "0",
            "1024x768x24",
            "-nolisten",
            "tcp",
            "-noreset",
        ],
        pass_fds=(write,),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    os.close(write)
    with os.fdopen(read) as f:
        number = f.readline().strip()  # written once the server accepts clients
    if not number:
        server.kill()
        pytest.fail(f"Xvfb did not start: {server.communicate()[1].decode()[-500:]}")
    yield f":{number}"
    server.terminate()
    server.wait(10)


class Session:
    """``steer-torchrl record KIND --instructor keyboard`` on ``display``, and its keys."""

    def __init__(self, display: str, kind: str, out: Path, frames: int = 600, args=None):
        self.display, self.out = display, out
        self.env = {
            k: v for k, v in os.environ.items() if k not in ("SDL_VIDEODRIVER", "WAYLAND_DISPLAY")
        }
        self.env["DISPLAY"] = display
        cli = Path(sys.executable).with_name("steer-torchrl")
        cmd = [str(cli)] if cli.exists() else [sys.executable, "-m", "steer_torchrl.cli"]
        if args is None:  # a recording session; else the CLI's other arguments (a recipe run)
            args = ["record", kind, "--instructor", "keyboard", "--quiet", "--frames",
                    str(frames), "--out", str(out)]  # fmt: skip
        self.proc = subprocess.Popen(
            [*cmd, *args],
            env=self.env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.events: list[tuple[int, int, str, bool]] = []  # (t before, t after, key, down)

    def x(self, *args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["xdotool", *args], env=self.env, capture_output=True, text=True,
                              timeout=10)  # fmt: skip

    def window(self) -> bool:
        """Whether our window is up; a new one gets the keyboard focus and the pointer (a bare
        Xvfb has no window manager to give it either)."""
        # xdotool 3.2016 cannot match SDL's UTF-8 titles; on a bare Xvfb the only window with
        # a WM_CLASS is ours.
        ids = self.x("search", "--class", ".").stdout.split()
        if ids and ids[-1] != getattr(self, "_focused", None):
            self.x("windowfocus", ids[-1])
            self.x("mousemove", "--window", ids[-1], "20", "20")
            self._focused = ids[-1]
        return bool(ids)

    def wait_for_window(self, timeout: float = 180.0) -> None:
        # Generous: the recorder imports torch and TorchRL first, slow on a loaded 2-core box.
        deadline = time.time() + timeout
        while time.time() < deadline:
            if self.proc.poll() is not None:
                pytest.fail(
                    f"the recorder exited before its window opened:\n{self.proc.stderr.read()}"
                )
            if self.window():
                return
            time.sleep(0.2)
        pytest.fail(f"no window appeared on the X server within {timeout:g} s")

    def key(self, name: str, down: bool) -> None:
        t0 = time.time_ns()
        res = self.x("keydown" if down else "keyup", name)
        assert res.returncode == 0, res.stderr
        self.events.append((t0, time.time_ns(), name, down))

    def hold(self, name: str, seconds: float) -> None:
        self.key(name, True)
        time.sleep(seconds)
        self.key(name, False)

    def screenshot(self, png: Path) -> np.ndarray:
        """The X screen as RGB (``xwd -root``), also written to ``png``."""
        raw = subprocess.run(["xwd", "-root", "-silent", "-display", self.display],
                             capture_output=True, check=True, timeout=20).stdout  # fmt: skip
        rgb = read_xwd(raw)
        cv2.imwrite(str(png), rgb[..., ::-1])
        return rgb

    def finish(self) -> str:
        """Esc, then the recorder's stdout; it must exit 0 having kept the file."""
        self.key("Escape", True)
        self.key("Escape", False)
        try:
            out, err = self.proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.send_signal(signal.SIGKILL)
            out, err = self.proc.communicate()
            pytest.fail(f"Esc did not end the session:\n{err[-2000:]}")
        assert self.proc.returncode == 0, err[-2000:]
        return out

    def held_at(self, t: int) -> set[str] | None:
        """Keys held at wall time ``t`` [ns]; None within the slack after a key event."""
        held: set[str] = set()
        for before, after, name, down in self.events:
            if before <= t <= after + SLACK_NS:
                return None
            if after < t:
                (held.add if down else held.discard)(name)
        return held

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate()


def read_xwd(raw: bytes) -> np.ndarray:
    """An XWD dump (``xwd``'s format: a big-endian header, then ZPixmap rows) as RGB uint8."""
    h = np.frombuffer(raw[:100], ">u4").astype(np.int64)
    header_size, depth, width, height, byte_order = h[0], h[3], h[4], h[5], h[7]
    bpp, bpl, masks, ncolors = h[11], h[12], h[14:17], h[19]
    assert depth == 24 and bpp in (24, 32), (depth, bpp)
    start = header_size + 12 * ncolors
    rows = np.frombuffer(raw[start : start + bpl * height], np.uint8).reshape(height, bpl)
    b = rows[:, : bpp // 8 * width].reshape(height, width, bpp // 8).astype(np.uint32)
    order = range(bpp // 8) if byte_order == 0 else reversed(range(bpp // 8))  # LSB first: 0
    px = sum(b[..., k] << (8 * n) for n, k in enumerate(order))
    shifts = [int(m).bit_length() - 8 for m in masks]
    return np.stack([(px >> s) & 0xFF for s in shifts], -1).astype(np.uint8)


def _sample_times(path: Path) -> list[int]:
    """Each sample's publish time [ns] (the recorder's wall clock), by sample index."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        msgs = [
            (m.sequence, m.publish_time)
            for _, _, m in make_reader(f).iter_messages(topics=["/keys"])
        ]
    return [t for _, t in sorted(msgs)]


def _compare(s: Session, got: list, want) -> dict:
    """Each sample against ``want(held keys)`` at its time; how many of each value agreed."""
    times = _sample_times(s.out)
    assert len(times) == len(got) >= 30
    checked, wrong = {}, []
    for i, (t, value) in enumerate(zip(times, got)):
        held = s.held_at(t)
        if held is None or "p" in held:
            continue
        expected = want(held)
        checked[expected] = checked.get(expected, 0) + 1
        if value != expected:
            wrong.append((i, sorted(held), value))
    assert wrong == [], wrong
    return checked


def _count(img: np.ndarray, colour) -> int:
    return int((img == np.array(colour, np.uint8)).all(-1).sum())


def test_demos_window_records_the_arrow_keys_pressed_and_pauses(display, tmp_path):
    s = Session(display, "demos", tmp_path / "demos.mcap")
    try:
        s.wait_for_window()
        time.sleep(0.5)
        s.key("Left", True)
        time.sleep(0.8)
        shot = s.screenshot(tmp_path / "demos_window.png")
        time.sleep(0.7)
        s.key("Left", False)
        s.hold("Right", 1.5)
        time.sleep(0.5)
        s.key("p", True)  # pause: nothing is recorded until P again
        s.key("p", False)
        time.sleep(1.2)
        s.key("p", True)
        s.key("p", False)
        time.sleep(0.5)
        out = s.finish()
    finally:
        s.kill()
    assert "instructor: keyboard" in out
    steer = read_recordings(s.out)["action"].float().argmax(-1).tolist()
    checked = _compare(
        s, steer, lambda held: 1 if held == {"Left"} else 2 if held == {"Right"} else 0
    )
    assert checked.get(1, 0) >= 8 and checked.get(2, 0) >= 8 and checked.get(0, 0) >= 5, checked
    times = _sample_times(s.out)
    # The pause: no sample between the two P presses (after the first one's slack).
    p_down = [e for e in s.events if e[2] == "p" and e[3]]
    paused = (p_down[0][1] + SLACK_NS, p_down[1][0])
    assert paused[1] - paused[0] > 500_000_000
    assert [t for t in times if paused[0] < t < paused[1]] == []
    # The screenshot: the game's screen and the status panel below it, on the X server itself.
    assert _count(shot, GRASS) > 50_000, "no game screen in the X screenshot"
    assert _count(shot, (24, 24, 28)) > 10_000, "no status panel in the X screenshot"


def test_label_window_records_the_g_and_b_labels_held(display, tmp_path):
    s = Session(display, "reward-labels", tmp_path / "labels.mcap")
    try:
        s.wait_for_window()
        time.sleep(0.5)
        s.key("g", True)
        time.sleep(0.8)
        good = s.screenshot(tmp_path / "label_window_good.png")
        time.sleep(0.7)
        s.key("g", False)
        time.sleep(0.5)
        s.key("b", True)
        time.sleep(0.8)
        bad = s.screenshot(tmp_path / "label_window_bad.png")
        time.sleep(0.7)
        s.key("b", False)
        time.sleep(0.5)
        out = s.finish()
    finally:
        s.kill()
    assert "instructor: keyboard" in out
    td = read_recordings(s.out)
    label = [int(v) if h else None for v, h in zip(td["label"].tolist(), td["has_label"].tolist())]
    checked = _compare(
        s, label, lambda held: {"g": 1, "b": -1}.get(min(held)) if len(held) == 1 else None
    )
    assert checked.get(1, 0) >= 8 and checked.get(-1, 0) >= 8 and checked.get(None, 0) >= 5, checked
    # The scripted driver drove while the person labelled: the car stayed on the road.
    assert bool(td["truth", "on_road"].all())
    # The window showed the label being held, in its colour.
    assert _count(good, GOOD_COLOUR) > 300 and _count(good, BAD_COLOUR) < 50
    assert _count(bad, BAD_COLOUR) > 300 and _count(bad, GOOD_COLOUR) < 50
    print(json.dumps({"screenshots": [str(p) for p in sorted(tmp_path.glob("*.png"))]}))


def test_safety_window_drives_and_labels_in_one_session(display, tmp_path):
    s = Session(display, "safety", tmp_path / "safety.mcap")
    try:
        s.wait_for_window()
        time.sleep(0.5)
        s.key("Left", True)  # toward the edge, still safe ...
        time.sleep(1.5)
        s.key("b", True)  # ... now unsafe: B held while steering on
        time.sleep(1.5)
        s.key("b", False)
        s.key("Left", False)
        s.hold("Right", 1.0)  # back, safe
        time.sleep(0.5)
        s.finish()
    finally:
        s.kill()
    td = read_recordings(s.out)
    assert bool(td["has_label"].all())  # the paper labels every state: unsafe, or else safe
    steer = td["action"].float().argmax(-1).tolist()
    checked = _compare(s, steer, lambda held: 1 if "Left" in held else 2 if "Right" in held else 0)
    assert checked.get(1, 0) >= 20 and checked.get(2, 0) >= 5, checked
    checked = _compare(
        s, [int(v) for v in td["label"].tolist()], lambda held: -1 if "b" in held else 1
    )
    assert checked.get(-1, 0) >= 8 and checked.get(1, 0) >= 15, checked


RECIPE = [
    "stages=[record_demos,imitation,record_reward,reward_induction,record_safety,safety]",
    "instructor=keyboard",
    "record.demos_frames=60",
    "record.reward_frames=100",  # 10 blocks of 10: labelled ones on both sides of the split
    "record.safety_frames=60",
    "stage.imitation.epochs=1",
    "stage.reward.epochs=1",
    "stage.safety.epochs=1",
    "stage.imitation.block_len=20",
    "stage.reward.block_len=10",
    "stage.safety.block_len=20",
    "report=false",
]


def test_a_recipe_trains_p_r_and_s_on_a_persons_sessions(display, tmp_path):
    """``run quickstart instructor=keyboard``: three windows in the paper's order; Esc in the
    first keeps its file and fails the run; the rerun records only the remainder, then trains."""
    run = tmp_path / "run"
    args = ["run", "quickstart", f"run_dir={run}", "--quiet", *RECIPE]
    first = Session(display, "", run, args=args)
    try:
        first.wait_for_window()
        time.sleep(0.5)
        first.hold("Left", 1.0)
        first.hold("Right", 1.0)
        first.key("Escape", True)
        first.key("Escape", False)
        _, err = first.proc.communicate(timeout=120)
    finally:
        first.kill()
    assert first.proc.returncode != 0
    assert "record_demos: the session on county ended at" in err and "Traceback" not in err, err
    demos = run / "record_demos"
    kept = read_recordings(demos / "demos.mcap")["action"].float().argmax(-1).tolist()
    assert 10 <= len(kept) < 60 and {1, 2} <= set(kept)  # what was pressed before Esc is kept
    assert json.loads((demos / "stage.json").read_text())["status"] == "running"

    second = Session(display, "", run, args=args)
    keys = [("Left", "g"), ("Right", "b"), ()]  # drive, label good/bad, unsafe (B), all at once
    try:
        k = 0
        deadline = time.time() + 600
        while second.proc.poll() is None and time.time() < deadline:
            if second.window():
                for name in keys[k % 3]:
                    second.key(name, True)
                time.sleep(0.6)
                for name in keys[k % 3]:
                    second.key(name, False)
                k += 1
            else:
                time.sleep(0.2)
        out, err = second.proc.communicate(timeout=60)
    finally:
        second.kill()
    assert second.proc.returncode == 0, err[-2000:]
    # Only the remainder was recorded, into a second file of the same stage.
    part = read_recordings(demos / "demos-part2.mcap")
    assert len(kept) + part.batch_size[0] == 60
    for stage, budget in (("record_demos", 60), ("record_reward", 100), ("record_safety", 60)):
        info = json.loads((run / stage / "stage.json").read_text())
        assert info["status"] == "done" and info["metrics"]["samples"] == budget, info
    labels = read_recordings(run / "record_reward" / "reward-labels.mcap")
    given = labels["label"][labels["has_label"]].tolist()
    assert 1 in given and -1 in given  # the person's G and B, while P drove
    safety = read_recordings(run / "record_safety" / "safety.mcap")
    assert bool(safety["has_label"].all()) and -1 in safety["label"].tolist()
    for artifact in ("imitation/policy.pt", "reward_induction/reward.pt", "safety/safety.pt"):
        assert (run / artifact).exists(), artifact
    from steer_torchrl.data import summarize

    for mcap in run.glob("record_*/*.mcap"):
        assert summarize(mcap)["instructor"] == "keyboard", mcap
