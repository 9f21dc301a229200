"""Sweeps (``steer-torchrl run RECIPE -m key=a,b``): the points, the stages they share, the
results layout tools/table1.py reads."""

import csv
import json
import os

import pytest

from steer_torchrl.cli import main
from steer_torchrl.pipeline import RecipeError, graph, load_recipe
from steer_torchrl.pipeline.sweep import grid, reached, sweep
from tests.test_recipes import ROUNDS_TINY
from tools.eval_final import main as eval_final


def test_grid_is_the_product_of_the_swept_keys():
    fixed, points = grid(["rl.frames=30", "rl.seed=0,1", "stage.imitation.lr=range(1,3)"])
    assert fixed == ["rl.frames=30"]
    assert points == [
        ["rl.seed=0", "stage.imitation.lr=1"],
        ["rl.seed=0", "stage.imitation.lr=2"],
        ["rl.seed=1", "stage.imitation.lr=1"],
        ["rl.seed=1", "stage.imitation.lr=2"],
    ]
    assert grid(["rl.arms=[il,il_safety]"]) == (["rl.arms=[il,il_safety]"], [])
    with pytest.raises(RecipeError, match="cannot be swept"):
        grid(["run_dir=a,b"])


def test_a_swept_key_reaches_its_stages_and_what_reads_them():
    nodes = graph(load_recipe("paper"))
    assert reached(nodes, ["rl.seed"]) == {"rl"}
    assert reached(nodes, ["stage.safety"]) == {"safety", "rl"}
    assert reached(nodes, ["seed"]) == {n.name for n in nodes}
    assert "record_demos" not in reached(nodes, ["stage.imitation.lr"])
    assert reached(nodes, ["report"]) == set()
    # a recording's own budget reaches it and what reads it, not the other recordings
    assert reached(nodes, ["record.safety_frames"]) == {"record_safety", "safety", "rl"}
    assert "record_demos" in reached(nodes, ["record.demos_frames"])
    assert "record_demos" in reached(nodes, ["record.key_noise"])  # the section's other keys


def test_a_comma_value_without_m_says_to_sweep(capsys):
    assert main(["show", "quickstart", "rl.seed=0,1"]) == 2
    assert "add -m" in capsys.readouterr().err
    assert main(["run", "quickstart", "--jobs", "2", "rl.seed=0"]) == 2
    assert "--jobs runs a sweep's points side by side: add -m" in capsys.readouterr().err


def test_run_m_runs_a_point_per_value(tmp_path, capsys):
    over = [f"run_dir={tmp_path}", "stages=[record_demos]", "record.demos_frames=20"]
    over += ["report=false", "report_video_steps=1,2"]
    assert main(["run", "quickstart", "--quiet", "-m", *over]) == 0
    assert (
        f"done: 2 point(s), 1 stage run(s); points in {tmp_path}/sweep/" in capsys.readouterr().out
    )
    # report_video_steps reaches no stage: one recording, and each point links to it
    for point in ("report_video_steps=1", "report_video_steps=2"):
        assert (tmp_path / "sweep" / point / "record_demos").is_symlink()
        assert (tmp_path / "sweep" / point / "config.yaml").exists()
    # A recipe of later stages over this run's recording: each point reads it, as a run would
    over = [f"run_dir={tmp_path}", "stages=[imitation]", "stage.imitation.epochs=1",
            "stage.imitation.block_len=10", "report=false", "seed=0,1"]  # fmt: skip
    assert main(["run", "quickstart", "--quiet", "-m", *over]) == 0
    for point in ("seed=0", "seed=1"):
        assert (tmp_path / "sweep" / point / "record_demos").is_symlink()
        assert (tmp_path / "sweep" / point / "imitation" / "policy.pt").is_file()


def _learning(path) -> list[dict[str, str]]:
    """A metrics.csv's rows without the clock's columns."""
    with open(path) as f:
        return [{k: v for k, v in row.items() if "second" not in k} for row in csv.DictReader(f)]


def test_stage5_seeds_share_the_supervised_stages_and_write_table1s_layout(tmp_path):
    quiet = {"progress": False, "log": lambda *_: None}
    evals = ["rl.eval_every=20", "rl.eval_runs=1", "rl.eval_seconds=1.0", "rl.eval_p_decisions=10"]
    over = [*ROUNDS_TINY, *evals, f"run_dir={tmp_path}", "rl.seed=3,4,5"]
    results = tmp_path / "results"
    first = sweep("quickstart", over, results=results, **quiet)
    assert list(first) == ["shared", "rl.seed=3", "rl.seed=4", "rl.seed=5"]
    assert "rl" not in first["shared"] and first["shared"]["safety"]["status"] == "ran"
    for point in ("rl.seed=3", "rl.seed=4"):
        assert first[point]["rl"]["status"] == "ran"
        assert {v["status"] for k, v in first[point].items() if k != "rl"} == {"cached"}
        point_dir = tmp_path / "sweep" / point
        assert (point_dir / "imitation").is_symlink()  # P, R and S trained once
        assert not (point_dir / "rl").is_symlink()
    # Each point's stage 5 ran with its own seed, into the layout tools/table1.py reads.
    for seed in (3, 4):
        assert (results / "il_safety" / f"seed{seed}" / "metrics.csv").exists()
    hashes = {
        json.loads((tmp_path / "sweep" / p / "rl" / "stage.json").read_text())["hash"]
        for p in ("rl.seed=3", "rl.seed=4")
    }
    assert len(hashes) == 2  # the seed is in stage 5's settings
    # P's evaluation, which no seed changes, made once and copied into the other point
    p_evals = {(tmp_path / "sweep" / p / "rl" / "il_safety" / "p_eval.json").read_text()
               for p in ("rl.seed=3", "rl.seed=4")}  # fmt: skip
    assert len(p_evals) == 1
    # tools/eval_final.py on the points: each final Q on P's starts, into the same layout
    points = [str(tmp_path / "sweep" / p) for p in ("rl.seed=3", "rl.seed=4")]
    assert eval_final(points + ["--results", str(results), "--no-progress"]) == 0
    for seed in (3, 4):
        final = json.loads((results / "il_safety" / f"seed{seed}" / "eval_final.json").read_text())
        assert final["frames"] == 20 and final["eval_decisions"] > 0
    # a Q newer than its evaluation (stage 5 rerun with new settings) is evaluated again
    run = tmp_path / "sweep" / "rl.seed=3" / "rl" / "il_safety"
    other = tmp_path / "sweep" / "rl.seed=4" / "rl" / "il_safety" / "eval_final.json"
    before, other_before = (run / "eval_final.json").stat().st_mtime_ns, other.stat().st_mtime_ns
    os.utime(run / "q.pt", ns=(before + 10**9, before + 10**9))
    assert eval_final(points + ["--no-progress"]) == 0
    assert (run / "eval_final.json").stat().st_mtime_ns > before
    assert other.stat().st_mtime_ns == other_before  # its Q is older than its evaluation
    # Rerun: every point is cached; --from a shared stage reruns it once and stage 5 per point.
    again = sweep("quickstart", over, **quiet)
    assert all(v["status"] == "cached" for s in again.values() for v in s.values())
    before = {p: _learning(tmp_path / "sweep" / p / "rl" / "il_safety" / "metrics.csv")
              for p in ("rl.seed=3", "rl.seed=4", "rl.seed=5")}  # fmt: skip
    # --jobs 2: the first point alone, the other two side by side in processes of their own
    redo = sweep("quickstart", over, from_stage="safety", jobs=2, **quiet)
    assert redo["shared"]["safety"]["status"] == "ran"
    assert redo["shared"]["imitation"]["status"] == "cached"
    for point in ("rl.seed=3", "rl.seed=4", "rl.seed=5"):
        assert redo[point]["safety"]["status"] == "cached"  # the link, to the rerun one
        assert redo[point]["rl"]["status"] == "ran"
        assert (tmp_path / "sweep" / point / "safety").is_symlink()
        # the same S (one seed, the same data): the same stage 5, in a process or not
        after = _learning(tmp_path / "sweep" / point / "rl" / "il_safety" / "metrics.csv")
        assert after == before[point]


def test_rounds_over_stage5_seeds_each_label_their_own_agents_states(tmp_path):
    from steer_torchrl.data import summarize

    quiet = {"progress": False, "log": lambda *_: None}
    results = tmp_path / "results"
    over = [*ROUNDS_TINY, f"run_dir={tmp_path}", "rl.seed=0,1"]
    first = sweep("rounds", over, results=results, **quiet)
    assert "round_2/record_reward" not in first["shared"]  # it follows stage 5
    labels = []
    for seed in (0, 1):
        point = tmp_path / "sweep" / f"rl.seed={seed}"
        rec = point / "round_2" / "record_reward" / "reward-labels.mcap"
        # Round 2's labels were given while this seed's round-1 agent drove ...
        assert summarize(rec)["instructor"] == "RewardLabeller watching rl/il_safety/q.pt"
        labels.append(summarize(rec))
        # ... and its R learned from both rounds' labels (the shared 120 and these 120).
        assert (
            first[f"rl.seed={seed}"]["round_2/reward_induction"]["metrics"]["union_samples"] == 240
        )
        rows = (results / "round_2" / "il_safety" / f"seed{seed}" / "metrics.csv").read_text()
        head, last = rows.splitlines()[0].split(","), rows.splitlines()[-1].split(",")
        assert last[head.index("avg_judge_reward")] not in ("", "nan")  # by round 1's R
        assert (results / "round_1" / "il_safety" / f"seed{seed}" / "metrics.csv").exists()
        assert (results / "round_2" / f"seed{seed}" / "record_reward.json").exists()
    assert labels[0] != labels[1]  # the two seeds' agents drove differently
    again = sweep("rounds", over, **quiet)
    assert all(v["status"] == "cached" for s in again.values() for v in s.values())
