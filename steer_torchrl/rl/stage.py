"""Stage 5 as a node of the recipe's graph: every arm of ``rl.arms``, side by side, and P's own
average reward; :func:`run_arms` also serves ``tools/run_arms.py`` (arms over seeds)."""

from __future__ import annotations

from typing import Any

from omegaconf import DictConfig, OmegaConf

from steer_torchrl.atomic import write_json
from steer_torchrl.stages.node import StageDef, env_of, logger_of

__all__ = ["NODE", "RL_STAGE_ONLY", "rl_config", "round_node", "run_arms"]


#: Settings of ``rl`` that the recipe's stage reads itself; the rest are RLConfig's fields.
RL_STAGE_ONLY = ("arms", "ablation_arm", "p_reward_seconds", "parallel_arms")


def rl_config(cfg: DictConfig, arm: str, seed: int | None = None, **overrides: Any):
    """Stage 5's :class:`~steer_torchrl.rl.RLConfig` of ``arm`` in a resolved recipe
    (``rl``, ``env``, ``collector`` and ``device``; ``seed`` defaults to the run's), with
    ``overrides``."""
    from steer_torchrl.rl import RLConfig
    from steer_torchrl.rl.collectors import CollectorConfig

    settings = OmegaConf.to_container(cfg.rl, resolve=True)
    for extra in RL_STAGE_ONLY:
        settings.pop(extra, None)
    return RLConfig(
        **(settings | overrides), arm=arm, env=env_of(cfg),
        collector=CollectorConfig.from_mapping(cfg.collector),
        seed=cfg.seed if seed is None else seed, device=cfg.device,
    )  # fmt: skip


def run_arms(
    jobs: list[tuple], parallel: int = 1, progress: bool = True, logger=None
) -> list[dict[str, Any]]:
    """Run :func:`~steer_torchrl.rl.rl` on each ``(cfg, out_dir, policy, reward,
    safety[, judge])``, ``parallel`` at a time, one process each (spawned: no forked torch state), each
    progress bar on its own line. Every job resumes from its own checkpoint. ``logger``: a
    :class:`~steer_torchrl.loggers.LoggerConfig`, from which each job makes its own logger."""
    from steer_torchrl.rl import rl

    def kwargs(job: tuple) -> dict[str, Any]:  # a sixth element: the judge reward network
        return {"logger": logger} | ({"judge": job[5]} if len(job) > 5 else {})

    if parallel <= 1 or len(jobs) <= 1:
        return [rl(*job[:5], progress, **kwargs(job)) for job in jobs]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from steer_torchrl.processes import die_with_parent  # an orphaned arm must not write on

    with ProcessPoolExecutor(
        min(parallel, len(jobs)), mp_context=mp.get_context("spawn"), initializer=die_with_parent
    ) as ex:
        futures = [
            ex.submit(rl, *job[:5], progress, i % parallel, **kwargs(job))
            for i, job in enumerate(jobs)
        ]
        return [f.result() for f in futures]


def _rl(cfg, out, inputs, progress):
    """Stage 5 once per arm (``rl.arms``), each in ``rl/<arm>/``; plus P's own average reward."""
    from steer_torchrl.artifacts import load_network
    from steer_torchrl.models import make_policy_module, make_reward_module
    from steer_torchrl.stages.evaluate import drive_policy

    arms, ablation = list(cfg.rl.arms), cfg.rl.ablation_arm
    plan = [(arm, arm, inputs["reward"]) for arm in arms]
    if ablation and "reward_ablation" in inputs:
        plan.append((f"{ablation}_reward_ablation", ablation, inputs["reward_ablation"]))
    # Every arm is judged by the full-label R (the paper's R_lane), the ablation arm included.
    jobs = [
        (rl_config(cfg, arm), out / name, inputs["policy"], reward, inputs["safety"])
        + ((inputs["reward"],) if reward != inputs["reward"] else ())
        for name, arm, reward in plan
    ]
    done = run_arms(jobs, cfg.rl.parallel_arms, progress, logger_of(cfg))
    results = {name: {k: v for k, v in res.items() if k != "rows"}
               for (name, _, _), res in zip(plan, done)}  # fmt: skip
    # The paper's yardstick: P's own average reward under R ("-0.45" in the paper).
    p, _ = load_network(inputs["policy"], head="policy")
    r, _ = load_network(inputs["reward"], head="reward")
    runs = drive_policy(
        make_policy_module(p),
        env_of(cfg),
        cfg.rl.p_reward_seconds,
        [cfg.seed + 77],
        make_reward_module(r),
        progress,
    )
    results["policy_avg_reward"] = runs[0]["mean_reward"]
    write_json(out / "arms.json", results)
    return results


NODE = StageDef(_rl, ("policy", "reward", "safety", "reward_ablation?"), ("q",), ("env", "rl", "collector", "seed", "device"),
                "stage 5: double DQN on the learned reward, with the safety module, per arm")  # fmt: skip


def round_node(k: int) -> StageDef:
    """``round_k/rl``: stage 5 again on round ``k``'s R, Q afresh from its arm's initialisation."""
    return StageDef(_rl, ("policy", "reward", "safety"), ("q",), NODE.settings,
                    f"round {k}: stage 5 again on round {k}'s R, Q afresh from its arm's init, per arm")  # fmt: skip
