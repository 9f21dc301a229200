"""tools/run_rounds.py: the recipe's rounds over seeds, on a finished run's networks."""

import csv
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from steer_torchrl.data import summarize  # noqa: E402
from steer_torchrl.pipeline import run_recipe  # noqa: E402
from tests.test_recipes import ROUNDS_TINY  # noqa: E402
from tools.run_rounds import main  # noqa: E402

RL_TINY = [o.removeprefix("rl.") for o in ROUNDS_TINY if o.startswith("rl.")
           and not o.startswith(("rl.arms", "rl.p_reward"))]  # fmt: skip


def test_each_seed_labels_its_own_agents_states_and_resumes(tmp_path, capsys):
    run = tmp_path / "run"
    stages = "stages=[record_demos,imitation,record_reward,reward_induction,record_safety,safety]"
    run_recipe("quickstart", [*ROUNDS_TINY, stages, f"run_dir={run}"], progress=False,
               log=lambda *_: None)  # fmt: skip
    out, results = tmp_path / "rounds", tmp_path / "results"
    argv = [str(run), "--out", str(out), "--seeds", "0", "1", "--jobs", "2", "--no-progress",
            "--results", str(results), *RL_TINY]  # fmt: skip
    assert main(argv) == 0
    for seed in (0, 1):
        rec = out / "round_2" / f"seed{seed}" / "record_reward"
        # Round 2's labels were given while this seed's round-1 agent drove ...
        assert summarize(rec / "reward-labels.mcap")["instructor"] == (
            f"RewardLabeller watching round_1/il_safety/seed{seed}/q.pt"
        )
        # ... and its R learned from both rounds' labels (the run's 120 and these 120).
        ind = json.loads((out / "round_2" / f"seed{seed}" / "reward_induction" / "stage.json")
                         .read_text())["metrics"]  # fmt: skip
        assert ind["union_samples"] == 240
        rows = list(csv.DictReader((results / "round_2" / "il_safety" / f"seed{seed}"
                                    / "metrics.csv").open()))  # fmt: skip
        assert rows and rows[-1]["avg_judge_reward"] not in ("", "nan")  # judged by round 1's R
        assert (results / "round_1" / "il_safety" / f"seed{seed}" / "metrics.csv").exists()
        assert (results / "round_2" / f"seed{seed}" / "record_reward.json").exists()
    # The two seeds' agents drove differently, so their labels differ.
    a, b = (summarize(out / "round_2" / f"seed{s}" / "record_reward" / "reward-labels.mcap")
            for s in (0, 1))  # fmt: skip
    assert a != b
    # A rerun finds everything done: no recording, no training (stage 5 resumes at its end).
    import torch

    from steer_torchrl.checkpoint import load_artifact

    here = out / "round_2" / "seed0"
    files = here / "record_reward" / "reward-labels.mcap", here / "reward_induction" / "reward.pt"
    stamps = [f.stat().st_mtime_ns for f in files]
    q = out / "round_2" / "il_safety" / "seed0" / "q.pt"
    before = load_artifact(q, "Q")["state_dict"]
    assert main(argv) == 0
    assert [f.stat().st_mtime_ns for f in files] == stamps
    after = load_artifact(q, "Q")["state_dict"]
    assert all(torch.equal(before[k], after[k]) for k in before)
