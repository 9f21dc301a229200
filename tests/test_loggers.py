"""The run's TorchRL logger (``logger.kind``): what the csv and tensorboard loggers hold, read
back; a bad kind or a missing extra fails at load; the logger is in no stage's cache hash."""

import csv
import importlib.util
import math

import pytest
from omegaconf import OmegaConf

from steer_torchrl.loggers import LoggerConfig
from steer_torchrl.models import PaperCNN
from steer_torchrl.pipeline import RecipeError, graph, list_recipes, load_recipe, run_recipe
from steer_torchrl.pipeline.runner import _hash
from steer_torchrl.rl import RLConfig, rl

EventAccumulator = pytest.importorskip(
    "tensorboard.backend.event_processing.event_accumulator"
).EventAccumulator

RL_TINY = dict(frames=30, epoch_frames=10, frames_per_batch=10, checkpoint_frames=10,
               batch_size=4, learning_starts=10, utd=0.5, target_update_interval=5)  # fmt: skip


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, rel=1e-6, abs=1e-7)


def _csv_scalars(experiment_dir):
    """TorchRL's CSVLogger files: ``scalars/<name>.csv`` of ``step,value`` lines."""
    out = {}
    for path in sorted((experiment_dir / "scalars").glob("*.csv")):
        lines = [line.split(",") for line in path.read_text().splitlines()]
        out[path.stem] = [(int(s), float(v)) for s, v in lines]
    return out


def _tb_scalars(experiment_dir):
    acc = EventAccumulator(str(experiment_dir), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    scalars = {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}
    return scalars, acc.Tags()["images"]


def _assert_rows_logged(rows, logged, by):
    """Every column of metrics.csv but the step's, one point per row at step ``row[by]``."""
    assert set(logged) == set(rows[0]) - {by}
    for name, points in logged.items():
        assert [s for s, _ in points] == [int(r[by]) for r in rows], name
        for (_, value), row in zip(points, rows):
            assert _same(value, float(row[name])), (name, value, row[name])


def test_rl_epochs_go_to_the_csv_logger_as_to_metrics_csv(tmp_path):
    run_dir, out = tmp_path / "run", tmp_path / "run" / "rl" / "random"
    logger = LoggerConfig("csv", str(run_dir))
    cfg = RLConfig(arm="random", **RL_TINY)
    rl(cfg, out, reward=PaperCNN(head="reward"), progress=False, logger=logger)
    rows = _rows(out / "metrics.csv")
    assert [r["frames"] for r in rows] == ["10", "20", "30"]
    experiment = run_dir / "logs" / "rl" / "random"  # the arm's directory in the run
    _assert_rows_logged(rows, _csv_scalars(experiment), by="frames")
    # Finished: a rerun collects nothing and logs nothing.
    rl(cfg, out, reward=PaperCNN(head="reward"), progress=False, logger=logger)
    assert len(_csv_scalars(experiment)["avg_reward"]) == 3
    # Afresh (no checkpoint: new settings): the abandoned attempt's points go, not doubled.
    (out / "checkpoint.pt").unlink()
    rl(cfg, out, reward=PaperCNN(head="reward"), progress=False, logger=logger)
    assert [s for s, _ in _csv_scalars(experiment)["avg_reward"]] == [10, 20, 30]


def test_a_bad_logger_kind_fails_at_load():
    with pytest.raises(RecipeError, match="bad setting in 'logger': unknown logger kind 'bogus'"):
        load_recipe("quickstart", ["logger.kind=bogus"])
    assert load_recipe("quickstart", ["logger=tensorboard"]).logger.kind == "tensorboard"


def test_a_missing_extra_is_one_line_naming_it(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a)
    )
    with pytest.raises(RecipeError) as err:
        load_recipe("quickstart", ["logger=wandb"])
    msg = str(err.value)
    assert "\n" not in msg and "pip install 'steer-torchrl[wandb]'" in msg


@pytest.mark.parametrize("name", sorted(list_recipes()))
def test_no_stage_hash_depends_on_the_logger(name, tmp_path):
    hashes = {}
    for kind in ("csv", "tensorboard"):
        cfg = load_recipe(name, [f"logger.kind={kind}"])
        hashes[kind] = [_hash(cfg, node, {}, tmp_path) for node in graph(cfg)]
    assert hashes["csv"] == hashes["tensorboard"]
    # ...while a setting of a stage does change its hash (so the comparison can fail).
    cfg = load_recipe(name, ["seed=7"])
    assert [_hash(cfg, node, {}, tmp_path) for node in graph(cfg)] != hashes["csv"]


RUN_TINY = [
    "stages=[record_demos,imitation,record_reward,reward_induction,record_safety,safety,rl]",
    "record.demos_frames=160", "record.reward_frames=120", "record.safety_frames=120",
    "stage.imitation.epochs=2", "stage.reward.epochs=1", "stage.safety.epochs=1",
    "stage.imitation.block_len=30", "stage.reward.block_len=30", "stage.safety.block_len=30",
    "rl.arms=[random,il_safety]", "rl.frames=40", "rl.epoch_frames=20", "rl.frames_per_batch=10",
    "rl.checkpoint_frames=20", "rl.policy_eval_frames=10", "rl.learning_starts=10",
    "rl.batch_size=4", "rl.target_update_interval=5", "rl.p_reward_seconds=2",
    "rl.parallel_arms=2",  # each arm in its own spawned process, each making its own logger
    "report_video_steps=4",
]  # fmt: skip


@pytest.mark.slow
def test_a_run_logs_to_tensorboard_and_a_rerun_with_csv_is_cached(tmp_path):
    over = [*RUN_TINY, f"run_dir={tmp_path}"]
    quiet = dict(progress=False, log=lambda *_: None)
    first = run_recipe("quickstart", [*over, "logger=tensorboard"], **quiet)
    assert {v["status"] for v in first.values()} == {"ran"}
    logs = tmp_path / "logs"
    for stage in ("imitation", "reward_induction", "safety"):  # fit: step = epoch
        scalars, _ = _tb_scalars(logs / stage)
        _assert_rows_logged(_rows(tmp_path / stage / "metrics.csv"), scalars, by="epoch")
    for arm in ("random", "il_safety"):  # stage 5: step = frames
        scalars, _ = _tb_scalars(logs / "rl" / arm)
        rows = _rows(tmp_path / "rl" / arm / "metrics.csv")
        assert [r["frames"] for r in rows] == ["20", "40"]
        _assert_rows_logged(rows, scalars, by="frames")
    _, images = _tb_scalars(logs / "report")
    assert {"avg_reward", "sample_frames", "imitation_learning_curve"} <= set(images)
    saved = OmegaConf.load(tmp_path / "config.yaml")
    assert saved.logger.kind == "tensorboard"
    # Another logger changes where numbers go, not what any stage computes: nothing reruns.
    again = run_recipe("quickstart", [*over, "logger=csv"], **quiet)
    assert {v["status"] for v in again.values()} == {"cached"}
    assert not (logs / "imitation" / "scalars").exists()  # no csv logger was even made
