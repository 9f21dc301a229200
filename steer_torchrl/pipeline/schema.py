"""A recipe's schema: the structured config every recipe is validated against.

Each section is derived from the dataclass of the stage that takes it (:func:`schema_of`), less
what the recipe sets elsewhere (the seed, the device, the env), plus the recipe's own keys (the
budgets, the recordings to reuse): a field added to a stage's config is a recipe key at once.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Sequence
from typing import Any, Optional

from steer_torchrl.envs.make_env import EnvConfig
from steer_torchrl.instructors.kinds import INSTRUCTORS, SCRIPTED
from steer_torchrl.models.cnn import CNNConfig
from steer_torchrl.ranges import ranged, ranged_as
from steer_torchrl.rl.arms import ARMS
from steer_torchrl.rl.collectors import CollectorConfig
from steer_torchrl.stages.fit import TrainConfig
from steer_torchrl.stages.imitation import ImitationConfig
from steer_torchrl.stages.reward_induction import RewardConfig
from steer_torchrl.stages.safety import SafetyConfig
from steer_torchrl.stages.unsupervised import UnsupervisedConfig

__all__ = [
    "INSTRUCTORS",
    "RECORDED_FROM",
    "RL_STAGE_ONLY",
    "RunSchema",
    "schema_of",
]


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
    from steer_torchrl.session import RecordConfig

    def files():
        return dataclasses.field(default_factory=list)

    return schema_of(
        RecordConfig,
        "RecordSchema",
        """What the scripted instructors record (paper: ~70 000 demos, ~30 000 reward labels).

    :class:`~steer_torchrl.session.RecordConfig`'s fields, less ``label_kmh`` (the env's
    ``cruise_kmh``), ``beta`` and ``lapses`` (``dagger.beta``, ``dagger.lapses``), after the
    recipe's own:

    ``tracks``: where demonstrations and safety data are recorded, the frames split evenly
    (paper: Black Cat County, Imola and Nurburgring); empty = ``env.game.track`` alone. Reward
    labels are taken on ``env.game.track``, the track of stage 5. ``*_from``: existing
    recordings (e.g. made at the keyboard) a stage takes instead of, or beside, what it
    records: ``demos_frames=0 'demos_from=[me.mcap]'`` trains on a person's demonstrations.
    ``*_frames``: each recording stage's budget.
    """,
        exclude=("label_kmh", "beta", "lapses"),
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
    """A supervised stage's optimisation: :class:`~steer_torchrl.stages.fit.TrainConfig`'s fields,
    less the seed and the device (the recipe's ``seed`` and ``device``).""",
    exclude=("seed", "device"),
)


def _train_of(stage_config: type) -> Any:
    """A stage's optimisation as its own config declares it (``stage_config().train``), as
    the recipe's section: the defaults live in the stage, a recipe's ``stage`` group sets only
    its budget (``conf/stage/quick.yaml``, ``paper.yaml``)."""
    train = stage_config().train
    return TrainSchema(**{f.name: getattr(train, f.name) for f in dataclasses.fields(TrainSchema)})


@dataclasses.dataclass
class ModelSchema:
    """The paper's CNN's free settings (the layer sizes are the paper's)."""

    dropout: float = ranged_as(CNNConfig, "dropout", 0.2)


@dataclasses.dataclass
class StageSchema:
    """Optimisation of each supervised stage."""

    unsupervised: TrainSchema = dataclasses.field(
        default_factory=lambda: _train_of(UnsupervisedConfig)
    )
    imitation: TrainSchema = dataclasses.field(default_factory=lambda: _train_of(ImitationConfig))
    reward: TrainSchema = dataclasses.field(default_factory=lambda: _train_of(RewardConfig))
    safety: TrainSchema = dataclasses.field(default_factory=lambda: _train_of(SafetyConfig))
    use_encoder: bool = False
    reward_ablation_fraction: float = ranged_as(RewardConfig, "data_fraction", 0.2)
    unsafe_recall: float = ranged_as(SafetyConfig, "unsafe_recall", 0.95)
    required_accuracy: float = ranged_as(SafetyConfig, "required_accuracy", 0.9)
    #: S's labels reach this many decisions back (0: the paper's, the state's own)
    safety_lookahead: int = ranged_as(SafetyConfig, "lookahead", 0)
    #: S's threshold: ``unsafe`` (stage.unsafe_recall of unsafe-labelled states, the paper's
    #: labels) or ``prevention`` (that recall of the states the safety_pre_accident decisions
    #: before an unsafe label, taking over on at most safety_false_takeover_cap of safe driving)
    safety_threshold_rule: str = "unsafe"
    safety_pre_accident: int = ranged_as(SafetyConfig, "pre_accident", 5)
    safety_false_takeover_cap: float = ranged_as(SafetyConfig, "false_takeover_cap", 0.05)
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

    kind: str = SCRIPTED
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


#: ``rl``'s settings that the recipe's stage 5 reads itself; the rest are RLConfig's fields.
_RL_STAGE_ONLY = [
    ("arms", list[str], dataclasses.field(default_factory=lambda: list(ARMS))),
    ("ablation_arm", Optional[str], dataclasses.field(default=None)),  # noqa: UP045
    ("p_reward_seconds", float, ranged(60.0, gt=0.0, what="seconds P drives")),
    ("parallel_arms", int, ranged(1, ge=1, what="arms trained side by side")),
    # stage 5's own seed (null: the run's ``seed``): ``-m rl.seed=0,1,2`` sweeps stage 5 alone,
    # on the same P, R and S (pipeline.sweep)
    ("seed", Optional[int], ranged(None, ge=0, also=(None,), what="stage 5's seed")),  # noqa: UP045
]
RL_STAGE_ONLY = tuple(name for name, _, _ in _RL_STAGE_ONLY)


def _rl_schema() -> type:
    from steer_torchrl.rl import RLConfig

    return schema_of(
        RLConfig,
        "RLSchema",
        """Stage 5 in a recipe: :class:`~steer_torchrl.rl.RLConfig`'s fields and defaults (the
    arm, env and collector come from the recipe), after which arms to run, the arm
    repeated with the 20%-label reward, how long P drives to measure its own average reward,
    how many arms train side by side (one process each, ``rl.threads`` torch threads) and
    stage 5's seed (``null``: the recipe's ``seed``).
    """,
        exclude=("arm", "env", "seed", "collector", "device"),
        extra=_RL_STAGE_ONLY,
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


#: ``record.<key>``: the recordings given to a recording stage, by the kind they must be.
RECORDED_FROM = {"demos_from": "demos", "reward_from": "reward-labels", "safety_from": "safety"}
