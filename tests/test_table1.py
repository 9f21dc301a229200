"""tools/table1.py: the paper's periods scaled to a run, weighted epochs, t intervals over seeds."""

from __future__ import annotations

import csv
import math

import pytest

from tools.table1 import mean_ci, period_mean, periods, table

FIELDS = ["epoch", "frames", "accidents", "lane_fraction", "avg_reward",
          "reward_lane_balanced", "takeover_fraction", "policy_evaluation_fraction"]  # fmt: skip


def _write(root, arm, seed, accidents, pe_epochs=0):
    path = root / arm / f"seed{seed}" / "metrics.csv"
    path.parent.mkdir(parents=True)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, FIELDS)
        w.writeheader()
        for e, a in enumerate(accidents):
            w.writerow({"epoch": e, "frames": 750 * (e + 1), "accidents": a,
                        "lane_fraction": 0.5, "avg_reward": -0.1 * a,
                        "reward_lane_balanced": 0.8, "takeover_fraction": 0.0,
                        "policy_evaluation_fraction": 1.0 if e < pe_epochs else 0.0})  # fmt: skip


def test_the_papers_periods_scale_to_twenty_epochs():
    assert periods(20) == [(0, 0.5), (0.5, 2), (2, 6.5), (6.5, 20)]
    assert periods(120) == [(0, 3), (3, 12), (12, 39), (39, 120)]


def test_a_fractional_epoch_counts_with_its_overlap():
    rows = [{"accidents": a} for a in (10.0, 20.0, 30.0)]
    assert period_mean(rows, "accidents", 0, 0.5) == 10.0
    # half of epoch 0, all of epoch 1, half of epoch 2: (5 + 20 + 15) / 2
    assert period_mean(rows, "accidents", 0.5, 2.5) == pytest.approx(20.0)


def test_the_interval_is_students_t_over_seeds():
    m, h, n = mean_ci([1.0, 2.0, 3.0])
    assert (m, n) == (2.0, 3)
    assert h == pytest.approx(4.303 * 1.0 / math.sqrt(3), rel=1e-4)
    assert math.isnan(mean_ci([5.0])[1])


def test_table_says_where_the_ordering_holds(tmp_path):
    for seed in range(3):
        _write(tmp_path, "random", seed, [30 + seed] * 20)
        _write(tmp_path, "il", seed, [2] + [10 + seed] * 19, pe_epochs=1)
        # IL + Safety below IL late in the run only, and not at the start
        _write(tmp_path, "il_safety", seed, [2] + [10 + seed] * 6 + [3 + seed] * 13, pe_epochs=1)
    text = table(tmp_path)
    assert "| IL + Safety | 2.0 ± 0.0 |" in text  # P drove epoch 0 in both IL arms
    lines = [ln for ln in text.splitlines() if ln.startswith("- epochs")]
    assert lines[0].startswith("- epochs 0–0.5: does not hold")  # IL + Safety == IL
    assert lines[-1].startswith("- epochs 6.5–20: holds, intervals disjoint")
    assert "P alone, per epoch in any period (3 epochs of 750 frames)" in text  # il's, per seed


def test_compare_reads_each_runs_first_frames_only(tmp_path):
    from tools.compare import compare

    for seed in range(3):
        _write(tmp_path / "long", "il", seed, [1] * 6 + [50] * 14)  # 20 epochs
        _write(tmp_path / "short", "il", seed, [3 + seed] * 6)  # 6 epochs
    text = compare({"long": tmp_path / "long", "short": tmp_path / "short"}, ["il"], 4500, (1, 5),
                   metrics=(("accidents", "accidents", 1),))  # fmt: skip
    rows = [ln for ln in text.splitlines() if ln.startswith(("| long", "| short"))]
    assert rows[0] == "| long | IL | [0, 1, 2] | 1.0 ± 0.0 |"  # epochs 6+ are past 4 500 frames
    assert rows[1].startswith("| short | IL | [0, 1, 2] | 4.0 ± 2.5")  # 4.303 * 1 / sqrt(3)


EVAL_FIELDS = ["frames", "eval_runs", "eval_decisions", "eval_avg_reward", "eval_lane_fraction",
               "eval_accidents_per_1k", "eval_takeover_fraction", "eval_accidents_warned_fraction"]  # fmt: skip


def _write_eval(root, arm, seed, reward, lane, accidents):
    path = root / arm / f"seed{seed}" / "eval.csv"
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, EVAL_FIELDS)
        w.writeheader()
        for frames, r in ((7500, reward - 0.5), (15000, reward)):
            w.writerow({"frames": frames, "eval_runs": 2, "eval_decisions": 1200,
                        "eval_avg_reward": r, "eval_lane_fraction": lane,
                        "eval_accidents_per_1k": accidents, "eval_takeover_fraction": 0.1,
                        "eval_accidents_warned_fraction": 0.5})  # fmt: skip
    run = lambda i: {"decisions": 600, "accidents": i % 2, "mean_reward": 0.3 + 0.01 * i,  # noqa: E731
                     "in_designated_lane": 0.6 + 0.01 * i}  # fmt: skip
    p = {mode: {"p_runs": 10, "p_decisions": 6000, "runs_detail": [run(i) for i in range(10)]}
         for mode in ("greedy", "epsilon")}  # fmt: skip
    (path.parent / "p_eval.json").write_text(__import__("json").dumps(p))


@pytest.mark.parametrize("better", [True, False])
def test_evaluation_checks_the_agent_against_p(tmp_path, better):
    from tools.table1 import evaluation

    for seed in range(3):
        _write(tmp_path, "il_safety", seed, [0, 12 + seed] + [1] * 18, pe_epochs=1)
        reward = 0.6 + 0.01 * seed if better else 0.3 + 0.1 * seed
        _write_eval(tmp_path, "il_safety", seed, reward, 0.8 if better else 0.62, 0.5)
    text = evaluation(tmp_path)
    # P's R: runs 0.30 .. 0.39 (mean 0.345); its accidents: 5 in 6000 decisions
    assert "| P, greedy (10 starts) | | | 0.345 ± 0.022 |" in text
    assert ("**Past the teacher** (met)" in text) is better
    assert "| IL + Safety | 3 | 15000 |" in text  # the last evaluation, not the first
    # the first Q-driven epoch had 12-14 accidents in 750 frames: a collapse against P's 0.83 / 1k
    assert "**No collapse, IL + Safety** (not met)" in text
    assert (tmp_path / "evaluation.png").stat().st_size > 1000


def test_evaluation_adds_the_best_checkpoint_where_every_seed_has_one(tmp_path):
    import json

    from tools.table1 import evaluation

    for seed in range(3):
        _write(tmp_path, "il_safety", seed, [0, 1] + [1] * 18, pe_epochs=1)
        _write_eval(tmp_path, "il_safety", seed, 0.3, 0.6, 0.5)
    best = {"frames": 4500, "eval_runs": 10, "eval_decisions": 6000, "eval_avg_reward": 0.5,
            "eval_lane_fraction": 0.7, "eval_accidents_per_1k": 0.0,
            "eval_takeover_fraction": 0.0, "eval_accidents_warned_fraction": 0.0}  # fmt: skip
    for seed in range(2):  # one seed short: no row
        (tmp_path / "il_safety" / f"seed{seed}" / "eval_final_best.json").write_text(
            json.dumps(best)
        )
    assert "best by R" not in evaluation(tmp_path)
    (tmp_path / "il_safety" / "seed2" / "eval_final_best.json").write_text(json.dumps(best))
    text = evaluation(tmp_path)
    assert "| IL + Safety, best by R (`q_best.pt`) | 3 | 4500 | 0.500 ± 0.000 |" in text
    assert "Its `q_best.pt` (the best in-training evaluation by R): R 0.500 ± 0.000" in text


def test_pe_curve_sets_q_at_the_hand_off_against_ps_value(tmp_path):
    from tools.frozen_table import pe_curve

    path = tmp_path / "utd4" / "il_safety" / "seed0" / "metrics.csv"
    path.parent.mkdir(parents=True)
    fields = ["epoch", "frames", "accidents", "avg_reward", "avg_action_value", "updates",
              "q_p_agreement", "policy_evaluation_fraction"]  # fmt: skip
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fields)
        w.writeheader()
        w.writerow(dict(zip(fields, [0, 750, 0, 0.5, 2.5, 3000, 0.8, 1.0], strict=True)))
        w.writerow(dict(zip(fields, [1, 1500, 2, 0.3, 4.0, 3187, 0.9, 0.0], strict=True)))
    # P's value in its epoch: 0.5 / (1 - 0.9) = 5; Q reached half of it
    assert "| utd4 | IL + Safety | 0 | 3000 | 2.50 | 5.00 | 0.50 | 0.80 → 0.90 | 2 |" in pe_curve(
        tmp_path
    )


def test_the_screen_table_reads_each_runs_final_q_and_only_the_seeds_asked(tmp_path):
    import json

    from tools.frozen_table import table as screen_table

    for setting, rewards in (("base", [0.1, 0.2, 0.3, 0.9]), ("cand", [0.4, 0.5, 0.6])):
        for seed, r in enumerate(rewards):
            run = tmp_path / setting / "il_safety" / f"seed{seed}"
            run.mkdir(parents=True)
            (run / "eval.csv").write_text(
                "frames,train_seconds,eval_avg_reward,eval_lane_fraction,eval_accidents_per_1k,"
                f"eval_takeover_fraction\n6000,90,{r - 1},0.1,9.0,0.0\n"
            )
            final = {"frames": 6000, "eval_avg_reward": r, "eval_lane_fraction": 0.6,
                     "eval_accidents_per_1k": 0.0, "eval_takeover_fraction": 0.0}  # fmt: skip
            (run / "eval_final.json").write_text(json.dumps(final))
    text = screen_table(tmp_path, final=True, seeds={0, 1, 2})
    assert "final Q on P's fixed starts" in text
    # the base's seed 3 (0.9) is left out, and the in-training rows (r - 1) are not read
    assert "| base | IL + Safety | 3 | 6000 | 90 | 0.200 ± 0.248 |" in text
    assert "| cand | IL + Safety | 3 | 6000 | 90 | 0.500 ± 0.248 |" in text
    assert "| base | IL + Safety | 4 |" in screen_table(tmp_path, final=True)
    # paired with the base on the seeds both ran: 0.3 more on each, lane the same
    paired = screen_table(tmp_path, final=True, baseline="base")
    assert "| cand | IL + Safety | 3 | 0.300 ± 0.000 | 0.000 ± 0.000 | no |" in paired


def test_exact_poisson_intervals_are_garwoods():
    from tools.table1 import poisson_interval

    # the tabulated exact 95% limits of a Poisson mean (chi-square quantiles / 2)
    for k, lo, hi in ((0, 0.0, 3.689), (1, 0.0253, 5.572), (5, 1.623, 11.668), (10, 4.795, 18.390)):
        got = poisson_interval(k)
        assert got == pytest.approx((lo, hi), abs=1e-3)


def test_a_lower_rate_is_the_conditional_binomial():
    from tools.table1 import rate_below_p

    assert rate_below_p(0, 35, 5, 35) == pytest.approx(1 / 32)  # all 5 events in arm 2
    assert rate_below_p(5, 1, 5, 1) == pytest.approx(638 / 1024)  # P(K <= 5), K ~ B(10, 1/2)
    assert rate_below_p(0, 1, 0, 1) == 1.0  # no event: nothing to tell


def test_safety_that_prevents_pools_the_counts_beside_the_t_check(tmp_path):
    from tools.table1 import evaluation

    for seed in range(5):
        # IL: one accident in epoch 3 of 3 seeds; IL + Safety: none. Every t interval of
        # IL + Safety is [0, 0]; the pooled counts give it an exact interval of its own.
        _write(tmp_path, "il", seed, [0, 0, 0, 1 if seed < 3 else 0] + [0] * 4, pe_epochs=1)
        _write(tmp_path, "il_safety", seed, [0] * 8, pe_epochs=1)
        for arm in ("il", "il_safety"):
            _write_eval(tmp_path, arm, seed, 0.5, 0.7, 0.0)
    text = evaluation(tmp_path)
    assert "**Safety that prevents, IL** (not met)" in text
    line = next(ln for ln in text.splitlines() if "every epoch after the hand-off" in ln)
    # 0 in 35 epochs: 0-3.689/35; 3 in 35: 0.619/35-8.767/35; p = (1/2)^3
    assert (
        "IL + Safety 0 accidents in 35 epochs (0.00 an epoch, exact Poisson 95% 0.00–0.11)" in line
    )
    assert "IL's 3 in 35 (0.09, 0.02–0.25); disjoint: False" in line
    assert "p of a lower rate: 0.125." in line
    assert "the last period's whole epochs (3 on): IL + Safety 0 accidents in 25 epochs" in text
