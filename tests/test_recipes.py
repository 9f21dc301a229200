"""Recipes by config name: resolution, validation, caching, --from, the run/list/show CLI."""

import json
import subprocess
import sys

import pytest
from conftest import TINY_SUPERVISED, cli_main

from steer_torchrl.cli import main
from steer_torchrl.errors import UserError
from steer_torchrl.pipeline import RecipeError, list_recipes, load_recipe, run_recipe
from steer_torchrl.rl import ARMS
from steer_torchrl.rl.collectors import BACKENDS

TINY = [
    "report=false",  # the report has its own test (test_report.py)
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
    for name in ("quickstart", "paper", "imitation", "rounds"):
        assert name in out


@pytest.mark.parametrize(
    "args, expect",
    [
        (
            ["run", "quickstrat"],
            "choose one of ['imitation', 'paper', 'paper_plus', 'quickstart', 'rounds']",
        ),
        (["run", "quickstart", "env.game.trak=county"], "allowed keys of env.game"),
        (
            ["run", "quickstart", "env.game.track=monza"],
            "choose one of ['county', 'imola', 'nurburgring']",
        ),
        (["run", "quickstart", "stage.imitation.epochs=many"], "stage.imitation.epochs"),
        (["show", "quickstart", "rl.conv_dtype=fp16"], "one of ['auto', 'bfloat16', 'float32']"),
        (["show", "paper", "record.tracks=[county,monza]"], "bad value for 'record.tracks'"),
        (["show", "quickstart", "rl.restart=crash"], "rl.restart must be one of"),
        (["run", "quickstart", "stages=[record_demos,fly]"], "unknown stage"),
        (["show", "nope"], "unknown recipe"),
        (["show", "rounds", "rl.arms=[random,il]"], "choose one of rl.arms"),
        (["show", "rounds", "stages=[record_demos,imitation]"], "repeats stages"),
    ],
)
def test_bad_recipe_or_override_is_one_line_and_exit_2(args, expect, capsys):
    code, _, err = cli_main(args, capsys)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and expect in lines[0], err


def test_the_command_itself_says_a_bad_recipe_in_one_line_and_exits_2():
    # The cases above run the CLI's main in this process; this one runs the console script's
    # module as a user would, in a process of its own: nothing else reaches stderr.
    res = subprocess.run(
        [sys.executable, "-m", "steer_torchrl.cli", "run", "quickstrat"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 2 and res.stdout == "", res.stderr
    assert res.stderr == (
        "steer-torchrl run: error: unknown recipe 'quickstrat'; choose one of "
        "['imitation', 'paper', 'paper_plus', 'quickstart', 'rounds']\n"
    )


# Settings only stage 5 reads, caught when the recipe loads. Each message
# names the choices from the table the stage itself reads.
BAD_STAGE_SETTINGS = [
    ("collector.backend=rya", f"collector backend must be one of {BACKENDS}, got 'rya'"),
    ("collector.num_collectors=0", "collector.num_collectors=0 is out of range"),
    ("rl.arms=[bogus]", f"arm must be one of {list(ARMS)}, got 'bogus'"),
    ("rl.frames=401", "frames=401 is not a multiple of frames_per_batch=50"),
    (
        "collector.ray_worker_resources={collector_node:0}",
        "collector.ray_worker_resources['collector_node']=0.0 is out of range: a custom "
        "resource's amount must be > 0",
    ),
]


def test_free_form_collector_mappings_take_the_plain_override():
    # Hydra's struct mode refused a new key in a mapping the user names ("not in struct"):
    # collector.ray_worker_resources and collector.ray_init take key={...} as documented.
    cfg = load_recipe("quickstart", ["collector=ray",
                                     "collector.ray_worker_resources={collector_node:1}",
                                     "collector.ray_init={namespace:x}"])  # fmt: skip
    assert dict(cfg.collector.ray_worker_resources) == {"collector_node": 1.0}
    assert dict(cfg.collector.ray_init) == {"namespace": "x"}


@pytest.mark.parametrize("override, expect", BAD_STAGE_SETTINGS)
def test_a_bad_stage_setting_fails_show_in_one_line_with_exit_2(override, expect, capsys):
    code, out, err = cli_main(["show", "quickstart", override], capsys)
    assert code == 2, err
    assert out == ""  # no config printed before the error
    lines = err.strip().splitlines()
    assert len(lines) == 1 and expect in lines[0], err


@pytest.mark.parametrize("override, expect", BAD_STAGE_SETTINGS)
def test_a_bad_stage_setting_fails_run_before_any_stage(override, expect, tmp_path, capsys):
    run_dir = tmp_path / "run"
    assert main(["run", "quickstart", f"run_dir={run_dir}", override, "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expect in err[0]
    assert not run_dir.exists()  # not even record_demos started


TORCHRL_CONFIGS_TOO = """
import json
from hydra import compose, initialize
from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf
from steer_torchrl.pipeline import list_recipes, load_recipe

def every_recipe():
    out = {n: OmegaConf.to_container(load_recipe(n), resolve=True) for n in list_recipes()}
    over = load_recipe("quickstart", ["collector=async", "logger=csv"])
    return out | {"quickstart+groups": OmegaConf.to_container(over, resolve=True)}

alone = every_recipe()
import torchrl.trainers.algorithms.configs  # registers collector/sync, collector/async, logger/csv
store = ConfigStore.instance().repo
clash = {"sync.yaml", "async.yaml"} <= set(store["collector"]) and "csv.yaml" in store["logger"]
together = every_recipe()
with initialize(version_base=None):  # TorchRL's own configs still compose after ours
    theirs = compose(overrides=["+collector=sync"]).collector._target_
print(json.dumps({"clash": clash, "same": alone == together, "theirs": theirs,
                  "async": together["quickstart+groups"]["collector"],
                  "leaked": "run_schema.yaml" in store}))
"""


def test_recipes_load_beside_torchrls_config_store():
    """TorchRL's configs register groups of our names; recipes must not see them."""
    res = subprocess.run(
        [sys.executable, "-c", TORCHRL_CONFIGS_TOO], capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["clash"]  # the names really collide, or this test proves nothing
    assert out["same"]  # every recipe resolves as it did before TorchRL's configs were imported
    assert out["async"]["backend"] == "async" and out["async"]["worker_threads"] == 1
    assert out["theirs"] == "torchrl.collectors.Collector" and not out["leaked"]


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
    # Another recording's budget is not the demonstrations': nothing reruns.
    other = [*over, "stage.imitation.lr=0.0005", "record.safety_frames=7", "record.reward_frames=9"]
    assert {v["status"] for v in run_recipe("quickstart", other, progress=False,
                                            log=lambda *_: None).values()} == {"cached"}  # fmt: skip
    with pytest.raises(RecipeError, match="not a stage"):
        run_recipe("quickstart", over, from_stage="safety", progress=False)


def test_dagger_policy_replaces_imitations_downstream(tmp_path):
    stages = "stages=[record_demos,imitation,dagger,evaluate_policy]"
    over = [*TINY, stages, "dagger.rounds=1", "dagger.frames=40", "dagger.epochs=1",
            f"run_dir={tmp_path}"]  # fmt: skip
    first = run_recipe("quickstart", over, progress=False, log=lambda *_: None)
    assert first["dagger"]["status"] == "ran" and (tmp_path / "dagger" / "policy.pt").exists()
    # evaluate_policy depends on DAgger's P: a DAgger setting reruns it, not imitation.
    changed = run_recipe("quickstart", [*over[:-1], "dagger.beta=0.5", over[-1]], progress=False,
                         log=lambda *_: None)  # fmt: skip
    assert changed["imitation"]["status"] == "cached"
    assert changed["dagger"]["status"] == "ran" and changed["evaluate_policy"]["status"] == "ran"
    # Without the dagger stage, the same run directory's imitation P is used again.
    plain = run_recipe("quickstart", [*TINY, f"run_dir={tmp_path}"], progress=False,
                       log=lambda *_: None)  # fmt: skip
    assert plain["evaluate_policy"]["status"] == "ran"


def test_missing_upstream_stage_is_named(tmp_path):
    with pytest.raises(RecipeError, match="add stage 'imitation'"):
        run_recipe("quickstart", [f"run_dir={tmp_path}", "stages=[record_reward]"], progress=False)


def _schemas():
    from steer_torchrl.loggers import LoggerConfig
    from steer_torchrl.pipeline import schema
    from steer_torchrl.rl import RLConfig
    from steer_torchrl.session import RecordConfig
    from steer_torchrl.stages.dagger import DAggerConfig
    from steer_torchrl.stages.fit import TrainConfig

    return [  # (recipe section schema, the stage's config, what the recipe sets elsewhere)
        (schema.RLSchema, RLConfig, {"arm", "env", "seed", "collector", "device"}),
        (schema.RecordSchema, RecordConfig, {"label_kmh", "beta", "lapses"}),
        (schema.DaggerSchema, DAggerConfig,
         {"imitation", "record", "seed", "eval_runs", "eval_seconds"}),
        (schema.TrainSchema, TrainConfig, {"seed", "device"}),
        (schema.LoggerSchema, LoggerConfig, {"run_dir"}),
    ]  # fmt: skip


@pytest.mark.parametrize("schema, config, elsewhere", _schemas())
def test_each_recipe_section_is_derived_from_its_stage_config(schema, config, elsewhere):
    import dataclasses

    def defaults(cls):
        out = {}
        for f in dataclasses.fields(cls):
            factory = f.default_factory
            out[f.name] = factory() if factory is not dataclasses.MISSING else f.default
        return out

    stage, section = defaults(config), defaults(schema)
    # rl.seed: stage 5's own seed, whose default (null) is the recipe's seed
    from steer_torchrl.pipeline.schema import RLSchema

    own = {"seed"} if schema is RLSchema else set()
    assert set(stage) - elsewhere <= set(section)  # every stage setting is a recipe key
    for name in set(stage) - elsewhere:
        assert section[name] == stage[name], name
    assert all(section[name] is None for name in own)
    assert not (elsewhere - own) & set(section)  # and nothing else set elsewhere is one twice


ROUNDS_TINY = [
    "report=false",
    "stages=[record_demos,imitation,record_reward,reward_induction,record_safety,safety,rl]",
    *TINY_SUPERVISED,
    "rl.arms=[il_safety]",
    "rl.frames=20",
    "rl.epoch_frames=20",
    "rl.frames_per_batch=10",
    "rl.checkpoint_frames=20",
    "rl.policy_eval_frames=10",
    "rl.learning_starts=10",
    "rl.batch_size=4",
    "rl.target_update_interval=5",
    "rl.p_reward_seconds=1",
]


def test_show_expands_the_rounds(capsys):
    assert main(["show", "rounds", "rounds=3"]) == 0
    out = capsys.readouterr().out
    for k in (2, 3):
        for stage in ("record_reward", "reward_induction", "rl"):
            assert f"round_{k}/{stage}" in out
    assert "reward_labels (rounds 1-3)" in out and "q (round 2)" in out
    assert "round_4" not in out


def test_two_rounds_label_the_agents_states_cache_and_rerun_from_a_round(tmp_path):
    from steer_torchrl.data import summarize
    from steer_torchrl.pipeline.report import rounds_section

    quiet = {"progress": False, "log": lambda *_: None}
    over = [*ROUNDS_TINY, f"run_dir={tmp_path}"]
    first = run_recipe("rounds", over, **quiet)
    assert {v["status"] for v in first.values()} == {"ran"}
    assert list(first)[-3:] == ["round_2/record_reward", "round_2/reward_induction", "round_2/rl"]
    r2 = tmp_path / "round_2"
    q2 = r2 / "rl" / "il_safety" / "q.pt"
    for path in (
        r2 / "record_reward" / "reward-labels.mcap",
        r2 / "reward_induction" / "reward.pt",
        q2,
    ):
        assert path.exists(), path
    # Round 2's labels were given while round 1's IL + Safety Q drove (the MCAP names it) ...
    assert summarize(r2 / "record_reward" / "reward-labels.mcap")["instructor"] == (
        "RewardLabeller watching rl/il_safety/q.pt"
    )
    assert first["round_2/record_reward"]["metrics"]["driver"] == "rl/il_safety/q.pt"
    assert (
        summarize(tmp_path / "record_reward" / "reward-labels.mcap")["instructor"]
        == "RewardLabeller"
    )
    # ... and round 2's R was trained on both rounds' labels.
    m = first["round_2/reward_induction"]["metrics"]
    assert m["union_samples"] == 120 + 120
    assert m["label_recordings"] == [
        str(tmp_path / "record_reward" / "reward-labels.mcap"),
        str(r2 / "record_reward" / "reward-labels.mcap"),
    ]
    assert (
        m["train_samples"] + m["val_samples"]
        > first["reward_induction"]["metrics"]["train_samples"]
        + first["reward_induction"]["metrics"]["val_samples"]
    )
    stage = json.loads((r2 / "rl" / "stage.json").read_text())
    assert stage["stage"] == "round_2/rl" and stage["status"] == "done"
    # The report has a row per round.
    table = "\n".join(rounds_section(tmp_path))
    assert "| 1 | `P (imitation)` | 120 |" in table and "| 2 | `rl/il_safety/q.pt` | 240 |" in table
    assert "IL + Safety: avg reward" in table

    mtime = q2.stat().st_mtime_ns
    again = run_recipe("rounds", over, **quiet)
    assert {v["status"] for v in again.values()} == {"cached"}
    assert q2.stat().st_mtime_ns == mtime  # no training

    redo = run_recipe("rounds", over, from_stage="round_2/reward_induction", **quiet)
    assert redo["rl"]["status"] == "cached" and redo["round_2/record_reward"]["status"] == "cached"
    assert redo["round_2/reward_induction"]["status"] == "ran"
    assert redo["round_2/rl"]["status"] == "ran"
    with pytest.raises(RecipeError, match="round_2/rl"):
        run_recipe("rounds", over, from_stage="round_3/rl", **quiet)


def test_record_tracks_make_one_file_per_track_each_split_on_its_own(tmp_path):
    from steer_torchrl.data import summarize
    from steer_torchrl.data.frames import FrameDataset
    from steer_torchrl.envs import EnvConfig
    from steer_torchrl.pipeline.paths import recordings
    from steer_torchrl.stages.fit import TrainConfig, split

    over = [*TINY, f"run_dir={tmp_path}", "stages=[record_demos,imitation]",
            "record.tracks=[county,imola]", "record.demos_frames=201"]  # fmt: skip
    run_recipe("quickstart", over, progress=False, log=lambda *_: None)
    files = recordings(tmp_path / "record_demos")
    assert [f.name for f in files] == ["demos-county.mcap", "demos-imola.mcap"]
    assert [summarize(f)["tracks"] for f in files] == [["county"], ["imola"]]
    assert [summarize(f)["samples"] for f in files] == [101, 100]  # 201 split evenly
    data = FrameDataset.from_recordings(files, EnvConfig())
    _, val = split(data, TrainConfig(block_len=40))
    per_file = data.meta["recording"][val].bincount(minlength=2)
    assert (per_file > 0).all()  # each track gives its own validation blocks
    # Back to one track: the other track's file is not read along.
    run_recipe("quickstart", [*over[:-2], "record.demos_frames=50"], progress=False,
               log=lambda *_: None)  # fmt: skip
    assert [f.name for f in recordings(tmp_path / "record_demos")] == ["demos.mcap"]


def test_a_stage_takes_given_recordings_validated_and_hashed_by_content(tmp_path):
    from steer_torchrl.session import record

    mine = tmp_path / "mine.mcap"
    record("demos", mine, frames=120, seed=5, progress=False)
    run_dir = tmp_path / "run"
    over = [*TINY, f"run_dir={run_dir}", "stages=[record_demos,imitation]",
            "record.demos_frames=0", f"record.demos_from=[{mine}]"]  # fmt: skip
    first = run_recipe("quickstart", over, progress=False, log=lambda *_: None)
    assert first["record_demos"]["metrics"]["samples"] == 120  # the given file alone
    assert (run_dir / "imitation" / "policy.pt").exists()
    assert [p.name for p in (run_dir / "record_demos").glob("*.mcap")] == ["given-0-mine.mcap"]
    again = run_recipe("quickstart", over, progress=False, log=lambda *_: None)
    assert again["record_demos"]["status"] == "cached"
    record("demos", mine, frames=130, seed=6, progress=False)  # same name, new content
    changed = run_recipe("quickstart", over, progress=False, log=lambda *_: None)
    assert changed["record_demos"]["status"] == "ran"
    assert changed["record_demos"]["metrics"]["samples"] == 130
    # Given and new together: both files are the stage's.
    both = run_recipe("quickstart", [*over, "record.demos_frames=60"], progress=False,
                      log=lambda *_: None)  # fmt: skip
    assert both["record_demos"]["metrics"]["samples"] == 190
    with pytest.raises(RecipeError, match=r"record.reward_from: .* is a 'demos' recording"):
        load_recipe("quickstart", [f"record.reward_from=[{mine}]"])
    with pytest.raises(RecipeError, match="record.demos_from"):
        load_recipe("quickstart", [f"record.demos_from=[{tmp_path / 'nope.mcap'}]"])


def _keyboard_file(path, frames=20, track="county"):
    """A recording made by the keyboard instructor (headless: no keys held, not paced)."""
    from steer_torchrl.instructors.keyboard import KeyboardInstructor
    from steer_torchrl.session import record

    person = KeyboardInstructor(mode="drive", realtime=False, scale=1)
    try:
        return record("demos", path, track=track, frames=frames, instructor=person, progress=False)
    finally:
        person.close()


@pytest.mark.parametrize(
    "over, message",
    [
        (["instructor.kind=mouse"], "bad value for 'instructor.kind': 'mouse'"),
        (["instructor=keyboard", "stages=[record_demos,imitation,dagger]"],
         "stage 'dagger' takes its corrections from the scripted instructor"),
        (["instructor=keyboard", "stages=[record_demos]", "instructor.scale=0"], "instructor.scale"),
    ],
)  # fmt: skip
def test_bad_instructor_settings_fail_at_load(over, message):
    with pytest.raises(RecipeError, match=message):
        load_recipe("quickstart", over)


def test_keyboard_sessions_are_the_recording_stages_with_a_budget():
    from steer_torchrl.pipeline import keyboard_sessions

    assert keyboard_sessions(load_recipe("quickstart")) == []
    stages = (
        "stages=[record_demos,imitation,record_reward,reward_induction,record_safety,safety,rl]"
    )
    cfg = load_recipe("rounds", ["instructor=keyboard", stages, "record.safety_frames=0"])
    assert keyboard_sessions(cfg) == ["record_demos", "record_reward", "round_2/record_reward"]


def test_a_keyboard_run_without_a_display_fails_before_stage_1(tmp_path):
    env = {k: v for k, v in __import__("os").environ.items()
           if k not in ("DISPLAY", "WAYLAND_DISPLAY", "SDL_VIDEODRIVER")}  # fmt: skip
    res = subprocess.run(
        [sys.executable, "-m", "steer_torchrl.cli", "run", "quickstart", "instructor=keyboard",
         "stages=[record_demos,imitation]", f"run_dir={tmp_path}"],
        env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert res.returncode == 2 and "needs a display" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not list(tmp_path.iterdir())


def test_a_persons_recording_is_never_replaced_by_a_scripted_stage(tmp_path):
    over = [f"run_dir={tmp_path}", "stages=[record_demos]", "record.demos_frames=20",
            "report=false"]  # fmt: skip
    mine = tmp_path / "record_demos" / "demos.mcap"
    _keyboard_file(mine)
    before = mine.read_bytes()
    with pytest.raises(UserError, match="was recorded at the keyboard"):
        run_recipe("quickstart", over, progress=False, log=lambda *_: None)
    assert mine.read_bytes() == before
    # Nor deleted as another setting's file (here: one file per track now).
    with pytest.raises(UserError, match="was recorded at the keyboard"):
        run_recipe("quickstart", [*over, "record.tracks=[county,imola]"], progress=False,
                   log=lambda *_: None)  # fmt: skip
    assert mine.read_bytes() == before


def test_a_session_continues_only_under_its_own_settings(tmp_path):
    over = [f"run_dir={tmp_path}", "stages=[record_demos]", "record.demos_frames=20",
            "report=false", "instructor=keyboard", "env.game.latency_ms=100"]  # fmt: skip
    mine = tmp_path / "record_demos" / "demos.mcap"
    _keyboard_file(mine, frames=12)  # recorded at latency 0, 12 of the 20
    with pytest.raises(UserError, match="recorded with other settings .game"):
        run_recipe("quickstart", over, progress=False, log=lambda *_: None)
    assert not (tmp_path / "record_demos" / "demos-part2.mcap").exists()
