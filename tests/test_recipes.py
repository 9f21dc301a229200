"""Recipes by config name: resolution, validation, caching, --from, the run/list/show CLI."""

import subprocess
import sys

import pytest

from steer_torchrl.cli import main
from steer_torchrl.recipes import RecipeError, list_recipes, load_recipe, run_recipe

TINY = [
    "stages=[record_demos,imitation,evaluate_policy]",
    "record.demos_frames=200",
    "stage.imitation.epochs=1",
    "stage.imitation.block_len=40",
    "stage.eval_seconds=3",
    "stage.eval_runs=1",
]


@pytest.mark.parametrize("name", sorted(list_recipes()))
def test_every_recipe_resolves(name, capsys):
    cfg = load_recipe(name)
    assert cfg.stages and cfg.description
    assert main(["show", name]) == 0
    assert "stage graph" in capsys.readouterr().out


def test_list_names_every_recipe(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for name in ("quickstart", "paper", "imitation"):
        assert name in out


@pytest.mark.parametrize(
    "args, expect",
    [
        (["run", "quickstrat"], "choose one of ['imitation', 'paper', 'quickstart']"),
        (["run", "quickstart", "env.game.trak=county"], "allowed keys of env.game"),
        (
            ["run", "quickstart", "env.game.track=monza"],
            "choose one of ['county', 'imola', 'nurburgring']",
        ),
        (["run", "quickstart", "stage.imitation.epochs=many"], "stage.imitation.epochs"),
        (["run", "quickstart", "stages=[record_demos,fly]"], "unknown stage"),
        (["show", "nope"], "unknown recipe"),
    ],
)
def test_bad_recipe_or_override_is_one_line_and_exit_2(args, expect):
    res = subprocess.run(
        [sys.executable, "-m", "steer_torchrl.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and expect in lines[0], res.stderr


def test_rerun_is_cached_and_from_reruns_downstream(tmp_path):
    over = [*TINY, f"run_dir={tmp_path}"]
    first = run_recipe("quickstart", over, progress=False, log=lambda *_: None)
    assert {v["status"] for v in first.values()} == {"ran"}
    (tmp_path / "config.yaml").exists()
    mtime = (tmp_path / "imitation" / "policy.pt").stat().st_mtime_ns
    again = run_recipe("quickstart", over, progress=False, log=lambda *_: None)
    assert {v["status"] for v in again.values()} == {"cached"}
    assert (tmp_path / "imitation" / "policy.pt").stat().st_mtime_ns == mtime  # no training
    redo = run_recipe(
        "quickstart", over, from_stage="imitation", progress=False, log=lambda *_: None
    )
    assert redo["record_demos"]["status"] == "cached"
    assert redo["imitation"]["status"] == "ran" and redo["evaluate_policy"]["status"] == "ran"
    # A changed setting reruns that stage and what depends on it, not what came before.
    changed = run_recipe(
        "quickstart", [*over, "stage.imitation.lr=0.0005"], progress=False, log=lambda *_: None
    )
    assert changed["record_demos"]["status"] == "cached"
    assert changed["imitation"]["status"] == "ran" and changed["evaluate_policy"]["status"] == "ran"
    with pytest.raises(RecipeError, match="not a stage"):
        run_recipe("quickstart", over, from_stage="safety", progress=False)


def test_missing_upstream_stage_is_named(tmp_path):
    with pytest.raises(RecipeError, match="add stage 'imitation'"):
        run_recipe("quickstart", [f"run_dir={tmp_path}", "stages=[record_reward]"], progress=False)


def test_rl_schema_mirrors_the_rl_stage_config():
    import dataclasses

    from steer_torchrl.recipes import RLSchema
    from steer_torchrl.stages.rl import RLConfig

    stage = {f.name: f.default for f in dataclasses.fields(RLConfig)}
    schema = {f.name: f.default for f in dataclasses.fields(RLSchema)}
    for name in set(stage) - {"arm", "env", "seed"}:
        assert schema[name] == stage[name], name
