"""``steer-torchrl report``: the paper's Table 1, curves, frames and a video from a real (tiny) run."""

import av
import cv2
from conftest import TINY_SUPERVISED

from steer_torchrl.cli import main
from steer_torchrl.pipeline import run_recipe
from steer_torchrl.pipeline.report import _rows, periods

TINY = [
    *TINY_SUPERVISED,
    "stage.eval_seconds=2",
    "stage.eval_runs=1",
    "rl.arms=[random,il_safety]",
    "rl.frames=40",
    "rl.epoch_frames=20",
    "rl.frames_per_batch=10",
    "rl.checkpoint_frames=20",
    "rl.policy_eval_frames=10",
    "rl.learning_starts=10",
    "rl.batch_size=4",
    "rl.target_update_interval=5",
    "rl.p_reward_seconds=2",
    "rl.eval_every=20",  # greedy evaluations (and P's own) into the report
    "rl.eval_runs=1",
    "rl.eval_seconds=2",
    "rl.eval_p_decisions=20",
    "rl.parallel_arms=2",  # the two arms side by side, in two processes
    "dagger.rounds=1",
    "dagger.frames=40",
    "dagger.epochs=1",
]


def test_periods_scale_the_papers_table():
    assert periods(120) == [(0, 3), (3, 12), (12, 39), (39, 120)]
    assert periods(2) == [(0, 1), (1, 2)]
    assert periods(1) == [(0, 1)]


def test_report_from_a_tiny_quickstart(tmp_path, capsys):
    stages = ("stages=[record_demos,imitation,dagger,record_reward,reward_induction,"
              "reward_ablation,record_safety,safety,rl]")  # fmt: skip
    over = [*TINY, f"run_dir={tmp_path}", "report_video_steps=12", stages,
            "rl.ablation_arm=il_safety", "env.game.track=imola", "env.game.latency_ms=70",
            "env.game.sim_hz=100", "stage.reward_ablation_fraction=0.5"]  # fmt: skip
    run_recipe("quickstart", over, progress=False, log=lambda *_: None)
    report = (tmp_path / "report" / "report.md").read_text()  # the run wrote it
    # The video's agent is the run's own: DAgger's P, the run's track and latency.
    assert "track imola, latency 70 ms, P from `dagger/policy.pt`" in report
    # Fig. 8: the ablation arm trains on its own R but is scored, as the full arm, by R_lane.
    full, ablation = (_rows(tmp_path / "rl" / a / "metrics.csv")
                      for a in ("il_safety", "il_safety_reward_ablation"))  # fmt: skip
    assert all(r["avg_judge_reward"] == r["avg_reward"] for r in full)
    assert any(r["avg_judge_reward"] != r["avg_reward"] for r in ablation)
    assert "both arms scored by the full-label R" in report
    assert (tmp_path / "report" / "reward_ablation_lane.png").stat().st_size > 1000
    assert "## Table 1: accidents per epoch" in report
    assert "| Random |" in report and "| IL + Safety |" in report
    assert "P's own average reward" in report
    # the greedy evaluations: each arm's last row of eval.csv, P's from p_eval.json
    section = report.split("## Greedy evaluation")[1].split("##")[0]
    last = _rows(tmp_path / "rl" / "il_safety" / "eval.csv")[-1]
    assert (
        f"| IL + Safety | 40 | {last['eval_decisions']:.0f} | {last['eval_avg_reward']:.3f} |"
        in section
    )
    assert "| Random | 40 |" in section and "| P, greedy | | 20 |" in section
    for png in (
        "avg_reward.png",
        "avg_action_value.png",
        "takeover_fraction.png",
        "sample_frames.png",
    ):
        assert (tmp_path / "report" / png).stat().st_size > 1000, png
    video = cv2.VideoCapture(str(tmp_path / "report" / "agent_il_safety.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 12
    with av.open(str(tmp_path / "report" / "agent_il_safety.mp4")) as mp4:  # FFmpeg's probe
        assert mp4.streams.video[0].codec_context.name == "h264"  # browsers play it; mp4v no
    (tmp_path / "report" / "report.md").unlink()  # by hand, with the CLI, as a user does
    assert main(["report", str(tmp_path), "--video-steps", "5"]) == 0
    assert "## Table 1: accidents per epoch" in (tmp_path / "report" / "report.md").read_text()
    video = cv2.VideoCapture(str(tmp_path / "report" / "agent_il_safety.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 5
    mtime = (tmp_path / "report" / "report.md").stat().st_mtime_ns
    again = run_recipe("quickstart", over, progress=False, log=lambda *_: None)
    assert {v["status"] for v in again.values()} == {"cached"}
    assert (tmp_path / "report" / "report.md").stat().st_mtime_ns == mtime  # nothing new


def test_report_of_a_non_run_is_a_one_line_error(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a run directory" in err[0]
