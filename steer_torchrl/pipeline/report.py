"""``steer-torchrl report RUN_DIR``: the paper's tables and figures from a finished run.

Writes ``RUN_DIR/report/report.md`` with PNG figures: Table 1 (accidents per epoch over
training periods, the paper's 0-3 / 3-12 / 12-39 / 39-120 of 120 epochs scaled to the run's
budget), average reward and average action value per epoch for each arm with P's reward as a
line, the takeover fraction, random initialisation with and without safety, the reward-quality
ablation (when the run has it), sample frames with R's and S's values in the lower-right corner,
an MP4 of the trained agent with those overlays and, for a run with ``rounds: N``, a table of
the rounds (R's accuracy, each arm's average reward and accidents per round). The figures and
the agent's video also go to the run's TorchRL logger (``logger.kind`` of its config), where it
takes them (experiment ``report``; :mod:`steer_torchrl.loggers`).
"""

from __future__ import annotations

import csv
import json
import warnings
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from steer_torchrl.checkpoint import ArtifactError
from steer_torchrl.loggers import LoggerConfig, close_logger, log_images, log_video, make_logger
from steer_torchrl.pipeline.configs import rl_config
from steer_torchrl.pipeline.paths import ARTIFACTS, networks_of, q_path
from steer_torchrl.rl.arms import ARMS

__all__ = ["PAPER_PERIODS", "periods", "rounds_section", "write_report"]

#: The paper's Table 1 periods, in epochs of its 120.
PAPER_PERIODS = ((0, 3), (3, 12), (12, 39), (39, 120))
ARM_NAMES = {name: arm.label for name, arm in ARMS.items()}


def _rows(path: Path) -> list[dict[str, float]]:
    with open(path) as f:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]


def periods(n_epochs: int) -> list[tuple[int, int]]:
    """The paper's four periods scaled to ``n_epochs`` (empty ones merged away)."""
    cuts = sorted(
        {0, n_epochs, *(max(1, round(b / 120 * n_epochs)) for _, b in PAPER_PERIODS[:-1])}
    )
    cuts = [c for c in cuts if c <= n_epochs]
    return [(a, b) for a, b in zip(cuts, cuts[1:]) if b > a]


def _plot(
    arms: dict[str, list[dict]], key: str, path: Path, title: str, hline: float | None = None
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    for name, rows in arms.items():
        ax.plot(
            [r["epoch"] for r in rows],
            [r[key] for r in rows],
            marker=".",
            label=ARM_NAMES.get(name, name),
        )
    if hline is not None:
        ax.axhline(hline, color="k", ls=":", label=f"P ({hline:+.2f})")
    ax.set_xlabel("epoch")
    ax.set_ylabel(key.replace("_", " "))
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _overlay(frame: np.ndarray, r: float, s: float | None) -> np.ndarray:
    """R's (and S's) value in the lower-right corner, as in the paper's figures."""
    out = np.ascontiguousarray(frame).copy()
    h, w = out.shape[:2]
    text = f"R {r:+.2f}" + ("" if s is None else f"  S {s:+.2f}")
    scale = w / 640
    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    x, y = w - tw - 8, h - 8
    cv2.rectangle(out, (x - 4, y - th - 6), (w - 4, h - 4), (0, 0, 0), -1)
    cv2.putText(out, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def _drive_agent(
    run_dir: Path, arm: str, steps: int, out_dir: Path, keep: list | None = None
) -> dict[str, Any]:
    """Drive the trained agent of ``arm`` as stage 5 built it; frames with R and S.

    The run's own networks (P: DAgger's where the run replaced imitation's with it, as every
    stage after it did) and its own env config (track, latency, physics rate, transforms),
    read from ``config.yaml``. The agent is stage 5's (greedy Q, P taking over where S is
    below its threshold in a safety arm: :meth:`~steer_torchrl.rl.SafeAgent.deployed`).
    ``keep``: a list the video's frames are appended to, at half size (for the logger).
    """
    from omegaconf import OmegaConf

    from steer_torchrl.artifacts import load_network, safety_threshold
    from steer_torchrl.data.video import Mp4Writer
    from steer_torchrl.rl import SafeAgent, make_rl_env
    from steer_torchrl.rl.anchor import anchor_of
    from steer_torchrl.threads import torch_threads

    cfg = OmegaConf.load(run_dir / "config.yaml")
    nets = networks_of(run_dir, cfg.stages)
    q, q_art = load_network(q_path(run_dir / ARTIFACTS["q"], arm), head="q")
    r, _ = load_network(nets["reward"], head="reward")
    s, art = load_network(nets["safety"], head="safety")
    p, _ = load_network(nets["policy"], head="policy")
    rl_cfg = rl_config(cfg, arm)
    threshold = safety_threshold(art, rl_cfg.safety_threshold, nets["safety"])
    anchor = anchor_of(q_art["metrics"], rl_cfg.anchor)  # the one Q acted with last
    agent = (
        SafeAgent.deployed(q, s, p, threshold, rl_cfg.safety_hold, anchor=anchor)
        if rl_cfg.uses_safety
        else SafeAgent.deployed(q, p_net=p, anchor=anchor)
    )
    env = make_rl_env(rl_cfg, reward_net=r, keep_pixels=True)
    env.set_seed(4242)
    td = env.reset()
    samples = []
    with torch.no_grad(), torch_threads(1), Mp4Writer(out_dir / f"agent_{arm}.mp4") as video:
        for t in range(steps):
            td = agent(td)
            score = float(s(td["observation"].unsqueeze(0)).squeeze())
            td, nxt = env.step_and_maybe_reset(td)
            frame = _overlay(td["pixels"].numpy(), float(td["next", "reward"]), score)
            video.write(frame)
            if keep is not None:
                keep.append(cv2.resize(frame, (frame.shape[1] // 2, frame.shape[0] // 2)))
            if t % max(1, steps // 6) == 0 and len(samples) < 6:
                samples.append(frame)
            td = nxt
    grid = np.concatenate(
        [np.concatenate(samples[i : i + 3], axis=1) for i in range(0, len(samples) - 2, 3)]
    )
    cv2.imwrite(str(out_dir / "sample_frames.png"), grid[..., ::-1])
    return {
        "video": f"agent_{arm}.mp4", "frames": "sample_frames.png", "steps": steps,
        "policy": str(nets["policy"]), "track": rl_cfg.env.game.track,
        "latency_ms": rl_cfg.env.game.latency_ms, "takeovers": agent.takeovers,
    }  # fmt: skip


def write_report(run_dir: str | Path, video_steps: int = 300) -> Path:
    """Write ``run_dir/report/report.md`` and its figures; returns the report's path."""
    run_dir = Path(run_dir)
    if not (run_dir / "config.yaml").exists():
        raise ArtifactError(f"{run_dir}: not a run directory (no config.yaml); run a recipe first")
    out = run_dir / "report"
    out.mkdir(exist_ok=True)
    logger = _logger_of(run_dir)
    frames = [] if logger is not None and logger.takes_video else None
    lines = [f"# Report: {run_dir.name}", ""]
    stages = {}
    for info in sorted(run_dir.glob("*/stage.json")):
        d = json.loads(info.read_text())
        stages[d["stage"]] = d
    lines += ["## Supervised stages", "", "| stage | seconds | key figures |", "|---|---:|---|"]
    keys = ("accuracy", "runs_without_accident", "accidents", "samples", "labels", "test_accuracy",
            "test_accuracy_ci95_low", "test_unsafe_precision", "test_unsafe_recall", "threshold")  # fmt: skip
    for name, d in stages.items():
        m = d.get("metrics", {})
        if name == "rl":
            continue
        figs = ", ".join(f"{k}={_fmt(m[k])}" for k in keys if k in m)
        lines.append(f"| {name} | {d.get('seconds', '')} | {figs} |")
    for name in ("imitation", "reward_induction", "safety"):
        if (run_dir / name / "learning_curve.png").exists():
            img = out / f"{name}_learning_curve.png"
            img.write_bytes((run_dir / name / "learning_curve.png").read_bytes())
            lines += ["", f"![{name} learning curve]({img.name})"]
    arm_dirs = sorted(p.parent for p in (run_dir / ARTIFACTS["q"]).glob("*/metrics.csv"))
    if arm_dirs:
        arms = {d.name: _rows(d / "metrics.csv") for d in arm_dirs}
        p_reward = json.loads((run_dir / ARTIFACTS["q"] / "arms.json").read_text()).get(
            "policy_avg_reward"
        )
        n = min(len(r) for r in arms.values())
        lines += ["", "## Table 1: accidents per epoch", "",
                  "Averaged number of accidents per epoch, over the paper's periods scaled to this run's "
                  f"{n} epochs.", ""]  # fmt: skip
        per = periods(n)
        lines.append("| arm | " + " | ".join(f"epochs {a}-{b}" for a, b in per) + " |")
        lines.append("|---|" + "---:|" * len(per))
        for name, rows in arms.items():
            cells = [np.mean([r["accidents"] for r in rows[a:b]]) for a, b in per]
            lines.append(
                f"| {ARM_NAMES.get(name, name)} | " + " | ".join(f"{c:.1f}" for c in cells) + " |"
            )
        lines += evaluation_section(run_dir / ARTIFACTS["q"])
        main = {k: v for k, v in arms.items() if k in ("random", "il", "il_safety")}
        _plot(main, "avg_reward", out / "avg_reward.png", "Average reward (R)", p_reward)
        _plot(
            main, "avg_action_value", out / "avg_action_value.png", "Average action value (max Q)"
        )
        safe = {k: v for k, v in arms.items() if k in ARMS and ARMS[k].safety}
        _plot(
            safe,
            "takeover_fraction",
            out / "takeover_fraction.png",
            "Safety takeovers per decision",
        )
        rand = {k: v for k, v in arms.items() if k.startswith("random")}
        _plot(
            rand,
            "avg_reward",
            out / "random_with_without_safety.png",
            "Random init, with and without safety",
        )
        lines += ["", f"P's own average reward: {_fmt(p_reward)} (paper: -0.45).", "",
                  "![average reward](avg_reward.png) ![average action value](avg_action_value.png)", "",
                  "![takeover fraction](takeover_fraction.png) ![random init with/without safety](random_with_without_safety.png)"]  # fmt: skip
        ablations = {k: v for k, v in arms.items() if k.endswith("_reward_ablation")}
        if ablations:
            base = {
                k.removesuffix("_reward_ablation"): arms[k.removesuffix("_reward_ablation")]
                for k in ablations
            }
            both = {**base, **ablations}
            if all("avg_judge_reward" in rows[0] for rows in both.values()):
                # The paper's Fig. 8 scores both arms by R_lane (the full-label R), not the
                # ablation arm by the R it was trained on; the truth's lane fraction beside it.
                _plot(both, "avg_judge_reward", out / "reward_ablation.png",
                      "Reward quality: full vs 20% labels, scored by R (full labels)")  # fmt: skip
                _plot(both, "lane_fraction", out / "reward_ablation_lane.png",
                      "Reward quality: full vs 20% labels, lane fraction (truth)")  # fmt: skip
                lines += ["", "Reward-quality ablation (Fig. 8): both arms scored by the "
                          "full-label R, and by the truth's lane fraction.", "",
                          "![reward ablation](reward_ablation.png) "
                          "![reward ablation, lane fraction](reward_ablation_lane.png)"]  # fmt: skip
            else:
                lines += ["", "Reward-quality ablation: this run's metrics predate "
                          "`avg_judge_reward`; rerun stage `rl` to score both arms by one R."]  # fmt: skip
        else:
            lines += [
                "",
                "Reward-quality ablation: not in this run (add stage `reward_ablation` and `rl.ablation_arm`).",
            ]
        arm = "il_safety" if "il_safety" in arms else next(iter(arms))
        drive = _drive_agent(run_dir, arm, video_steps, out, frames)
        policy_rel = Path(drive["policy"]).relative_to(run_dir)
        lines += ["", f"## The trained agent ({ARM_NAMES.get(arm, arm)})", "",
                  f"Stage 5's agent on the run's env: track {drive['track']}, latency "
                  f"{drive['latency_ms']:g} ms, P from `{policy_rel}`; P took over "
                  f"{drive['takeovers']} of {drive['steps']} decisions.", "",
                  "R's and S's values are in the lower-right corner of each frame, as in the paper's figures.", "",
                  f"![sample frames]({drive['frames']})", "", f"Video: [{drive['video']}]({drive['video']})"]  # fmt: skip
    else:
        lines += ["", "No RL stage in this run: Table 1 and the RL figures need stage `rl`."]
    lines += rounds_section(run_dir)
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    if logger is not None and (logger.takes_images or frames):
        log = make_logger(logger, out, fresh=True)  # a report is written whole each time
        log_images(log, sorted(out.glob("*.png")))
        if frames:  # the agent's video, at 10 decisions a second as the MP4
            log_video(log, f"agent_{arm}", frames, fps=10.0)
        close_logger(log)
    return path


#: eval.csv's columns in the report, with their headings and digits.
EVAL_COLUMNS = (
    ("eval_avg_reward", "R", 3),
    ("eval_lane_fraction", "lane fraction", 3),
    ("eval_accidents_per_1k", "accidents / 1k", 2),
    ("eval_restarts_stuck", "stuck restarts", 0),
    ("eval_restarts_wrong_way", "wrong-way restarts", 0),
    ("eval_takeover_fraction", "takeovers", 3),
)


def evaluation_section(rl_dir: Path) -> list[str]:
    """Stage 5's greedy evaluations (``rl.eval_every``): each arm's last ``eval.csv`` row and
    P's ``p_eval.json``, as report lines; none where the arms were not evaluated."""
    evals = {
        d.name: _rows(d / "eval.csv")
        for d in sorted(rl_dir.glob("*/"))
        if (d / "eval.csv").exists()
    }
    evals = {k: v for k, v in evals.items() if v}
    if not evals:
        return []
    lines = ["", "## Greedy evaluation", "",
             "Each arm's last evaluation (epsilon 0, no learning, the arm's safety module, the same "
             "fixed starts for every arm and for P); `q_best.pt` is the evaluation with the best R.", "",
             "| who | frames | decisions | " + " | ".join(h for _, h, _ in EVAL_COLUMNS) + " |",
             "|---|---:|---:|" + "---:|" * len(EVAL_COLUMNS)]  # fmt: skip
    for name, rows in evals.items():
        last = rows[-1]
        cells = [f"{last.get(k, float('nan')):.{d}f}" for k, _, d in EVAL_COLUMNS]
        lines.append(f"| {ARM_NAMES.get(name, name)} | {last['frames']:.0f} | "
                     f"{last['eval_decisions']:.0f} | " + " | ".join(cells) + " |")  # fmt: skip
    p_path = next(iter(sorted(rl_dir.glob("*/p_eval.json"))), None)
    if p_path is not None:
        for mode, p in json.loads(p_path.read_text()).items():
            keys = {k: k.replace("eval_", "p_") for k, _, _ in EVAL_COLUMNS}
            cells = [f"{p[keys[k]]:.{d}f}" if keys[k] in p else "—" for k, _, d in EVAL_COLUMNS]
            lines.append(f"| P, {mode} | | {p['p_decisions']} | " + " | ".join(cells) + " |")
    return lines


def _logger_of(run_dir: Path) -> LoggerConfig | None:
    """The run's logger settings from its ``config.yaml`` (None, with a warning, where this
    machine lacks its package: the report itself does not need it)."""
    from omegaconf import OmegaConf

    kind = OmegaConf.select(OmegaConf.load(run_dir / "config.yaml"), "logger.kind", default="csv")
    try:
        return LoggerConfig(kind=kind, run_dir=str(run_dir))
    except ValueError as err:
        warnings.warn(f"the report's figures go to no logger: {err}", stacklevel=3)
        return None


def _stage_metrics(stage_dir: Path) -> dict[str, Any]:
    info = stage_dir / "stage.json"
    return json.loads(info.read_text()).get("metrics", {}) if info.exists() else {}


def rounds_section(run_dir: str | Path) -> list[str]:
    """Markdown lines comparing the rounds of stages 3 and 5 (empty for a one-round run).

    Per round: who drove while the labels were given, how many labelled samples R saw (all
    rounds so far), R's validation sign accuracy, P's average reward under that round's R and,
    per arm, the last epoch's average reward and the accidents per epoch.
    """
    from omegaconf import OmegaConf

    run_dir = Path(run_dir)
    config = run_dir / "config.yaml"
    n = int(OmegaConf.load(config).get("rounds", 1)) if config.exists() else 1
    # Only the rounds of the last run: a round_3/ left by an earlier rounds=3 run is stale.
    rounds = sorted(
        (int(d.name.removeprefix("round_")), d)
        for d in run_dir.glob("round_*")
        if d.is_dir()
        and d.name.removeprefix("round_").isdigit()
        and int(d.name.removeprefix("round_")) <= n
    )
    if not rounds:
        return []
    rows = []
    for k, base in [(1, run_dir), *rounds]:
        rec = _stage_metrics(base / "record_reward")
        rew = _stage_metrics(base / "reward_induction")
        arms_json = base / ARTIFACTS["q"] / "arms.json"
        arms = json.loads(arms_json.read_text()) if arms_json.exists() else {}
        per_arm = {}
        for csv_path in sorted((base / ARTIFACTS["q"]).glob("*/metrics.csv")):
            epochs = _rows(csv_path)
            if epochs:
                per_arm[csv_path.parent.name] = (
                    epochs[-1]["avg_reward"],
                    float(np.mean([r["accidents"] for r in epochs])),
                )
        labelled = rew.get("union_samples", rec.get("samples"))
        rows.append((k, rec.get("driver", "P (imitation)"), labelled, rew.get("accuracy"),
                     arms.get("policy_avg_reward"), per_arm))  # fmt: skip
    names = sorted({a for *_, per_arm in rows for a in per_arm})
    head = ["round", "labels driven by", "label samples", "R val. accuracy", "P avg reward"]
    head += [f"{ARM_NAMES.get(a, a)}: avg reward / accidents per epoch" for a in names]
    lines = ["", "## Rounds: stages 3 and 5 repeated", "",
             "Each round after the first labels the states the previous round's agent visits; R is "
             "trained on all rounds' labels. Average rewards are under each round's own R; accidents "
             "(from the truth) compare across rounds.", "",
             "| " + " | ".join(head) + " |", "|---|---|---:|---:|---:|" + "---:|" * len(names)]  # fmt: skip
    for k, driver, labelled, acc, p_reward, per_arm in rows:
        cells = [str(k), f"`{driver}`", _fmt(labelled), _fmt(acc), _fmt(p_reward)]
        cells += [
            f"{per_arm[a][0]:+.3f} / {per_arm[a][1]:.1f}" if a in per_arm else "-" for a in names
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3f}"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {_fmt(x)}" for k, x in v.items()) + "}"
    return str(v)
