"""Where a run's artifacts are: the one place that names the paths under ``<run_dir>/``.

A stage writes into ``<run_dir>/<stage>/`` (``<run_dir>/round_k/<stage>/`` in round ``k``);
:data:`ARTIFACTS` names each artifact by the key the stages' inputs use. The runner, the
rounds and the report all read them from here.

Examples:
    >>> from pathlib import Path
    >>> from steer_torchrl.pipeline.paths import ARTIFACTS, q_path, round_name
    >>> round_name(ARTIFACTS["reward"], 2)
    'round_2/reward_induction/reward.pt'
    >>> q_path(Path("runs/quickstart") / ARTIFACTS["q"], "il_safety").as_posix()
    'runs/quickstart/rl/il_safety/q.pt'
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from pathlib import Path

from omegaconf import DictConfig

__all__ = [
    "ARTIFACTS",
    "downstream_policy",
    "existing",
    "networks_of",
    "q_path",
    "recordings",
    "round_name",
    "run_dir_of",
]

#: Artifact key -> its path under the run directory (round 1's; :func:`round_name` for others).
ARTIFACTS = {
    "demos": "record_demos",  # a recording stage's artifact: its directory of MCAP files
    "encoder": "unsupervised/encoder.pt",
    "policy": "imitation/policy.pt",
    "corrected_policy": "dagger/policy.pt",
    "reward_labels": "record_reward",
    "reward": "reward_induction/reward.pt",
    "reward_ablation": "reward_ablation/reward_ablation.pt",
    "safety_labels": "record_safety",
    "safety": "safety/safety.pt",
    "q": "rl",  # stage 5's artifact: its directory, one Q per arm (q_path)
}


def run_dir_of(cfg: DictConfig) -> Path:
    """A resolved recipe's run directory: ``run_dir``, else ``runs/<name>``."""
    return Path(cfg.run_dir or f"runs/{cfg.name}")


def round_name(name: str, k: int) -> str:
    """``name`` (a stage, or an artifact's path) in round ``k``; round 1 is the recipe's own."""
    return name if k == 1 else f"round_{k}/{name}"


def q_path(rl_dir: str | Path, arm: str) -> Path:
    """Arm ``arm``'s Q in stage 5's artifact (its directory, ``rl/`` or ``round_k/rl/``)."""
    return Path(rl_dir) / arm / "q.pt"


def existing(run_dir: str | Path) -> dict[str, Path]:
    """Round 1's artifacts found under ``run_dir``, by key."""
    return {k: Path(run_dir) / v for k, v in ARTIFACTS.items() if (Path(run_dir) / v).exists()}


def downstream_policy(made: Mapping[str, object], stages: Collection[str]) -> str:
    """The artifact key of the P the stages after imitation take: DAgger's P replaces
    imitation's where it has made one and the recipe runs stage ``dagger``, or trains no P of
    its own (``stages=[safety,rl]`` over an earlier run: the P that run handed on).

    Examples:
        >>> made = {"policy": "imitation/policy.pt", "corrected_policy": "dagger/policy.pt"}
        >>> downstream_policy(made, ["imitation", "dagger", "rl"])
        'corrected_policy'
        >>> downstream_policy(made, ["imitation", "rl"])  # a recipe without DAgger retrains P
        'policy'
        >>> downstream_policy(made, ["safety", "rl"])  # the earlier run's P, DAgger's
        'corrected_policy'
        >>> downstream_policy({"policy": "imitation/policy.pt"}, ["safety", "rl"])
        'policy'
    """
    dagger_p = "corrected_policy" in made and ("dagger" in stages or "imitation" not in stages)
    return "corrected_policy" if dagger_p else "policy"


def networks_of(run_dir: str | Path, stages: Collection[str]) -> dict[str, Path]:
    """A run's P (as the recipe hands it on: :func:`downstream_policy`), R and S, by the keys
    stage 5 takes them by (``policy``, ``reward``, ``safety``); ``stages``: the recipe's."""
    run_dir = Path(run_dir)
    return {
        "policy": run_dir / ARTIFACTS[downstream_policy(existing(run_dir), stages)],
        "reward": run_dir / ARTIFACTS["reward"],
        "safety": run_dir / ARTIFACTS["safety"],
    }


def recordings(artifact: Path | list[Path]) -> list[Path]:
    """The MCAP files of a recording stage's artifact (its directory: one file per track), or of
    a list of such artifacts (rounds), in a fixed order."""
    if isinstance(artifact, list | tuple):
        return [f for a in artifact for f in recordings(a)]
    artifact = Path(artifact)
    return sorted(artifact.glob("*.mcap")) if artifact.is_dir() else [artifact]
