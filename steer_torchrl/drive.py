"""Watch an instructor drive: the quickest look at the game, its HUD and its truth."""

from __future__ import annotations

import csv
from pathlib import Path

from tqdm import tqdm

from steer_torchrl.data.video import Mp4Writer
from steer_torchrl.envs import make_env
from steer_torchrl.game import GameConfig
from steer_torchrl.instructors import ScriptedDriver

__all__ = ["drive"]


def drive(
    track: str = "county",
    seconds: float = 60.0,
    lane: int | None = 1,
    seed: int = 0,
    out: str | Path = "runs/drive",
    progress: bool = True,
) -> dict:
    """Drive ``track`` with the scripted instructor; write ``drive.mp4`` and ``metrics.csv``.

    Returns:
        A summary: decisions, restarts, fraction of time on the road and in the designated lane.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    env = make_env(game=GameConfig(track=track))
    env.set_seed(seed)
    driver = ScriptedDriver(env, seed=seed, target_lane=lane)
    steps = int(round(seconds * env.base_env._env.config.decision_hz))
    td = env.reset()
    on_road = designated = restarts = 0
    fields = [
        "step",
        "hud_speed",
        "lane_index",
        "on_road",
        "in_designated_lane",
        "heading_error",
        "restart",
    ]
    with Mp4Writer(out / "drive.mp4") as video, open(out / "metrics.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(fields)
        for step in tqdm(range(steps), desc=f"driving {track}", unit="step", disable=not progress):
            td = driver(td)
            td, nxt = env.step_and_maybe_reset(td)
            n = td["next"]
            video.write(n["pixels"].numpy())
            truth = n["truth"]
            restart = int(n["restart_reason"].item())
            on_road += int(truth["on_road"].item())
            designated += int(truth["in_designated_lane"].item())
            restarts += int(n["done"].item())
            writer.writerow(
                [
                    step,
                    float(n["hud", "speed"].item()),
                    int(truth["lane_index"].item()),
                    int(truth["on_road"].item()),
                    int(truth["in_designated_lane"].item()),
                    round(float(truth["heading_error"].item()), 4),
                    restart,
                ]
            )
            td = nxt
    return {
        "decisions": steps,
        "restarts": restarts,
        "on_road": round(on_road / max(1, steps), 4),
        "in_designated_lane": round(designated / max(1, steps), 4),
        "video": str(out / "drive.mp4"),
        "metrics": str(out / "metrics.csv"),
    }
