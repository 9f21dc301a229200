"""The cached runner: a recipe's stages in order, each skipped while its settings and inputs
are unchanged.

A recipe's ``stages`` list is the graph (:func:`~steer_torchrl.pipeline.loading.graph`): each
stage reads the artifacts of the stages it depends on and writes its own into
``<run_dir>/<stage>/`` (:mod:`steer_torchrl.pipeline.paths`).

A stage whose settings and inputs are unchanged is not run again: its ``stage.json`` holds a
content hash of both. ``--from STAGE`` reruns that stage and everything after it; an
interrupted run resumes at the first unfinished stage (the supervised stages also resume
inside, from their last epoch). The rounds' stages (:mod:`steer_torchrl.pipeline.rounds`) are
stages like the others: cached by a hash that includes the previous round's, and named so by
``--from``.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Collection, Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from steer_torchrl.atomic import write_json
from steer_torchrl.pipeline.loading import RecipeError, graph, keyboard_sessions, load_recipe
from steer_torchrl.pipeline.nodes import STAGE_OF
from steer_torchrl.pipeline.paths import (
    ARTIFACTS,
    downstream_policy,
    existing,
    round_name,
    run_dir_of,
)
from steer_torchrl.pipeline.report import write_report
from steer_torchrl.pipeline.rounds import Node
from steer_torchrl.pipeline.schema import RECORDED_FROM

__all__ = ["run_recipe"]


def _dep_hash(path: Path, run_dir: Path) -> str:
    """The hash of the stage that made ``path`` (its file time if no stage did)."""
    parts = path.relative_to(run_dir).parts
    producer = run_dir.joinpath(*parts[: 2 if parts[0].startswith("round_") else 1])
    info = producer / "stage.json"
    return json.loads(info.read_text())["hash"] if info.exists() else str(path.stat().st_mtime_ns)


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def _hash(cfg: DictConfig, node: Node, inputs: dict[str, Any], run_dir: Path) -> str:
    keep, drop = node.sdef.hashed()
    settings = {
        k: OmegaConf.to_container(OmegaConf.select(cfg, k), resolve=True)
        if isinstance(OmegaConf.select(cfg, k), DictConfig)
        else OmegaConf.select(cfg, k)
        for k in keep
    }
    for path in drop:  # e.g. -record.safety_frames: not this stage's
        top, _, rest = path.partition(".")
        if isinstance(settings.get(top), dict):
            settings[top].pop(rest, None)
    if "record" in keep:  # the given recordings' content, not just their names
        settings["recordings_from"] = {
            str(f): _file_digest(Path(f))
            for key in RECORDED_FROM
            if f"record.{key}" not in drop
            for f in cfg.record[key]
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


def run_recipe(
    name: str,
    overrides: Sequence[str] = (),
    from_stage: str | None = None,
    progress: bool = True,
    log=print,
    recipe_dirs: Sequence[str | Path] = (),
    only: Collection[str] | None = None,
) -> dict[str, Any]:
    """Run a recipe's stages in order (rounds expanded); returns ``{node: {"status", "metrics"}}``.

    ``recipe_dirs``: more directories of recipes and config groups (see :func:`load_recipe`).
    ``only``: run these nodes alone, and no report (a sweep's shared stages,
    :mod:`~steer_torchrl.pipeline.sweep`). A stage directory that is a link (a sweep point's
    shared stage) is replaced by a directory of its own where the stage must run, so a run
    never writes into another's.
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
    if only is not None:
        nodes = [n for n in nodes if n.name in only]
    # Round 1's artifacts may come from an earlier run; a round's only from its own stages.
    made = existing(run_dir)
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
        if out.is_symlink():  # another run's stage (a sweep's shared one): not to be written
            out.unlink()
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
    if (
        only is None
        and cfg.report
        and (not report.exists() or any(v["status"] == "ran" for v in summary.values()))
    ):
        log("[report] Table 1, curves, frames with R and S, the agent's MP4")
        log(f"[report] {write_report(run_dir, video_steps=cfg.report_video_steps)}")
    return summary


def _inputs(node: Node, made: dict[str, Path], stages: list[str]) -> dict[str, Any]:
    """A node's inputs by name: ``key`` the latest round's, ``key<`` the previous round's,
    ``key*`` every round's up to the node's (a list), ``key?`` only if the recipe makes it."""
    inputs: dict[str, Any] = {}
    for key, mark in node.sdef.input_marks():
        k = node.round
        if key == "policy" and node.name != "dagger":
            source = downstream_policy(made, stages)
            if source != key:
                inputs[key] = made[source]
                continue
        if mark == "*":
            rounds = list(range(1, k + 1))
        elif mark == "<":
            rounds = [k - 1]
        else:
            rounds = [next((j for j in range(k, 0, -1) if round_name(key, j) in made), 1)]
        have = [made.get(round_name(key, j)) for j in rounds]
        if all(p is not None for p in have):
            if mark == "?" and STAGE_OF[key] not in stages:
                continue
            inputs[key] = have if mark == "*" else have[0]
        elif mark != "?":
            producer = round_name(STAGE_OF[key], rounds[0])
            raise RecipeError(
                f"stage {node.name!r} needs {key!r} ({round_name(ARTIFACTS[key], rounds[0])}); add stage {producer!r} before it in the recipe"
            )
    return inputs


def _register(made: dict[str, Path], node: Node, run_dir: Path) -> None:
    for key in node.sdef.outputs:
        made[round_name(key, node.round)] = run_dir / round_name(ARTIFACTS[key], node.round)
