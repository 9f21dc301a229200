"""Recipes: finding, composing and validating them.

A recipe is a YAML file composed by Hydra from config groups (``env``, ``model``, ``stage``,
``instructor``, ``collector``, ``logger``) and validated against
:class:`~steer_torchrl.pipeline.schema.RunSchema` (a structured config: a typo in a key or a
wrong type is an error naming the key). The built-in recipes are the repository's
``recipes/`` (one YAML per recipe) and their groups its ``conf/`` (one directory per group);
the wheel carries both inside the package (``steer_torchrl/recipes``, ``steer_torchrl/conf``,
mapped there by ``setup.py``), found with :mod:`importlib.resources`. A user's own directories,
laid out as Hydra's usual one (recipes at the top, one directory per group), come first: ``--recipes DIR`` on the command line, or ``STEER_TORCHRL_RECIPES``
(directories separated by ``os.pathsep``). Their recipes join (or shadow, by name) the built-in
ones, and their group files (``DIR/collector/mine.yaml``) are selectable from any recipe
(``collector=mine``); a recipe's own directory is searched first for its groups.

A recipe's ``stages`` list is the graph (:func:`graph`), with ``rounds: N`` repeating stages 3
and 5 after it (:mod:`steer_torchrl.pipeline.rounds`). Loading builds every stage's typed
config (:func:`~steer_torchrl.pipeline.configs.stage_configs`), so a bad setting fails here.

Examples:
    >>> from steer_torchrl.pipeline.loading import list_recipes, load_recipe
    >>> "quickstart" in list_recipes()
    True
    >>> cfg = load_recipe("quickstart", ["env.game.track=imola"])
    >>> cfg.env.game.track
    'imola'
"""

from __future__ import annotations

import contextlib
import importlib.resources
import os
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from steer_torchrl.errors import UserError
from steer_torchrl.instructors.kinds import by_a_person
from steer_torchrl.pipeline.configs import stage_configs
from steer_torchrl.pipeline.nodes import STAGES
from steer_torchrl.pipeline.rounds import ROUND_STAGES, Node, expand
from steer_torchrl.pipeline.schema import INSTRUCTORS, RECORDED_FROM, RunSchema
from steer_torchrl.ranges import RangeError, check_ranges

#: A user's recipe directories (``os.pathsep``-separated), searched before the built-in ones.
RECIPES_ENV_VAR = "STEER_TORCHRL_RECIPES"

__all__ = [
    "RECIPES_ENV_VAR",
    "RecipeError",
    "builtin_recipe_dirs",
    "graph",
    "keyboard_sessions",
    "list_recipes",
    "load_recipe",
    "recipe_paths",
    "search_dirs",
]


class RecipeError(UserError, ValueError):
    """A recipe or override the user can fix; one line naming the problem and the valid names."""


def builtin_recipe_dirs() -> tuple[Path, Path]:
    """The built-in recipes and config groups: ``(recipes, conf)``.

    Installed from the wheel, they are inside the package (``steer_torchrl/recipes``,
    ``steer_torchrl/conf``); from a checkout (an editable install, or the source tree on the
    path), the repository's own ``recipes/`` and ``conf/`` beside ``steer_torchrl/``."""
    pkg = importlib.resources.files("steer_torchrl")
    if not isinstance(pkg, Path):  # e.g. imported from a zip file
        raise RecipeError(
            f"steer-torchrl's built-in recipes are not on the file system ({pkg}); "
            "install the wheel with pip instead of importing the package from an archive"
        )
    for root in (pkg, pkg.parent):
        if (root / "recipes").is_dir() and (root / "conf").is_dir():
            return root / "recipes", root / "conf"
    raise RecipeError(
        f"steer-torchrl's built-in recipes are missing (no recipes/ and conf/ in {pkg} or "
        f"{pkg.parent}); reinstall the package"
    )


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
    for d in [d.resolve() for d, _ in dirs] + list(builtin_recipe_dirs()):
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


def _free_form_overrides(overrides: Sequence[str]) -> list[str]:
    """``overrides``, with ``++`` before each ``key=...`` whose key is a free-form mapping of
    the schema (``collector.ray_init``, ``collector.ray_worker_resources``).

    Why: Hydra composes in struct mode, where ``collector.ray_worker_resources={collector_node:1}``
    merges into the group file's ``{}`` and is refused ("not in struct"): a mapping whose keys
    are the user's to choose would need ``++``, which nobody guesses. The schema says which
    keys are such mappings (typed ``Dict``, not a dataclass), so they take the plain syntax.
    """
    schema = OmegaConf.structured(RunSchema)
    out = []
    for item in overrides:
        key, eq, _ = item.partition("=")
        if eq and key and key[0] not in "+~" and "@" not in key:
            try:
                node = OmegaConf.select(schema, key, default=None)
            except Exception:  # not a plain key path (a group's ``a/b``): Hydra's to judge
                node = None
            if isinstance(node, DictConfig) and OmegaConf.get_type(node) is dict:
                item = "++" + item
        out.append(item)
    return out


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
    if msg.startswith("Ambiguous value for argument"):  # a sweep's syntax, without -m
        return f"{msg}; to sweep it, add -m (steer-torchrl run RECIPE -m key=a,b)"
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
            given = _free_form_overrides(overrides)
            cfg = compose(name, overrides=[*given, f"hydra.searchpath=[{search}]"])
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


def _check_instructor(name: str, cfg: DictConfig) -> None:
    kind = cfg.instructor.kind
    if kind not in INSTRUCTORS:
        raise RecipeError(
            f"recipe {name!r}: bad value for 'instructor.kind': {kind!r}; choose one of {list(INSTRUCTORS)}"
        )
    if by_a_person(kind) and "dagger" in cfg.stages:
        raise RecipeError(
            f"recipe {name!r}: stage 'dagger' takes its corrections from the scripted instructor, "
            "not from the keyboard; drop it from stages (recipe 'paper' has none) or use "
            "instructor=scripted"
        )


def keyboard_sessions(cfg: DictConfig) -> list[str]:
    """The recording stages of a resolved recipe that a person records (``instructor=keyboard``,
    a budget above 0): a display is needed before the first of them."""
    if not by_a_person(cfg.instructor.kind):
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
