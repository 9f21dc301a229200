"""Stage 5's loop, RL with double DQN (paper section 5): Q learns from the learned reward R(s).

Read top to bottom, CleanRL-style: load the networks, build Q, the learner, the memory and the
agent, then one loop of collect, score with R, store, update. TorchRL does the heavy lifting:
``Collector`` steps the env (:mod:`~steer_torchrl.rl.collectors`), ``EGreedyModule`` explores
(:class:`~steer_torchrl.rl.agent.SafeAgent`), ``DQNLoss(double_dqn=True)`` is the paper's loss
(as :class:`~steer_torchrl.rl.loss.CachedTargetDQNLoss`, which keeps the target network's values
between target updates), ``HardUpdate`` the target. The settings and the arms are in
:mod:`~steer_torchrl.rl.config` and :mod:`~steer_torchrl.rl.arms`.

Resume: ``checkpoint.pt`` holds Q, target, Adam, the replay memory, counters, the epoch's
running sums and RNG states; a rerun continues from it. The game's own state cannot be saved,
so a resumed run restarts the episode (with a new seed), as the paper's game would be restarted.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import random
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from steer_torchrl.artifacts import load_network, safety_threshold, save_network
from steer_torchrl.atomic import write_json
from steer_torchrl.checkpoint import ArtifactError, load_artifact, save_atomic
from steer_torchrl.devices import resolve_device, to_device
from steer_torchrl.envs import observation_transforms
from steer_torchrl.errors import RunStopped, Terminated
from steer_torchrl.loggers import LoggerConfig, close_logger, log_row, make_logger
from steer_torchrl.models import (
    PaperCNN,
    init_q_from_policy,
)
from steer_torchrl.rl.agent import SafeAgent, set_policy_evaluation
from steer_torchrl.rl.anchor import ANCHOR_KEY, anchor_offset, anneal_anchor
from steer_torchrl.rl.collectors import (
    WorkerDied,
    make_collector,
    push_policy_weights,
    shutdown_collector,
    watch_workers,
    worker_batches,
)
from steer_torchrl.rl.config import RLConfig
from steer_torchrl.rl.env import make_rl_env
from steer_torchrl.rl.evaluate import evaluate_agent, evaluate_policy_p, p_reward_on_starts
from steer_torchrl.rl.hooks import Hooks, Loop, make_hooks
from steer_torchrl.rl.loss import (
    PE_POLICY_KEY,
    make_learner,
    margin_loss,
    pe_policy,
    restart_penalty,
    takeover_cost,
)
from steer_torchrl.rl.metrics import LIVE, batch_sums, epoch_row, plot_rl_curves
from steer_torchrl.rl.replay import FeatureReplay, StreamReplay
from steer_torchrl.stages.fit import _write_csv, seed_everything
from steer_torchrl.threads import torch_threads
from steer_torchrl.transforms import LearnedReward
from steer_torchrl.transforms.learned_reward import run_frozen

__all__ = ["rl"]


def _network(x, head: str, what: str) -> PaperCNN | None:
    if x is None or isinstance(x, nn.Module):
        return x
    return load_network(x, head=head, what=what)[0]


def rl(
    cfg: RLConfig,
    out_dir: str | Path,
    policy: str | Path | PaperCNN | None = None,
    reward: str | Path | PaperCNN | None = None,
    safety: str | Path | PaperCNN | None = None,
    progress: bool = True,
    progress_position: int | None = None,
    judge: str | Path | PaperCNN | None = None,
    logger: LoggerConfig | None = None,
    hooks: Sequence[Any] = (),
) -> dict[str, Any]:
    """Train Q by double DQN on R(s); writes ``q.pt``, ``metrics.csv``, ``rl_curves.png``.

    Args:
        cfg: the stage's settings (``cfg.arm`` picks the initialisation and safety module).
        out_dir: the run's directory; a ``checkpoint.pt`` there is resumed.
        policy: P (``policy.pt`` or a network): IL initialisation and the safe policy.
        reward: R (``reward.pt`` or a network): the only reward the agent gets.
        safety: S (``safety.pt``, whose ``extra["threshold"]`` is used, or a network).
        progress: show a progress bar with the epoch's live figures.
        progress_position: the bar's line (tqdm's ``position``), for arms run side by side.
        judge: another reward network that scores the visited states for the metrics only
            (``avg_judge_reward``), never for learning: the paper's reward-quality ablation
            trains on R from 20% of the labels and is judged, as the full arm, by R_lane.
            Default: R itself (``avg_judge_reward`` = ``avg_reward``).
        logger: also log each epoch's row there, step = frames (picklable settings: each
            arm's process makes its own logger; experiment: ``out_dir``'s path in the run).
        hooks: where you extend the loop (:mod:`steer_torchrl.rl.hooks`): objects with any of
            ``on_batch``, ``on_loss``, ``on_epoch``, ``on_end``; called after ``cfg.hooks``'.

    Returns:
        The last epoch's metrics, ``rows`` (one per epoch), ``artifact`` and ``resumed_from``.

    Examples:
        >>> from steer_torchrl.rl import RLConfig, rl
        >>> cfg = RLConfig(arm="il_safety", frames=30_000)  # two epochs of 15 000 frames
        >>> out = rl(cfg, "runs/rl", "policy.pt", "reward.pt", "safety.pt")  # doctest: +SKIP
        >>> out["avg_reward"], out["takeover_fraction"]  # doctest: +SKIP
    """
    with torch_threads(cfg.threads):  # restored after: the caller's other work keeps its own
        return _train_q(
            cfg, Path(out_dir), policy, reward, safety, progress, progress_position, judge, logger,
            make_hooks([*cfg.hooks, *hooks]),
        )  # fmt: skip


def _p_level(path: Path, runs: int) -> float:
    """P's evaluation R on the agent's evaluation starts (rl.anchor_anneal's bar)."""
    try:
        return p_reward_on_starts(json.loads(path.read_text()), runs)
    except (OSError, ValueError, KeyError, TypeError, ZeroDivisionError) as err:
        raise ArtifactError(
            f"{path} is not P's evaluation ({type(err).__name__}: {err}); delete it and rerun: "
            "stage 5 evaluates P again"
        ) from err


def _train_q(
    cfg: RLConfig, out_dir: Path, policy, reward, safety, progress: bool, position=None, judge=None,
    logger: LoggerConfig | None = None, hooks: Hooks | None = None,
) -> dict[str, Any]:  # fmt: skip
    hooks = hooks or Hooks()
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in out_dir.glob(".checkpoint.pt.tmp*"):  # a checkpoint write a kill cut short
        stale.unlink()
    seed_everything(cfg.seed)
    r = _network(reward, "reward", "reward network")
    p = _network(policy, "policy", "policy network")
    s = _network(safety, "safety", "safety network")
    judge_net = _network(judge, "reward", "judge reward network")
    if (
        r is None
        or ((cfg.il_init or cfg.uses_safety) and p is None)
        or (cfg.uses_safety and s is None)
    ):
        raise ValueError(
            f"arm {cfg.arm!r} needs reward=, policy= (IL or safety arms), safety= (safety arms)"
        )
    threshold = cfg.safety_threshold
    if cfg.uses_safety and threshold is None:
        if isinstance(safety, nn.Module):
            raise ValueError("give cfg.safety_threshold with a safety network (or pass safety.pt)")
        threshold = safety_threshold(load_network(safety, head="safety")[1], None, safety)

    # Q: P's architecture without the softmax; IL initialisation copies P but the last layer.
    # NHWC convolutions (cfg.channels_last): R scores whole batches, S, P and Q act at batch
    # 1 and Q learns at batch 32, all faster so. Not for the networks a Ray collector
    # receives: its weight transfer (gloo) takes contiguous tensors only, so those are made
    # NCHW even where their artifact stores NHWC (DAgger trains and saves P so). Worker
    # processes (multiprocess, async) share the weights' memory, any layout.
    nhwc = cfg.channels_last
    ray = cfg.collector.backend == "ray"
    dev = resolve_device(cfg.device)  # the learner, R and the acting policy; envs stay on CPU
    for net, sent in ((r, False), (p, True), (s, True), (judge_net, False)):
        if isinstance(net, PaperCNN) and sent and ray:
            net.to_contiguous()
        elif isinstance(net, PaperCNN) and nhwc:
            net.to_channels_last()
        if isinstance(net, PaperCNN):
            net.set_conv_dtype(cfg.conv_dtype).to(dev)
    q = PaperCNN(
        dataclasses.replace(
            (p or r).cfg,
            head="q",
            dropout=cfg.q_dropout,
            channels_last=nhwc and not ray,
            conv_dtype=cfg.conv_dtype,
        )
    ).to(dev)
    if cfg.il_init:
        init_q_from_policy(q, p, bound=cfg.init_bound)
        if cfg.init_value is not None:  # every key starts at this value (rl.init_value)
            with torch.no_grad():
                q.head.bias.fill_(cfg.init_value)
    k = cfg.frozen_layers  # the fast path: Q's first k conv blocks a frozen trunk
    if k > len(q.cfg.conv_channels):
        raise ValueError(f"rl.frozen_layers={k}, but Q has {len(q.cfg.conv_channels)} conv blocks")
    q_actor, loss_fn, target, optim = make_learner(cfg, q)
    if k:
        # One feature row per observation, computed where the agent acts (SafeAgent's
        # trunk_layers); the trunk runs here only on screens nobody acted in (an episode's
        # last). The observation transforms ran in the env, before the trunk.
        def encoder(obs: torch.Tensor) -> torch.Tensor:
            return q.features_at(to_device(obs, dev), k)

        def make_memory(capacity: int) -> StreamReplay:
            return StreamReplay(capacity, workers=cfg.collector.num_collectors,
                                stream=lambda n: FeatureReplay(n, encoder, cfg.feature_dtype,
                                                               cfg.n_step, cfg.gamma))  # fmt: skip
    else:
        # Each sample is consumed by one update before the next is drawn: reuse its buffers.
        # Samples come uint8 in Q's memory layout; the recipe's observation transforms run on
        # them as on the live env's observation (env.extra_transforms).
        def make_memory(capacity: int) -> StreamReplay:
            return StreamReplay(capacity, cfg.env.frame_gap, cfg.collector.num_collectors,
                                reuse_sample_buffer=True, channels_last=q.cfg.channels_last,
                                transform=observation_transforms(cfg.env, offline=True))  # fmt: skip

    memory = make_memory(cfg.memory_frames)
    # rl.demo_share (DQfD after the hand-off): P's policy-evaluation transitions, all kept
    # (a slot more per episode end, and one per worker's open end), a share of every batch
    demos = make_memory(cfg.policy_eval_frames + 64 * cfg.collector.num_collectors) if (
        cfg.demo_share > 0 and cfg.il_init and cfg.policy_eval_frames
    ) else None  # fmt: skip
    driver = SafeAgent(q, cfg.epsilon, p, s if cfg.uses_safety else None, threshold or 0.0,
                       cfg.safety_hold, compile=cfg.compile, trunk_layers=k, anchor=cfg.anchor,
                       pe_epsilon=cfg.pe_epsilon if cfg.il_init else 0.0,
                       jump_period=cfg.jump_start_period,
                       jump_start=cfg.il_init and cfg.jump_start > 0)  # fmt: skip

    def q_values(sample):  # Q on a sample's s, as the loss reads it
        return q.from_features(sample["features"], k) if k else q(sample["observation"])

    # P's key from the trunk's features where P shares it (the IL arms): its head only
    p_features = k if driver.p_shares_trunk else 0

    def p_logits(td):  # P on a sample's s, or s' (td: its "next"); from the features if shared
        return p.from_features(td["features"], k) if p_features else p(td["observation"])

    def p_next_logits(sample):  # P on a sample's s' (rl.pe_target, the anchor)
        return p_logits(sample["next"])

    def p_pressed(sample):  # rl.pe_epsilon: the transitions whose key is P's greedy one
        with torch.no_grad():
            return p_logits(sample).argmax(-1) == sample["action"].argmax(-1)

    def next_unsafe(obs):  # rl.takeover_cost: S's verdict on a next state no step holds
        return run_frozen(s, obs).reshape(-1) < (threshold or 0.0)

    # R(s_t) of each collected batch at once, on the learner side (LearnedReward.forward):
    # batched it costs a fraction of a forward pass per decision, and is off the decision path.
    learned_reward = LearnedReward(r)
    judge_reward = LearnedReward(judge_net, out_key="judge_reward") if judge_net else None

    hooks.on_start(Loop(cfg, out_dir, q, p, r, s, optim, memory))
    frames, updates, credit, rows, epoch = 0, 0, 0.0, [], {}
    evals: list[dict[str, Any]] = []  # greedy evaluations (rl.eval_every), eval.csv's rows
    ckpt_path = out_dir / "checkpoint.pt"
    if ckpt_path.exists():
        ck = load_artifact(ckpt_path, "stage 5's resume checkpoint")
        if ck["arm"] != cfg.arm:
            raise ArtifactError(
                f"{out_dir} holds a {ck['arm']!r} run; use another --out for {cfg.arm!r}"
            )
        if ck.get("frozen_layers", 0) != k:
            raise ArtifactError(
                f"{out_dir} holds a run with rl.frozen_layers={ck.get('frozen_layers', 0)}; "
                f"resume it with that value, or use another --out for rl.frozen_layers={k}"
            )
        loss_fn.load_state_dict(ck["loss"])  # Q (theta) and its target (theta~)
        optim.load_state_dict(ck["optim"])
        target.load_state_dict(ck["target"])
        memory.load_state_dict(ck["memory"])
        if demos is not None and ck.get("demos"):
            demos.load_state_dict(ck["demos"])
        frames, updates, credit, rows = ck["frames"], ck["updates"], ck["credit"], ck["rows"]
        evals = ck.get("evals", [])
        hooks.load_state_dict(ck.get("hooks", {"hooks": [{}] * len(hooks.hooks)}))
        epoch = ck["epoch"]
        torch.set_rng_state(ck["rng"]["torch"])  # exploration and replay sampling
        random.setstate(ck["rng"]["python"])
    resumed_from = saved = frames  # saved: the frames of the last checkpoint
    if rows:  # a kill between the checkpoint and the CSV must not lose or repeat a row
        _write_csv(rows, out_dir / "metrics.csv")
    if evals:
        _write_csv(evals, out_dir / "eval.csv")

    def evaluate(log) -> None:
        """Greedy evaluation of the agent now (rl.eval_every); q_best.pt by evaluation R."""
        t = time.perf_counter()
        agent = SafeAgent.deployed(q, s if cfg.uses_safety else None, p, threshold or 0.0,
                                   cfg.safety_hold, trunk_layers=k, anchor=anchor)  # fmt: skip
        # the training's own seconds so far (evaluations excluded): learning per hour
        trained = sum(r["seconds_per_frame"] * (r["frames"] - (rows[i - 1]["frames"] if i else 0))
                      for i, r in enumerate(rows)) + epoch.get("seconds", 0.0)  # fmt: skip
        row = {"frames": frames, "updates": updates, "train_seconds": round(trained, 2),
               **evaluate_agent(agent, cfg, r)}  # fmt: skip
        row["eval_wall_seconds"] = round(time.perf_counter() - t, 2)
        if cfg.anchoring:  # the anchor this evaluation drove with (rl.anchor_anneal moves it)
            row["anchor_tau"], row["anchor_beta"] = anchor
            row["anchor_scale"] = scale
        q.train()
        best = max((e["eval_avg_reward"] for e in evals), default=-math.inf)
        evals.append(row)
        _write_csv(evals, out_dir / "eval.csv")
        log_row(log, row, by="frames")
        if row["eval_avg_reward"] > best:  # R selects, never truth: the agent cannot see it
            save_network(q, out_dir / "q_best.pt", "rl", row,
                         extra={"arm": cfg.arm, "frames": frames})  # fmt: skip
        anneal(row)

    def anneal(row) -> None:
        """rl.anchor_anneal: the anchor after this evaluation, from Q's R against P's."""
        nonlocal scale, anchor
        # after the hand-off (Q drove), and not at the run's end: q.pt keeps the anchor it used
        if annealing and cfg.policy_eval_frames < row["frames"] < cfg.frames:
            scale = anneal_anchor(row["anchor_scale"], row["eval_avg_reward"], p_level,
                                  cfg.anchor_anneal)  # fmt: skip
            anchor = (cfg.anchor[0] * scale, cfg.anchor[1] * scale)
            driver.anchor = anchor  # the acting agent's buffer: workers get it with the weights

    if cfg.eval_every and p is not None and not (out_dir / "p_eval.json").exists():
        # P once per run, by the same protocol (greedy, and with the training epsilon)
        watch = (s, threshold) if s is not None and threshold is not None else None
        write_json(out_dir / "p_eval.json", evaluate_policy_p(p, cfg, r, progress, watch))
    # rl.anchor_anneal: the anchor's scale follows Q's evaluations against P's on their starts
    # (anchor: the learner's copy of the driver's buffer, off the update's path)
    scale, anchor, annealing = 1.0, cfg.anchor, cfg.anchoring and cfg.anchor_anneal < 1
    if annealing:
        p_level = _p_level(out_dir / "p_eval.json", cfg.eval_runs)
        if evals:  # resumed: the scale the last evaluation left
            anneal(evals[-1])

    def checkpoint() -> None:
        nonlocal saved
        save_atomic(
            {
                "arm": cfg.arm,
                "frozen_layers": k,
                "loss": loss_fn.state_dict(),
                "optim": optim.state_dict(),
                "target": target.state_dict(),
                "memory": memory.state_dict(),
                "demos": demos.state_dict() if demos is not None else None,
                "frames": frames,
                "updates": updates,
                "credit": credit,
                "rows": rows,
                "evals": evals,
                "hooks": hooks.state_dict(),
                "epoch": epoch,
                "rng": {"torch": torch.get_rng_state(), "python": random.getstate()},
            },
            ckpt_path,
        )
        saved = frames
        if rows:
            _write_csv(rows, out_dir / "metrics.csv")
            plot_rl_curves(rows, out_dir / "rl_curves.png", f"RL ({cfg.arm})")

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=cfg.frames, initial=frames, desc=f"rl {cfg.arm}", unit="frame", position=position
        )
    if frames < cfg.frames:
        # Only the safety arms get the module (in the driver): others ignore a safety.pt.
        evaluating = cfg.il_init and frames < cfg.policy_eval_frames
        set_policy_evaluation(q, driver, evaluating, k)
        driver.jump_horizon = cfg.jump_horizon_at(frames)
        # TorchRL's Collector in this process, in worker processes or on Ray actors
        # (cfg.collector); a resumed run drives on from fresh episodes (seed + frames).
        on_gpu = {} if dev.type == "cpu" else {"policy_device": dev, "env_device": "cpu",
                                               "storing_device": "cpu"}  # fmt: skip
        collector = make_collector(
            cfg.collector, functools.partial(make_rl_env, cfg), driver,
            cfg.frames_per_batch, cfg.frames - frames, seed=cfg.seed + frames, **on_gpu,
        )  # fmt: skip
        log = make_logger(logger, out_dir, fresh=not rows)
        t0 = time.perf_counter()
        fault = None  # a worker found dead at the weight push
        try:
            # watch_workers: a dead worker raises WorkerDied (collectors.py), within seconds
            for batch in watch_workers(collector):  # frames_per_batch decisions of the driver
                for worker, part in worker_batches(batch):  # each worker's frames in time order
                    learned_reward(part)  # ("next", "reward") = R(s_t), the only reward there is
                    part = takeover_cost(part, cfg.takeover_cost, next_unsafe)
                    memory.extend(part, worker)
                    if demos is not None and evaluating:  # P drove: DQfD's demonstrations
                        demos.extend(part, worker)
                if judge_reward is not None:  # for the metrics only: nothing learns from it
                    judge_reward(batch)
                for key, value in batch_sums(batch, evaluating, p, p_features).items():
                    epoch[key] = epoch.get(key, 0) + value
                frames += batch.numel()
                hooks.on_batch(batch, frames)
                credit += (cfg.pe_utd if evaluating else cfg.utd) * batch.numel()
                # the updates at the learner's thread count; acting (in-process) keeps its own
                with torch_threads(cfg.collector.learner_threads or 0):
                    while (
                        credit >= 1
                        and frames >= cfg.learning_starts
                        and len(memory) >= cfg.batch_size
                    ):
                        credit -= 1
                        shown = 0 if evaluating or demos is None else round(
                            cfg.demo_share * cfg.batch_size)  # fmt: skip
                        sample = memory.sample(cfg.batch_size - shown)  # (s, a, R(s), s') ~ B
                        if shown:  # DQfD: a share of P's own transitions, kept since PE
                            shown_td = demos.sample(shown)
                            shown_td["stream"] += len(memory.streams)  # their own target cache
                            sample = torch.cat([sample, shown_td])
                        sample = to_device(sample, dev)
                        if cfg.restart == "penalty":
                            restart_penalty(sample, cfg.gamma)
                        if evaluating and cfg.pe_target != "max":  # the value of P, not of greedy Q
                            sample.set(
                                PE_POLICY_KEY, pe_policy(sample, cfg.pe_target, p_next_logits)
                            )
                        if not evaluating and cfg.anchoring:  # P anchors a' (rl.anchor_*)
                            with torch.no_grad():
                                offset = anchor_offset(p_next_logits(sample), *anchor)
                            sample.set(ANCHOR_KEY, offset)
                        loss = td_loss = loss_fn(sample)["loss"]
                        if evaluating and cfg.pe_margin > 0:  # on P's keys (P drove)
                            mine = None if not cfg.pe_epsilon else p_pressed(sample)
                            loss = loss + margin_loss(q_values(sample), sample["action"],
                                                      cfg.pe_margin, mine)  # fmt: skip
                        if shown and cfg.pe_margin > 0:  # DQfD's margin, on P's keys only
                            mine = (
                                torch.arange(cfg.batch_size, device=dev) >= cfg.batch_size - shown
                            )
                            loss = loss + margin_loss(q_values(sample), sample["action"],
                                                      cfg.pe_margin, mine)  # fmt: skip
                        loss = hooks.on_loss(sample, loss, evaluating)
                        optim.zero_grad(set_to_none=True)
                        loss.backward()
                        optim.step()
                        target.step()  # theta~ <- theta once per iteration
                        updates += 1
                        epoch["loss"] = epoch.get("loss", 0.0) + td_loss.item()
                        epoch["updates"] = epoch.get("updates", 0) + 1
                try:
                    push_policy_weights(collector)  # workers act with the new Q (no-op in-process)
                except WorkerDied as err:  # this batch's accounting completes and is saved first
                    fault = err
                epoch["seconds"] = epoch.get("seconds", 0.0) + time.perf_counter() - t0
                t0 = time.perf_counter()  # the seconds include collecting the batch
                if frames % cfg.epoch_frames == 0 or frames == cfg.frames:
                    rows.append(epoch_row(epoch, len(rows), frames, updates))
                    hooks.on_epoch(rows[-1])
                    epoch = {}
                    log_row(log, rows[-1], by="frames")
                if cfg.eval_every and (frames % cfg.eval_every == 0 or frames == cfg.frames):
                    evaluate(log)
                    t0 = time.perf_counter()  # an evaluation's time is not the training's
                if (
                    fault is not None
                    or frames % cfg.checkpoint_frames == 0
                    or frames % cfg.epoch_frames == 0
                    or frames == cfg.frames
                ):
                    checkpoint()
                if fault is not None:
                    raise fault
                evaluating = cfg.il_init and frames < cfg.policy_eval_frames
                set_policy_evaluation(q, driver, evaluating, k)
                driver.jump_horizon = cfg.jump_horizon_at(frames)
                if bar is not None:
                    bar.update(batch.numel())
                    live = epoch_row(epoch, len(rows), frames, updates) if epoch else rows[-1]
                    bar.set_postfix({k: live[k] for k in LIVE}, refresh=False)
        except WorkerDied as err:
            if fault is None:  # found between batches: the last batch is whole, save it
                checkpoint()
            raise RunStopped(
                f"{err} at {frames} of {cfg.frames} frames; saved the run to {ckpt_path}: "
                "rerun the same command to resume from it"
            ) from err
        except KeyboardInterrupt as err:  # Ctrl-C, or SIGTERM (Terminated) from the CLI
            what, code = ("SIGTERM", 143) if isinstance(err, Terminated) else ("Ctrl-C", 130)
            where = (f"the last checkpoint, at {saved} frames, is {ckpt_path}: rerun the same "
                     "command to resume from it" if ckpt_path.exists()
                     else "no checkpoint yet: rerun the same command to start again")  # fmt: skip
            raise RunStopped(f"stopped by {what} at {frames} of {cfg.frames} frames; {where}",
                             code) from err  # fmt: skip
        finally:  # workers stop here, whatever ended the loop: no orphan, no leaked semaphore
            shutdown_collector(collector)
            close_logger(log)
    if bar is not None:
        bar.close()
    q.requires_grad_(True)
    metrics = {**(rows[-1] if rows else {}), "arm": cfg.arm, "conv_dtype": cfg.conv_dtype,
               "device": str(dev), "frozen_layers": k,
               "anchor_tau": anchor[0], "anchor_beta": anchor[1],
               "anchor_scale": scale}  # fmt: skip
    path = save_network(
        q, out_dir / "q.pt", "rl", metrics, extra={"arm": cfg.arm, "frames": frames}
    )
    hits = loss_fn.target_hits / max(1, loss_fn.target_lookups)  # this process's updates
    result = {**metrics, "rows": rows, "artifact": str(path), "resumed_from": resumed_from,
              "target_cache_hit_rate": round(hits, 4)}  # fmt: skip
    hooks.on_end(result)
    return result
