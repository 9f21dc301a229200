"""Stage 5's greedy evaluation (rl.eval_every): eval.csv, q_best.pt by R, P's own figures."""

import csv
import json

import pytest
from conftest import TINY_RL, random_nets

from steer_torchrl.artifacts import load_network
from steer_torchrl.rl import RLConfig, rl

TINY = TINY_RL
EVAL = dict(eval_every=10, eval_runs=1, eval_seconds=3.0, eval_p_decisions=45)


@pytest.fixture(scope="module")
def nets(tmp_path_factory):
    return random_nets(tmp_path_factory.mktemp("nets"), threshold=0.05)


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_greedy_evaluation_every_eval_every_frames(nets, tmp_path):
    rl(RLConfig(arm="il_safety", lr=3e-3, **TINY, **EVAL), tmp_path, **nets, progress=False)
    evals = _rows(tmp_path / "eval.csv")
    assert [int(r["frames"]) for r in evals] == [10, 20, 30]
    for r in evals:
        assert int(r["eval_decisions"]) == 30  # 1 run x 3 s x 10 Hz, from the fixed start
        assert 0 <= float(r["eval_lane_fraction"]) <= 1
        assert 0 <= float(r["eval_takeover_fraction"]) <= 1
        assert -1 <= float(r["eval_avg_reward"]) <= 1
    # q_best.pt is the evaluation with the highest R (the first of equals)
    best = max(evals, key=lambda r: float(r["eval_avg_reward"]))
    _, art = load_network(tmp_path / "q_best.pt", head="q")
    assert art["extra"]["frames"] == int(best["frames"])
    assert art["metrics"]["eval_avg_reward"] == pytest.approx(float(best["eval_avg_reward"]))
    # P once, by the same protocol, over at least eval_p_decisions decisions
    p_eval = json.loads((tmp_path / "p_eval.json").read_text())
    assert set(p_eval) == {"greedy", "epsilon"}
    greedy = p_eval["greedy"]
    assert greedy["p_decisions"] == 60 and 0 <= greedy["p_takeover_fraction"] <= 1  # S watched
    assert greedy["p_clean_takeovers_per_1k"] <= 1000 * greedy["p_takeover_fraction"] + 1e-6
    assert [r["seed"] for r in p_eval["greedy"]["runs_detail"]][:1] == [10_000]


def test_evaluation_leaves_the_training_as_it_was(nets, tmp_path):
    # Evaluating drives other envs and reads the networks; the training's random streams,
    # its updates and its metrics must be those of the same run without evaluation.
    a = rl(RLConfig(arm="il", **TINY), tmp_path / "a", **nets, progress=False)
    b = rl(RLConfig(arm="il", **TINY, **EVAL), tmp_path / "b", **nets, progress=False)
    drop = {"seconds_per_frame", "seconds"}
    ra = [
        {k: v for k, v in r.items() if k not in drop} for r in _rows(tmp_path / "a" / "metrics.csv")
    ]
    rb = [
        {k: v for k, v in r.items() if k not in drop} for r in _rows(tmp_path / "b" / "metrics.csv")
    ]
    assert ra == rb and a["updates"] == b["updates"]
    assert not (tmp_path / "a" / "eval.csv").exists()


def test_evaluations_survive_a_resume(nets, tmp_path):
    rl(RLConfig(arm="random", **{**TINY, "frames": 20}, **EVAL), tmp_path, **nets, progress=False)
    rl(RLConfig(arm="random", **TINY, **EVAL), tmp_path, **nets, progress=False)
    assert [int(r["frames"]) for r in _rows(tmp_path / "eval.csv")] == [10, 20, 30]


def test_bad_evaluation_settings_are_refused():
    with pytest.raises(ValueError, match="eval_every"):
        RLConfig(eval_every=-50)
    with pytest.raises(ValueError, match="multiple of frames_per_batch"):
        RLConfig(eval_every=75)
