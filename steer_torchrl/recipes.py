"""Recipes: the stage graph, run by config name, with artifacts, caching and resume.

A recipe is a YAML file composed by Hydra from config groups (``env``, ``model``, ``stage``,
``instructor``, ``collector``, ``logger``) and validated against :class:`RunSchema` (a
structured config: a typo in a key or a wrong type is an error naming the key). The built-in
recipes and groups ship inside the package, in ``steer_torchrl/conf/`` (Hydra's usual layout:
recipes at the top, one directory per group), found with :mod:`importlib.resources`. A user's
own directories, laid out the same way, come first: ``--recipes DIR`` on the command line, or
``STEER_TORCHRL_RECIPES`` (directories separated by ``os.pathsep``). Their recipes join (or
shadow, by name) the built-in ones, and their group files (``DIR/collector/mine.yaml``) are
selectable from any recipe (``collector=mine``); a recipe's own directory is searched first
for its groups.

A recipe's ``stages`` list is the graph: each stage reads the artifacts of the stages it
depends on and writes its own into ``<run_dir>/<stage>/``.

A stage whose settings and inputs are unchanged is not run again: its ``stage.json`` holds a
content hash of both. ``--from STAGE`` reruns that stage and everything after it; an
interrupted run resumes at the first unfinished stage (the supervised stages also resume
inside, from their last epoch).

``rounds: N`` repeats stages 3 and 5 (``record_reward``, ``reward_induction``, ``rl``) after
the recipe's stages, as ``round_2/record_reward`` ... ``round_N/rl`` (see
:mod:`steer_torchrl.stage_graph`): each round's labels are gathered while the previous round's
agent (arm ``rounds_arm``) drives. These are stages like the others: cached by a hash that
includes the previous round's, and named so by ``--from``.

Examples:
    >>> from steer_torchrl.recipes import list_recipes, load_recipe
    >>> "quickstart" in list_recipes()
    True
    >>> cfg = load_recipe("quickstart", ["env.game.track=imola"])
    >>> cfg.env.game.track
    'imola'
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import importlib.resources
import json
import os
import threading
import time
import types
import typing
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Optional

from omegaconf import DictConfig, OmegaConf

from steer_torchrl.atomic import write_json
from steer_torchrl.envs.make_env import EnvConfig
from steer_torchrl.errors import UserError
from steer_torchrl.models.cnn import CNNConfig
from steer_torchrl.ranges import RangeError, check_ranges, ranged, ranged_as
from steer_torchrl.rl.collectors import CollectorConfig
from steer_torchrl.stage_graph import (
    ARTIFACTS,
    ROUND_STAGES,
    STAGE_OF,
    STAGES,
    Node,
    expand,
    round_name,
)
from steer_torchrl.stages.reward_induction import RewardConfig
from steer_torchrl.stages.safety import SafetyConfig
from steer_torchrl.training import TrainConfig

#: A user's recipe directories (``os.pathsep``-separated), searched before the built-in ones.
RECIPES_ENV_VAR = "STEER_TORCHRL_RECIPES"

__all__ = [
    "RECIPES_ENV_VAR",
    "RecipeError",
    "RunSchema",
    "STAGES",
    "graph",
    "list_recipes",
    "load_recipe",
    "recipe_paths",
    "run_recipe",
    "search_dirs",
]


class RecipeError(UserError, ValueError):
    """A recipe or override the user can fix; one line naming the problem and the valid names."""


def schema_of(
    cls: type,
    name: str,
    doc: str,
    exclude: Sequence[str] = (),
    extra: Sequence[tuple[str, Any, Any]] = (),
) -> type:
    """A recipe section's structured-config schema, derived from a stage's own dataclass.

    ``cls``'s fields and defaults, less ``exclude`` (what the recipe sets elsewhere), after
    ``extra`` (``(name, type, dataclasses.field(...))``: the recipe's own settings of that
    section). Derived, so the recipe's keys and the stage's config cannot drift; OmegaConf
    needs real types, not the string annotations of a ``from __future__ import annotations``
    module, and ``Optional[X]`` rather than ``X | None``.
    """
    hints = typing.get_type_hints(cls)
    fields: list[tuple[str, Any, Any]] = list(extra)
    for f in dataclasses.fields(cls):
        if f.name in exclude:
            continue
        tp = hints[f.name]
        if isinstance(tp, types.UnionType):
            tp = typing.Union[tp.__args__]  # noqa: UP007
        # The metadata travels with the field: its range (steer_torchrl.ranges) is checked
        # on the recipe's key when the recipe loads.
        if f.default_factory is not dataclasses.MISSING:
            default = dataclasses.field(default_factory=f.default_factory, metadata=f.metadata)
        else:
            default = dataclasses.field(default=f.default, metadata=f.metadata)
        fields.append((f.name, tp, default))
    schema = dataclasses.make_dataclass(name, fields)
    schema.__doc__ = doc
    return schema


def _record_schema() -> type:
    from steer_torchrl.record import RecordConfig

    def files():
        return dataclasses.field(default_factory=list)

    return schema_of(
        RecordConfig,
        "RecordSchema",
        """What the scripted instructors record (paper: ~70 000 demos, ~30 000 reward labels).

    :class:`~steer_torchrl.record.RecordConfig`'s fields, less ``label_kmh`` (the env's
    ``cruise_kmh``) and ``beta`` (``dagger.beta``), after the recipe's own:

    ``tracks``: where demonstrations and safety data are recorded, the frames split evenly
    (paper: Black Cat County, Imola and Nurburgring); empty = ``env.game.track`` alone. Reward
    labels are taken on ``env.game.track``, the track of stage 5. ``*_from``: existing
    recordings (e.g. made at the keyboard) a stage takes instead of, or beside, what it
    records: ``demos_frames=0 'demos_from=[me.mcap]'`` trains on a person's demonstrations.
    ``*_frames``: each recording stage's budget.
    """,
        exclude=("label_kmh", "beta"),
        extra=[
            ("tracks", list[str], files()),
            ("demos_from", list[str], files()),
            ("reward_from", list[str], files()),
            ("safety_from", list[str], files()),
            ("demos_frames", int, ranged(3000, ge=0, what="frames to record")),
            ("reward_frames", int, ranged(2000, ge=0, what="frames to record")),
            ("safety_frames", int, ranged(2000, ge=0, what="frames to record")),
        ],
    )


def _dagger_schema() -> type:
    from steer_torchrl.stages.dagger import DAggerConfig

    return schema_of(
        DAggerConfig,
        "DaggerSchema",
        """DAgger after imitation (stage ``dagger``): P drives, the instructor's keys correct it.

    :class:`~steer_torchrl.stages.dagger.DAggerConfig`'s settings of the rounds; retraining
    uses ``stage.imitation`` with ``epochs`` epochs (warm-started from the last P with
    ``warm_start``), the instructor ``record``, the seed the recipe's.
    """,
        exclude=("imitation", "record", "seed", "eval_runs", "eval_seconds"),
        extra=[("epochs", int, ranged_as(TrainConfig, "epochs", 3))],
    )


RecordSchema = _record_schema()
DaggerSchema = _dagger_schema()
TrainSchema = schema_of(
    TrainConfig,
    "TrainSchema",
    """A supervised stage's optimisation: :class:`~steer_torchrl.training.TrainConfig`'s fields,
    less the seed and the device (the recipe's ``seed`` and ``device``).""",
    exclude=("seed", "device"),
)


@dataclasses.dataclass
class ModelSchema:
    """The paper's CNN's free settings (the layer sizes are the paper's)."""

    dropout: float = ranged_as(CNNConfig, "dropout", 0.2)


@dataclasses.dataclass
class StageSchema:
    """Optimisation of each supervised stage."""

    unsupervised: TrainSchema = dataclasses.field(
        default_factory=lambda: TrainSchema(epochs=2, select="neg_loss")
    )
    imitation: TrainSchema = dataclasses.field(
        default_factory=lambda: TrainSchema(epochs=4, lr=2e-3)
    )
    reward: TrainSchema = dataclasses.field(default_factory=lambda: TrainSchema(epochs=4, lr=2e-3))
    safety: TrainSchema = dataclasses.field(default_factory=lambda: TrainSchema(epochs=4, lr=2e-3))
    use_encoder: bool = False
    reward_ablation_fraction: float = ranged_as(RewardConfig, "data_fraction", 0.2)
    unsafe_recall: float = ranged_as(SafetyConfig, "unsafe_recall", 0.95)
    required_accuracy: float = ranged_as(SafetyConfig, "required_accuracy", 0.9)
    #: P's evaluation (stage ``evaluate_policy``): game seconds per run, and runs
    eval_seconds: float = ranged(60.0, gt=0.0, what="game seconds per evaluation run")
    eval_runs: int = ranged(2, ge=1, what="evaluation runs")


@dataclasses.dataclass
class InstructorSchema:
    """Who teaches: the scripted stand-ins (``scripted``) or a person (``keyboard``).

    With ``keyboard`` every recording stage is a session with a person in a window, in the
    paper's order (demonstrations, reward labels while P drives, safety labels), each with
    its ``record.*_frames`` budget; a session ended early keeps its file and a rerun records
    only the remainder. ``scale``: the game's screen in the window, as a multiple.
    """

    kind: str = "scripted"
    scale: int = ranged(2, ge=1, what="the window's scale")


def _logger_schema() -> type:
    from steer_torchrl.loggers import LoggerConfig

    return schema_of(
        LoggerConfig,
        "LoggerSchema",
        """The TorchRL logger the stages also log to (``metrics.csv`` is always written): a kind of
    :data:`steer_torchrl.loggers.LOGGERS` (``csv``, ``tensorboard``, ``wandb``, ``mlflow``);
    :class:`~steer_torchrl.loggers.LoggerConfig`'s fields less ``run_dir`` (the run's); in no
    cache hash.""",
        exclude=("run_dir",),
    )


LoggerSchema = _logger_schema()


def _rl_schema() -> type:
    from steer_torchrl.rl import ARMS, RLConfig

    return schema_of(
        RLConfig,
        "RLSchema",
        """Stage 5 in a recipe: :class:`~steer_torchrl.rl.RLConfig`'s fields and defaults (the
    arm, env, seed and collector come from the recipe), after which arms to run, the arm
    repeated with the 20%-label reward, how long P drives to measure its own average reward,
    and how many arms train side by side (one process each, ``rl.threads`` torch threads).
    """,
        exclude=("arm", "env", "seed", "collector", "device"),
        extra=[
            ("arms", list[str], dataclasses.field(default_factory=lambda: list(ARMS))),
            ("ablation_arm", Optional[str], dataclasses.field(default=None)),  # noqa: UP045
            ("p_reward_seconds", float, ranged(60.0, gt=0.0, what="seconds P drives")),
            ("parallel_arms", int, ranged(1, ge=1, what="arms trained side by side")),
        ],
    )


RLSchema = _rl_schema()


@dataclasses.dataclass
class RunSchema:
    """A recipe, resolved: the stage graph and every setting it uses."""

    name: str = ""
    description: str = ""
    run_dir: str = ""
    seed: int = 0
    #: where the networks train and act (``auto``: the GPU where there is one; ``cpu``, ``cuda``)
    device: str = "auto"
    stages: list[str] = dataclasses.field(default_factory=list)
    #: times stages 3 and 5 run: rounds 2.. label the states the previous round's agent visits
    rounds: int = ranged(1, ge=1, what="rounds of stages 3 and 5")
    #: whose Q drives while the instructor labels in rounds 2..; one of ``rl.arms``
    rounds_arm: str = "il_safety"
    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    record: RecordSchema = dataclasses.field(default_factory=RecordSchema)
    dagger: DaggerSchema = dataclasses.field(default_factory=DaggerSchema)
    model: ModelSchema = dataclasses.field(default_factory=ModelSchema)
    stage: StageSchema = dataclasses.field(default_factory=StageSchema)
    instructor: InstructorSchema = dataclasses.field(default_factory=InstructorSchema)
    collector: CollectorConfig = dataclasses.field(default_factory=CollectorConfig)
    logger: LoggerSchema = dataclasses.field(default_factory=LoggerSchema)
    rl: RLSchema = dataclasses.field(default_factory=RLSchema)
    #: write ``<run_dir>/report/report.md`` once the stages are done (when a stage ran or there
    #: is none yet); ``steer-torchrl report RUN_DIR`` writes it by hand
    report: bool = True
    #: decisions in the report's MP4 of the trained agent
    report_video_steps: int = ranged(300, ge=1, what="decisions in the report's MP4")


def builtin_conf_dir() -> Path:
    """The recipes and config groups shipped in the package: ``steer_torchrl/conf``."""
    conf = importlib.resources.files("steer_torchrl") / "conf"
    if not isinstance(conf, Path) or not conf.is_dir():  # e.g. imported from a zip file
        raise RecipeError(
            f"steer-torchrl's built-in recipes are not on the file system ({conf}); "
            "install the wheel with pip instead of importing the package from an archive"
        )
    return conf


def search_dirs(extra: Sequence[str | Path] = ()) -> list[Path]:
    """Where recipes and config groups are looked up, first match first: ``extra`` (the
    CLI's ``--recipes DIR``), then ``$STEER_TORCHRL_RECIPES``, then the built-in ones."""
    env = [d for d in os.environ.get(RECIPES_ENV_VAR, "").split(os.pathsep) if d]
    dirs = [(Path(d), "--recipes") for d in extra] + [(Path(d), f"${RECIPES_ENV_VAR}") for d in env]
    for d, source in dirs:
        if not d.is_dir():
            raise RecipeError(
                f"recipe directory {str(d)!r} (from {source}) is not a directory; give one that "
                "holds recipe YAMLs"
            )
    out: list[Path] = []
    for d in [d.resolve() for d, _ in dirs] + [builtin_conf_dir()]:
        if d not in out:
            out.append(d)
    return out


def recipe_paths(extra: Sequence[str | Path] = ()) -> dict[str, Path]:
    """Recipe name -> its YAML file; a name in an earlier directory shadows a later one."""
    out: dict[str, Path] = {}
    for d in search_dirs(extra):
        for path in sorted(d.glob("*.yaml")):
            out.setdefault(path.stem, path)
    return dict(sorted(out.items()))


def list_recipes(extra: Sequence[str | Path] = ()) -> dict[str, str]:
    """Recipe name -> its one-line description (``extra``: more recipe directories)."""
    return {
        name: str(OmegaConf.load(path).get("description", ""))
        for name, path in recipe_paths(extra).items()
    }


def _explain(err: Exception, overrides: Sequence[str]) -> str:
    cause = err
    while cause.__cause__ is not None:
        cause = cause.__cause__
    msg = str(cause).splitlines()[0]
    key = getattr(cause, "full_key", None)
    if key and ("not in struct" in msg or "not in '" in msg):
        parent = key.rsplit(".", 1)[0] if "." in key else ""
        node = OmegaConf.structured(RunSchema)
        node = OmegaConf.select(node, parent) if parent else node
        allowed = sorted(node.keys()) if isinstance(node, DictConfig) else []
        return f"unknown key {key!r}; allowed keys{' of ' + parent if parent else ''}: {allowed}"
    if key:
        return f"bad value for {key!r}: {msg}"
    return msg


_STORE_LOCK = threading.Lock()


@contextlib.contextmanager
def _recipe_config_store() -> Iterator[None]:
    """Hydra's ConfigStore as a recipe is composed: Hydra's own entries and ``run_schema`` only.

    Why: Hydra validates every config file against the ConfigStore entry of the same group and
    name ("automatic schema matching", deprecated since Hydra 1.1, still on in 1.3), and the
    store is one per process. Importing ``torchrl.trainers.algorithms.configs`` registers
    ``collector/sync``, ``collector/async``, ``logger/csv``, ``model/...``, ``env/...``, so
    ``collector/sync.yaml`` was checked against TorchRL's collector schema ("unknown key
    'worker_threads'"). Namespacing our groups (``steer_torchrl/collector@collector``) would
    change every override users type (``collector=async``) and only dodge today's names: the
    next package to register a ``logger/tensorboard`` or an ``env/county`` would break a recipe
    again. Composing from our own files alone, against a store that holds Hydra's configs (the
    ``hydra`` group: job, launcher, sweeper) and our schema, makes a recipe depend on nothing
    else the process imported. The process's store is put back afterwards: TorchRL's entries
    stay as they were, and ours never enters it.
    """
    from hydra.conf import HydraConf  # noqa: F401 -- registers Hydra's own entries first
    from hydra.core.config_store import ConfigStore

    store = ConfigStore.instance()
    with _STORE_LOCK:
        saved = store.repo
        # The ``hydra`` group is shared, not copied: a plugin that registers while Hydra
        # composes lands in the process's store.
        store.repo = {k: v for k, v in saved.items() if k == "hydra" or k.startswith("_dummy")}
        store.store(name="run_schema", node=RunSchema)
        try:
            yield
        finally:
            store.repo = saved


def load_recipe(
    name: str, overrides: Sequence[str] = (), recipe_dirs: Sequence[str | Path] = ()
) -> DictConfig:
    """Compose recipe ``name`` with Hydra overrides and validate it against :class:`RunSchema`.

    ``recipe_dirs``: more directories of recipes and config groups, searched first.
    """
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    recipes = recipe_paths(recipe_dirs)
    if name not in recipes:
        raise RecipeError(f"unknown recipe {name!r}; choose one of {sorted(recipes)}")
    main = recipes[name].parent
    # Group files: the recipe's own directory first (Hydra's main config directory), then the
    # others in search_dirs' order, the built-in ones last. So a built-in recipe keeps its
    # built-in groups, and a user's group file of a new name is there for any recipe.
    search = ",".join(f"'file://{d}'" for d in search_dirs(recipe_dirs) if d != main)
    GlobalHydra.instance().clear()
    try:
        with _recipe_config_store(), initialize_config_dir(str(main), version_base=None):
            cfg = compose(name, overrides=[*overrides, f"hydra.searchpath=[{search}]"])
    except Exception as err:  # Hydra wraps OmegaConf's validation errors
        raise RecipeError(f"recipe {name!r}: {_explain(err, overrides)}") from None
    finally:
        GlobalHydra.instance().clear()
    schema = OmegaConf.structured(RunSchema)
    unknown = _unknown_keys(OmegaConf.to_container(cfg), OmegaConf.to_container(schema))
    if unknown:
        key = unknown[0]
        parent = key.rsplit(".", 1)[0] if "." in key else ""
        node = OmegaConf.select(schema, parent) if parent else schema
        raise RecipeError(
            f"recipe {name!r}: unknown key {key!r}; allowed keys{' of ' + parent if parent else ''}: {sorted(node.keys())}"
        )
    try:
        cfg = OmegaConf.merge(schema, cfg)
    except Exception as err:
        raise RecipeError(f"recipe {name!r}: {_explain(err, overrides)}") from None
    try:  # every field's declared range, on the recipe's keys, before any other check
        check_ranges(cfg)
    except RangeError as err:
        raise RecipeError(f"recipe {name!r}: {err}") from None
    cfg.name = cfg.name or name
    unknown = [s for s in cfg.stages if s not in STAGES]
    if unknown:
        raise RecipeError(f"recipe {name!r}: unknown stage(s) {unknown}; stages are {list(STAGES)}")
    _check_rounds(name, cfg)
    from steer_torchrl.game import TRACK_SPECS

    for key, tracks in (
        ("env.game.track", [cfg.env.game.track]),
        ("record.tracks", cfg.record.tracks),
    ):
        for track in tracks:
            if track not in TRACK_SPECS:
                raise RecipeError(
                    f"bad value for {key!r}: {track!r}; choose one of {sorted(TRACK_SPECS)}"
                )
    _check_recordings_from(name, cfg)
    _check_instructor(name, cfg)
    from steer_torchrl.devices import DeviceError, check_device

    try:  # the top-level key, before the sections that take it up report it as theirs
        check_device(cfg.device)
    except DeviceError as err:
        raise RecipeError(f"recipe {name!r}: bad setting in 'device': {err}") from None
    for section, build in stage_configs(cfg).items():
        try:
            build()
        except (ValueError, KeyError, TypeError) as err:
            msg = err.args[0] if isinstance(err, KeyError) and err.args else str(err)
            raise RecipeError(f"recipe {name!r}: bad setting in {section}: {msg}") from None
    from steer_torchrl.devices import resolve_device
    from steer_torchrl.models.precision import resolve_conv_dtype

    # rl.conv_dtype=auto resolved once, here: the run's config.yaml and stage 5's cache key
    # hold the precision it actually runs in (a machine that resolves otherwise reruns it).
    cfg.rl.conv_dtype = resolve_conv_dtype(cfg.rl.conv_dtype)
    cfg.device = str(resolve_device(cfg.device))  # likewise: the device it runs on
    return cfg


def rl_configs(cfg: DictConfig) -> dict[str, Any]:
    """Stage 5's :class:`~steer_torchrl.rl.RLConfig` for each arm a recipe trains
    (``rl.arms``, then ``rl.ablation_arm``), built as the stage builds them."""
    from steer_torchrl.stage_graph import rl_config

    arms = list(cfg.rl.arms) + ([cfg.rl.ablation_arm] if cfg.rl.ablation_arm else [])
    return {arm: rl_config(cfg, arm) for arm in arms}


def stage_configs(cfg: DictConfig) -> dict[str, Any]:
    """Config section -> a call building the configs the stages build from it.

    They are the stages' own dataclasses, built with the stage graph's helpers (``_env``,
    ``train_of``, ``cnn_of``, ``record_config_of``): their ``__post_init__`` checks the values, and fixed choices come from one table each (the
    collector's ``BACKENDS``, the RL stage's ``ARMS``, the CNN's ``CONV_DTYPES``, the loggers'
    ``LOGGERS``), so nothing
    here repeats a check. :func:`load_recipe` calls every one, so a bad setting fails when
    the recipe loads rather than days later when its stage starts. Every section is built
    whether or not the recipe runs its stage: a bad value is a mistake either way.
    """
    from steer_torchrl.loggers import LoggerConfig
    from steer_torchrl.rl.collectors import CollectorConfig
    from steer_torchrl.stages import ImitationConfig, RewardConfig, SafetyConfig
    from steer_torchrl.stages import UnsupervisedConfig as Unsupervised
    from steer_torchrl.stages.dagger import dagger_config_of
    from steer_torchrl.stages.node import cnn_of, env_of, record_config_of, train_of

    def train(key: str):
        return train_of(cfg, key)

    return {
        "'env'": lambda: env_of(cfg),
        "'record'": lambda: record_config_of(cfg),
        "'model'": lambda: [cnn_of(cfg, head) for head in ("policy", "reward", "safety")],
        "'stage.unsupervised'": lambda: Unsupervised(train("unsupervised"), cnn_of(cfg, "policy")),
        "'stage.imitation'": lambda: ImitationConfig(train("imitation"), cnn_of(cfg, "policy")),
        "'stage.reward'": lambda: RewardConfig(
            train("reward"), cnn_of(cfg, "reward"), data_fraction=cfg.stage.reward_ablation_fraction
        ),
        "'stage.safety'": lambda: SafetyConfig(
            train("safety"),
            cnn_of(cfg, "safety"),
            unsafe_recall=cfg.stage.unsafe_recall,
            required_accuracy=cfg.stage.required_accuracy,
        ),
        "'dagger'": lambda: dagger_config_of(cfg),
        "'collector'": lambda: CollectorConfig.from_mapping(cfg.collector),
        "'rl'": lambda: rl_configs(cfg),
        "'logger'": lambda: LoggerConfig(kind=cfg.logger.kind),
    }


def _check_rounds(name: str, cfg: DictConfig) -> None:
    if cfg.rounds == 1:
        return
    missing = [s for s in ROUND_STAGES if s not in cfg.stages]
    if missing:
        raise RecipeError(
            f"recipe {name!r}: rounds={cfg.rounds} repeats stages {list(ROUND_STAGES)}; add {missing} to its stages"
        )
    if cfg.rounds_arm not in cfg.rl.arms:
        raise RecipeError(
            f"recipe {name!r}: bad value for 'rounds_arm': {cfg.rounds_arm!r} (its Q drives in the next round); choose one of rl.arms {list(cfg.rl.arms)}"
        )


def graph(cfg: DictConfig) -> list[Node]:
    """The recipe's expanded stage graph, in run order (its stages, then each round's)."""
    return expand(list(cfg.stages), cfg.rounds)


def _unknown_keys(given: Any, schema: Any, prefix: str = "") -> list[str]:
    """Keys of ``given`` absent from ``schema``."""
    if not isinstance(given, dict) or not isinstance(schema, dict) or not schema:
        return []  # an empty schema dict is free-form (e.g. collector.ray_init)
    out = []
    for key, value in given.items():
        if key == "hydra":
            continue
        if key not in schema:
            out.append(prefix + key)
        else:
            out += _unknown_keys(value, schema[key], f"{prefix}{key}.")
    return out


def _dep_hash(path: Path, run_dir: Path) -> str:
    """The hash of the stage that made ``path`` (its file time if no stage did)."""
    parts = path.relative_to(run_dir).parts
    producer = run_dir.joinpath(*parts[: 2 if parts[0].startswith("round_") else 1])
    info = producer / "stage.json"
    return json.loads(info.read_text())["hash"] if info.exists() else str(path.stat().st_mtime_ns)


#: ``record.<key>``: the recordings given to a recording stage, by the kind they must be.
RECORDED_FROM = {"demos_from": "demos", "reward_from": "reward-labels", "safety_from": "safety"}


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


#: Who can teach (``instructor.kind``).
INSTRUCTORS = ("scripted", "keyboard")


def _check_instructor(name: str, cfg: DictConfig) -> None:
    kind = cfg.instructor.kind
    if kind not in INSTRUCTORS:
        raise RecipeError(
            f"recipe {name!r}: bad value for 'instructor.kind': {kind!r}; choose one of {list(INSTRUCTORS)}"
        )
    if kind == "keyboard" and "dagger" in cfg.stages:
        raise RecipeError(
            f"recipe {name!r}: stage 'dagger' takes its corrections from the scripted instructor, "
            "not from the keyboard; drop it from stages (recipe 'paper' has none) or use "
            "instructor=scripted"
        )


def keyboard_sessions(cfg: DictConfig) -> list[str]:
    """The recording stages of a resolved recipe that a person records (``instructor=keyboard``,
    a budget above 0): a display is needed before the first of them."""
    if cfg.instructor.kind != "keyboard":
        return []
    budget = {"record_demos": "demos_frames", "record_reward": "reward_frames",
              "record_safety": "safety_frames"}  # fmt: skip
    return [n.name for n in graph(cfg) if n.stage in budget and cfg.record[budget[n.stage]] > 0]


def _check_recordings_from(name: str, cfg: DictConfig) -> None:
    """Each ``record.*_from`` file exists, reads as a recording, and is of the stage's kind."""
    from steer_torchrl.data import summarize

    for key, kind in RECORDED_FROM.items():
        for f in cfg.record[key]:
            try:
                found = summarize(f)["kind"]
            except (OSError, ValueError) as err:
                first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
                raise RecipeError(f"recipe {name!r}: record.{key}: {f}: {first}") from None
            if found != kind:
                raise RecipeError(
                    f"recipe {name!r}: record.{key}: {f} is a {found!r} recording; "
                    f"record.{key} takes {kind!r} ones"
                )


def _hash(cfg: DictConfig, node: Node, inputs: dict[str, Any], run_dir: Path) -> str:
    settings = {
        k: OmegaConf.to_container(OmegaConf.select(cfg, k), resolve=True)
        if isinstance(OmegaConf.select(cfg, k), DictConfig)
        else OmegaConf.select(cfg, k)
        for k in node.sdef.settings
    }
    if "record" in node.sdef.settings:  # the given recordings' content, not just their names
        settings["recordings_from"] = {
            str(f): _file_digest(Path(f)) for key in RECORDED_FROM for f in cfg.record[key]
        }
    deps = {
        name: [_dep_hash(p, run_dir) for p in path]
        if isinstance(path, list)
        else _dep_hash(path, run_dir)
        for name, path in sorted(inputs.items())
    }
    blob = json.dumps(
        {"stage": node.name, "settings": settings, "inputs": deps}, sort_keys=True, default=str
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def run_dir_of(cfg: DictConfig) -> Path:
    return Path(cfg.run_dir or f"runs/{cfg.name}")


def run_recipe(
    name: str,
    overrides: Sequence[str] = (),
    from_stage: str | None = None,
    progress: bool = True,
    log=print,
    recipe_dirs: Sequence[str | Path] = (),
) -> dict[str, Any]:
    """Run a recipe's stages in order (rounds expanded); returns ``{node: {"status", "metrics"}}``.

    ``recipe_dirs``: more directories of recipes and config groups (see :func:`load_recipe`).
    """
    cfg = load_recipe(name, overrides, recipe_dirs)
    if keyboard_sessions(cfg):  # no display: one line now, not after hours of training
        from steer_torchrl.display import use_video_driver

        use_video_driver(window=True)
    run_dir = run_dir_of(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    nodes = graph(cfg)
    names = [n.name for n in nodes]
    if from_stage is not None and from_stage not in names:
        raise RecipeError(
            f"--from {from_stage!r} is not a stage of recipe {name!r}; its stages: {names}"
        )
    forced = set(names[names.index(from_stage) :]) if from_stage else set()
    # Round 1's artifacts may come from an earlier run; a round's only from its own stages.
    made = {k: run_dir / v for k, v in ARTIFACTS.items() if (run_dir / v).exists()}
    summary: dict[str, Any] = {}
    for node in nodes:
        sdef = node.sdef
        inputs = _inputs(node, made, list(cfg.stages))
        out = run_dir / node.name
        info_path = out / "stage.json"
        digest = _hash(cfg, node, inputs, run_dir)
        if node.name not in forced and info_path.exists():
            info = json.loads(info_path.read_text())
            if info.get("hash") == digest and info.get("status") == "done":
                log(f"[{node.name}] up to date ({digest}), skipped")
                summary[node.name] = {"status": "cached", "metrics": info["metrics"]}
                _register(made, node, run_dir)
                continue
        previous = json.loads(info_path.read_text()) if info_path.exists() else {}
        if out.exists() and (node.name in forced or previous.get("hash") != digest):
            for ckpt in out.glob("**/checkpoint.pt"):
                ckpt.unlink()  # new settings (or --from) start over; only an interrupted run resumes
        out.mkdir(parents=True, exist_ok=True)
        write_json(info_path, {"stage": node.name, "hash": digest, "status": "running"})
        log(f"[{node.name}] {sdef.help}")
        t0 = time.time()
        metrics = sdef.fn(cfg, out, inputs, progress)
        metrics = json.loads(json.dumps(metrics, default=str))
        info = {
            "stage": node.name,
            "hash": digest,
            "status": "done",
            "seconds": round(time.time() - t0, 1),
            "metrics": metrics,
        }
        write_json(info_path, info)
        _register(made, node, run_dir)
        summary[node.name] = {"status": "ran", "metrics": metrics}
    write_json(run_dir / "summary.json", summary)
    report = run_dir / "report" / "report.md"
    if cfg.report and (not report.exists() or any(v["status"] == "ran" for v in summary.values())):
        from steer_torchrl.report import write_report

        log("[report] Table 1, curves, frames with R and S, the agent's MP4")
        log(f"[report] {write_report(run_dir, video_steps=cfg.report_video_steps)}")
    return summary


def _inputs(node: Node, made: dict[str, Path], stages: list[str]) -> dict[str, Any]:
    """A node's inputs by name: ``key`` the latest round's, ``key<`` the previous round's,
    ``key*`` every round's up to the node's (a list), ``key?`` only if the recipe makes it."""
    inputs: dict[str, Any] = {}
    for need in node.sdef.inputs:
        key = need.rstrip("?<*")
        k = node.round
        if key == "policy" and "dagger" in stages and node.name != "dagger":
            if "corrected_policy" in made:  # DAgger's P replaces imitation's downstream
                inputs[key] = made["corrected_policy"]
                continue
        if need.endswith("*"):
            rounds = list(range(1, k + 1))
        elif need.endswith("<"):
            rounds = [k - 1]
        else:
            rounds = [next((j for j in range(k, 0, -1) if round_name(key, j) in made), 1)]
        have = [made.get(round_name(key, j)) for j in rounds]
        if all(p is not None for p in have):
            if need.endswith("?") and STAGE_OF[key] not in stages:
                continue
            inputs[key] = have if need.endswith("*") else have[0]
        elif not need.endswith("?"):
            producer = round_name(STAGE_OF[key], rounds[0])
            raise RecipeError(
                f"stage {node.name!r} needs {key!r} ({round_name(ARTIFACTS[key], rounds[0])}); add stage {producer!r} before it in the recipe"
            )
    return inputs


def _register(made: dict[str, Path], node: Node, run_dir: Path) -> None:
    for key in node.sdef.outputs:
        made[round_name(key, node.round)] = run_dir / round_name(ARTIFACTS[key], node.round)
