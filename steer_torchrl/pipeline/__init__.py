"""The only reader of a recipe: its schema, loading and validation, the stage table and the
typed configs the stages take, the artifact paths, the cached runner, the rounds and the report.

* :mod:`~steer_torchrl.pipeline.schema`: :class:`RunSchema`, each section derived from a
  stage's config;
* :mod:`~steer_torchrl.pipeline.loading`: finding and composing recipes (Hydra), validation;
* :mod:`~steer_torchrl.pipeline.configs`: a resolved recipe's typed configs, one builder each;
* :mod:`~steer_torchrl.pipeline.nodes`: the stage table, :data:`STAGES`;
* :mod:`~steer_torchrl.pipeline.rounds`: rounds 2..N of stages 3 and 5, the expanded graph;
* :mod:`~steer_torchrl.pipeline.paths`: where each artifact is under a run directory;
* :mod:`~steer_torchrl.pipeline.runner`: :func:`run_recipe`, cached by content hash, resumable;
* :mod:`~steer_torchrl.pipeline.report`: :func:`write_report`, a run's tables and figures.

:mod:`steer_torchrl.stages` and :mod:`steer_torchrl.rl` take typed configs and import nothing
of this package.

Examples:
    >>> from steer_torchrl.pipeline import list_recipes, load_recipe
    >>> "quickstart" in list_recipes()
    True
    >>> cfg = load_recipe("quickstart", ["env.game.track=imola"])
    >>> cfg.env.game.track
    'imola'
"""

from steer_torchrl.pipeline.configs import rl_config
from steer_torchrl.pipeline.loading import (
    RECIPES_ENV_VAR,
    RecipeError,
    builtin_recipe_dirs,
    graph,
    keyboard_sessions,
    list_recipes,
    load_recipe,
    recipe_paths,
    search_dirs,
)
from steer_torchrl.pipeline.nodes import STAGES
from steer_torchrl.pipeline.paths import ARTIFACTS, run_dir_of
from steer_torchrl.pipeline.report import write_report
from steer_torchrl.pipeline.runner import run_recipe
from steer_torchrl.pipeline.schema import RunSchema

__all__ = [
    "ARTIFACTS",
    "RECIPES_ENV_VAR",
    "RecipeError",
    "RunSchema",
    "STAGES",
    "builtin_recipe_dirs",
    "graph",
    "keyboard_sessions",
    "list_recipes",
    "load_recipe",
    "recipe_paths",
    "rl_config",
    "run_dir_of",
    "run_recipe",
    "search_dirs",
    "write_report",
]
