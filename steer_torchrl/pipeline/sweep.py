"""Sweeps: a recipe over a grid of settings, each point a cached run, sharing what it can.

``steer-torchrl run RECIPE -m KEY=a,b,c ...`` (Hydra's ``--multirun`` syntax: ``a,b,c``,
``range(0,5)``, ``choice(...)``; several swept keys make their product) runs one point per
combination. The evidence for Table 1 is stage 5 over seeds on one P, R and S::

    steer-torchrl run paper -m rl.seed=0,1,2,3,4 --results results/table1/paper

* The stages no swept key reaches (none of their settings, nor any stage they read from) run
  once, in the recipe's own run directory, cached as ever. ``rl.seed`` reaches stage 5 alone,
  so the supervised stages are shared; ``seed`` reaches every stage, so each point is a whole
  run of its own.
* Each point runs in ``<run_dir>/sweep/<key=value,...>/``, its shared stages links to the
  run directory's: a point is an ordinary run directory (``config.yaml``, ``report/``, what
  ``steer-torchrl report`` and ``tools/eval_final.py`` read), cached and resumed per stage.
* Where every swept key is one of stage 5's that P's own evaluation does not read (``rl.seed``,
  ``rl.anchor_tau``, ...: not :data:`~steer_torchrl.rl.evaluate.P_EVAL_SETTINGS`), that
  evaluation (``p_eval.json``, ~7 minutes at the default 10 000 decisions) is made by the first
  point and copied into the others.
* ``--results DIR`` copies each arm's ``metrics.csv`` (and ``eval.csv``, ``p_eval.json``,
  ``eval_final.json``, ``eval_final_best.json``: ``tools/eval_final.py``'s) to ``DIR/[<other keys>/][round_<k>/]<arm>/seed<s>/``: the layout
  ``tools/table1.py`` reads, ``s`` the point's stage-5 seed. With ``rounds > 1`` each round's
  arms go under ``round_<k>/``, and its labels' and R's ``stage.json`` to
  ``round_<k>/seed<s>/{record_reward,reward_induction}.json``, the layout
  ``tools/compare.py`` reads.

Examples:
    >>> from steer_torchrl.pipeline.sweep import grid, point_name
    >>> fixed, points = grid(["rl.frames=300", "rl.seed=0,1", "rl.arms=[il,il_safety]"])
    >>> fixed, [point_name(p) for p in points]
    (['rl.frames=300', 'rl.arms=[il,il_safety]'], ['rl.seed=0', 'rl.seed=1'])
"""

from __future__ import annotations

import itertools
import os
import re
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from steer_torchrl.pipeline.configs import stage5_seed
from steer_torchrl.pipeline.loading import RecipeError, graph, load_recipe
from steer_torchrl.pipeline.paths import ARTIFACTS, existing, round_name, run_dir_of
from steer_torchrl.pipeline.rounds import ROUND_STAGES, Node
from steer_torchrl.pipeline.runner import run_recipe

__all__ = [
    "RESULT_FILES", "SEED_KEYS", "collect_results", "grid", "point_name", "point_of", "reached",
    "sweep",
]  # fmt: skip

#: The keys whose value is a point's stage-5 seed, in the order they decide it.
SEED_KEYS = ("rl.seed", "seed")
#: What a stage-5 arm's directory holds that ``tools/table1.py`` reads.
RESULT_FILES = ("metrics.csv", "eval.csv", "p_eval.json", "eval_final.json",
                "eval_final_best.json")  # fmt: skip


def grid(overrides: Sequence[str]) -> tuple[list[str], list[list[str]]]:
    """``overrides`` split into the fixed ones and the sweep's points (each a list of
    ``key=value``, one per swept key, in the order given; the product of the swept values)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        parsed = OverridesParser.create().parse_overrides(list(overrides))
    except Exception as err:  # Hydra's grammar errors
        raise RecipeError(f"bad override: {' '.join(str(err).split())}") from None
    fixed, axes = [], []
    for text, ov in zip(overrides, parsed):
        if not ov.is_sweep_override():
            fixed.append(text)
            continue
        if ov.key_or_group in ("run_dir", "name", "hydra") or ov.key_or_group.startswith("hydra."):
            raise RecipeError(f"{ov.key_or_group!r} cannot be swept: each point has its own")
        key = ov.get_key_element()
        axes.append([f"{key}={value}" for value in ov.sweep_string_iterator()])
    return fixed, [list(point) for point in itertools.product(*axes)] if axes else []


def point_name(point: Sequence[str]) -> str:
    """A point's directory name: its overrides joined by commas (Hydra's ``override_dirname``)."""
    return ",".join(point).replace("/", "_")


def point_of(point_dir: str | Path) -> list[str]:
    """A point's overrides, read back from its directory (``<run_dir>/sweep/<name>``); ``[]``
    for a run directory that is not a sweep's point.

    Examples:
        >>> point_of("runs/x/sweep/rl.arms=[il,il_safety],rl.seed=2")
        ['rl.arms=[il,il_safety]', 'rl.seed=2']
        >>> point_of("runs/x")
        []
    """
    point_dir = Path(point_dir)
    if point_dir.parent.name != "sweep":
        return []
    return re.split(r",(?=[+~]?[A-Za-z_][\w.]*=)", point_dir.name)


def _key(override: str) -> str:
    return override.partition("=")[0].lstrip("+~")


def reached(nodes: Sequence[Node], keys: Sequence[str]) -> set[str]:
    """The nodes a change of ``keys`` reaches: those with a setting that is, holds or lies in
    one of them, and those that read an artifact a reached node makes (DAgger's P stands in
    for imitation's downstream: :func:`~steer_torchrl.pipeline.paths.downstream_policy`)."""
    out: set[str] = set()
    made_by_reached: set[str] = set()
    for node in nodes:
        needs = {key for key, _ in node.sdef.input_marks()}
        if "policy" in needs:
            needs.add("corrected_policy")
        if any(node.sdef.reads(k) for k in keys) or (needs & made_by_reached):
            out.add(node.name)
            made_by_reached |= set(node.sdef.outputs)
    return out


def _link(point_dir: Path, run_dir: Path, name: str) -> None:
    """``point_dir/name`` -> ``run_dir/name`` (relative), unless the point has its own."""
    link, target = point_dir / name, run_dir / name
    if link.exists() and not link.is_symlink():
        return  # the point ran it itself once (e.g. with --from): its own stays
    link.parent.mkdir(parents=True, exist_ok=True)
    if link.is_symlink():
        link.unlink()
    link.symlink_to(os.path.relpath(target, link.parent), target_is_directory=True)


def collect_results(point_dir: Path, cfg, point: Sequence[str], results: Path) -> list[Path]:
    """Copy a point's stage-5 files to ``results`` in ``tools/table1.py``'s layout."""
    rest = [o for o in point if _key(o) not in SEED_KEYS]
    root = results / point_name(rest) if rest else results
    seed = stage5_seed(cfg)
    copied = []
    for k in range(1, cfg.rounds + 1):
        rl_dir = point_dir / round_name(ARTIFACTS["q"], k)
        dest_root = root / f"round_{k}" if cfg.rounds > 1 else root
        for metrics in sorted(rl_dir.glob("*/metrics.csv")):
            dest = dest_root / metrics.parent.name / f"seed{seed}"
            dest.mkdir(parents=True, exist_ok=True)
            for name in RESULT_FILES:
                if (metrics.parent / name).exists():
                    shutil.copyfile(metrics.parent / name, dest / name)
            copied.append(dest)
        for stage in ROUND_STAGES[:-1] if k > 1 else ():  # a round's labels and R
            info = point_dir / round_name(stage, k) / "stage.json"
            if info.exists():
                dest = dest_root / f"seed{seed}" / f"{stage}.json"
                dest.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(info, dest)
    return copied


def _run_point(name: str, args: list[str], from_stage, recipe_dirs, label: str) -> dict:
    """One point in a process of its own (:func:`sweep` with ``jobs > 1``)."""

    def log(*parts) -> None:
        print(f"[{label}]", *parts, flush=True)

    log("started")
    summary = run_recipe(name, args, from_stage=from_stage, progress=False, log=log,
                         recipe_dirs=recipe_dirs)  # fmt: skip
    log("done")
    return summary


def sweep(
    name: str,
    overrides: Sequence[str],
    from_stage: str | None = None,
    progress: bool = True,
    log=print,
    recipe_dirs: Sequence[str | Path] = (),
    results: str | Path | None = None,
    jobs: int = 1,
) -> dict[str, Any]:
    """Run recipe ``name`` at every point of the swept ``overrides``; returns
    ``{point: summary}`` (``"shared"``: the shared stages' run), each as
    :func:`~steer_torchrl.pipeline.runner.run_recipe` returns it.

    Every point is loaded and validated before any stage runs. The shared stages run first,
    then the first point; with ``jobs > 1`` the other points run ``jobs`` at a time, each in a
    spawned process of its own (its stages' own parallelism, e.g. ``rl.parallel_arms``, on
    top), logging without progress bars.
    """
    if jobs < 1:
        raise RecipeError(f"--jobs {jobs}: give at least 1 (points side by side)")
    fixed, points = grid(overrides)
    if not points:
        raise RecipeError(
            "-m: nothing to sweep; give a key with several values, e.g. rl.seed=0,1,2"
        )
    base = load_recipe(name, fixed, recipe_dirs)
    run_dir = run_dir_of(base)
    names = [n.name for n in graph(base)]
    if from_stage is not None and from_stage not in names:
        raise RecipeError(
            f"--from {from_stage!r} is not a stage of recipe {name!r}; its stages: {names}"
        )
    cfgs = []
    for point in points:
        cfg = load_recipe(name, [*fixed, *point], recipe_dirs)
        if [n.name for n in graph(cfg)] != names:
            raise RecipeError(
                f"-m {point_name(point)} changes the stage graph; a sweep varies settings, "
                "not stages or rounds: run such recipes one by one"
            )
        cfgs.append(cfg)
    keys = sorted({_key(o) for point in points for o in point})
    own = reached(graph(base), keys)
    shared = [n for n in names if n not in own]
    out: dict[str, Any] = {}
    if shared:
        log(f"[sweep] shared by every point, in {run_dir}/: {', '.join(shared)}")
        out["shared"] = run_recipe(
            name, fixed, from_stage=from_stage if from_stage in shared else None,
            progress=progress, log=log, recipe_dirs=recipe_dirs, only=shared,
        )  # fmt: skip
    # --from a shared stage reruns it once (above) and, in each point, what it reaches.
    start = names.index(from_stage) if from_stage else None
    point_from = next((n for n in names[start:] if n in own), None) if start is not None else None
    from steer_torchrl.rl.evaluate import P_EVAL_SETTINGS  # torch's import, for a run only

    share_p_eval = all(k.startswith("rl.") and k.split(".")[1] not in P_EVAL_SETTINGS for k in keys)
    # What run_dir holds from earlier runs, of stages this recipe does not list (a recipe of
    # `stages=[safety,rl]` over an earlier run's recordings and P): a point reads them as a
    # run in run_dir would.
    earlier = sorted({ARTIFACTS[k].split("/")[0] for k in existing(run_dir)} - set(names))
    todo = []  # (point, cfg, point_dir, overrides): the points, in order
    for point, cfg in zip(points, cfgs):
        point_dir = run_dir / "sweep" / point_name(point)
        for stage in [*shared, *earlier]:
            _link(point_dir, run_dir, stage)
        where = str(point_dir).replace("\\", "\\\\").replace("'", "\\'")
        todo.append((point, cfg, point_dir, [*fixed, *point, f"run_dir='{where}'"]))

    def done(point, cfg, point_dir, summary) -> None:
        out[point_name(point)] = summary
        if results is not None:
            collect_results(point_dir, cfg, point, Path(results))

    # The first point alone first: where it makes P's shared evaluation, the others copy it.
    point, cfg, first_dir, args = todo[0]
    log(f"[sweep] {point_name(point)} in {first_dir}/")
    done(point, cfg, first_dir, run_recipe(name, args, from_stage=point_from, progress=progress,
                                           log=log, recipe_dirs=recipe_dirs))  # fmt: skip
    for _, _, point_dir, _ in todo[1:] if share_p_eval else ():
        for p_eval in (first_dir / ARTIFACTS["q"]).glob("*/p_eval.json"):
            dest = point_dir / ARTIFACTS["q"] / p_eval.parent.name / "p_eval.json"
            if not dest.exists():
                dest.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(p_eval, dest)
    rest = todo[1:]
    if jobs <= 1 or len(rest) <= 1:
        for point, cfg, point_dir, args in rest:
            log(f"[sweep] {point_name(point)} in {point_dir}/")
            done(point, cfg, point_dir, run_recipe(name, args, from_stage=point_from,
                                                   progress=progress, log=log,
                                                   recipe_dirs=recipe_dirs))  # fmt: skip
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        from steer_torchrl.processes import die_with_parent  # an orphaned point must stop

        log(f"[sweep] {len(rest)} more point(s), {jobs} side by side (one process each; "
            "no progress bars)")  # fmt: skip
        with ProcessPoolExecutor(
            min(jobs, len(rest)), mp_context=mp.get_context("spawn"), initializer=die_with_parent
        ) as pool:
            futures = [
                pool.submit(_run_point, name, args, point_from, recipe_dirs, point_name(point))
                for point, _, _, args in rest
            ]
            for (point, cfg, point_dir, _), future in zip(rest, futures):
                done(point, cfg, point_dir, future.result())
    if results is not None:
        log(f"[sweep] stage 5's metrics in {results}/ (python tools/table1.py {results})")
    return out
