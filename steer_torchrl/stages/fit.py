"""The supervised loop shared by stages 1-4: epochs, best-validation parameters, resume.

What the paper says of its supervised training: Adam, dropout, 80/20 split, "the network
parameters that achieved best validation accuracy were chosen". Each stage gives the model, a
loss and a score on batches of a :class:`~steer_torchrl.data.frames.FrameDataset`; this loop
does the rest, as any stage of this project should:

* a progress bar; per-epoch metrics in ``metrics.csv``; ``learning_curve.png``; the same
  rows in the run's TorchRL logger, step = epoch (:mod:`steer_torchrl.loggers`);
* ``checkpoint.pt`` after every epoch (model, optimiser, RNG states, rows, best so far),
  written atomically; a rerun of the same stage resumes after the last finished epoch;
* deterministic under a seed (shuffling uses its own generator; CPU kernels are).
"""

from __future__ import annotations

import csv
import dataclasses
import random
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from torch import nn

from steer_torchrl.atomic import atomic_open, atomic_path
from steer_torchrl.checkpoint import load_artifact, save_atomic
from steer_torchrl.data.frames import FrameDataset
from steer_torchrl.devices import check_device, resolve_device, to_device
from steer_torchrl.loggers import LoggerConfig, close_logger, log_row, make_logger
from steer_torchrl.ranges import check_ranges, ranged
from steer_torchrl.threads import torch_threads

__all__ = ["TrainConfig", "fit", "plot_curves", "seed_everything", "split"]

LossFn = Callable[[nn.Module, TensorDict], tuple[torch.Tensor, dict[str, float]]]


@dataclasses.dataclass
class TrainConfig:
    """Settings of a supervised stage's optimisation (paper: Adam, 80/20, best validation).

    Attributes:
        epochs: passes over the training set.
        batch_size: samples per Adam step.
        lr: Adam's learning rate.
        weight_decay: L2 penalty (Adam's).
        val_fraction: fraction of samples in validation (paper: 0.2).
        block_len: consecutive samples per split block (see ``block_split``).
        seed: seeds initialisation, the split and the shuffling.
        select: the validation metric whose best epoch is kept.
        threads: torch threads (0 leaves torch's default).
        device: where the network trains (:mod:`steer_torchrl.devices`: ``auto`` is the GPU
            where there is one). Batches move there from pinned memory; the network comes back
            to the CPU when ``fit`` returns, so its artifact loads anywhere.
    """

    epochs: int = ranged(5, ge=1, what="the epochs")
    batch_size: int = ranged(32, ge=1, what="the minibatch")
    lr: float = ranged(1e-3, gt=0.0, what="Adam's step")
    weight_decay: float = ranged(0.0, ge=0.0, what="the L2 penalty")
    val_fraction: float = ranged(0.2, gt=0.0, lt=1.0, what="the validation fraction")
    block_len: int = ranged(100, ge=1, what="samples per split block")
    seed: int = 0
    select: str = "accuracy"
    threads: int = ranged(0, ge=0, what="torch threads (0: torch's default)")
    device: str = "auto"

    def __post_init__(self) -> None:
        check_ranges(self)
        check_device(self.device)


def split(data: FrameDataset, cfg: TrainConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """The stage's train / validation indices: whole blocks, 5-sample gaps (FramePair's reach),
    made per recording.

    Each recording (one per track of a multi-track stage, DAgger's corrections, a round's
    labels) is split on its own with the same seed: every track gets its share of validation
    blocks, and adding a recording never moves another one's samples between train and
    validation (a P trained on the demonstrations alone has never seen the demonstrations'
    validation blocks of the aggregate).
    """
    from steer_torchrl.data.splits import block_split

    episode, rec = data.meta["episode"], data.meta.get("recording", None)
    if rec is None or int(rec.min()) == int(rec.max()):
        return block_split(episode, cfg.val_fraction, cfg.block_len, gap=5, seed=cfg.seed)
    train, val = [], []
    for r in torch.unique(rec).tolist():
        idx = torch.nonzero(rec == r).flatten()
        tr, va = block_split(episode[idx], cfg.val_fraction, cfg.block_len, gap=5, seed=cfg.seed)
        train.append(idx[tr])
        val.append(idx[va])
    return torch.cat(train).sort().values, torch.cat(val).sort().values


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _evaluate(
    model: nn.Module,
    data: FrameDataset,
    idx: torch.Tensor,
    loss_fn: LossFn,
    batch_size: int,
    device: torch.device,
):
    model.eval()
    totals: dict[str, float] = {}
    n = 0
    with torch.no_grad():
        for start in range(0, len(idx), batch_size * 4):
            part = idx[start : start + batch_size * 4]
            loss, stats = loss_fn(model, to_device(data.batch(part), device))
            for k, v in {"loss": float(loss.detach()), **stats}.items():
                totals[k] = totals.get(k, 0.0) + v * len(part)
            n += len(part)
    return {k: v / max(1, n) for k, v in totals.items()}


def plot_curves(
    rows: list[dict[str, Any]], path: Path, title: str, metric: str = "accuracy"
) -> None:
    """Training (solid red) and validation (dashed blue) curves, as the paper's Figure for R."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [r["epoch"] for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    for ax, key in zip(axes, ("loss", metric)):
        ax.plot(epochs, [r[f"train_{key}"] for r in rows], "r-", label="train")
        ax.plot(epochs, [r[f"val_{key}"] for r in rows], "b--", label="validation")
        ax.set_xlabel("epoch")
        ax.set_ylabel(key)
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle(title)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
        plt.close(fig)


def _write_csv(rows: list[dict[str, Any]], path: Path) -> None:
    with atomic_open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def fit(
    name: str,
    model: nn.Module,
    data: FrameDataset,
    train_idx: torch.Tensor,
    val_idx: torch.Tensor,
    loss_fn: LossFn,
    cfg: TrainConfig,
    out_dir: str | Path,
    progress: bool = True,
    params: list[nn.Parameter] | None = None,
    logger: LoggerConfig | None = None,
) -> dict[str, Any]:
    """Train ``model`` and keep its best-validation parameters (loaded into it on return).

    Args:
        name: the stage's name (titles, progress bar).
        model: the network; its state is resumed from ``out_dir/checkpoint.pt`` if there.
        data: the samples; ``train_idx`` / ``val_idx`` index them.
        loss_fn: ``(model, batch) -> (loss, {metric: value})``; must report ``cfg.select``.
        cfg: optimisation settings.
        out_dir: where ``metrics.csv``, ``learning_curve.png`` and ``checkpoint.pt`` go.
        progress: show a progress bar.
        params: the parameters to optimise (default: all of the model's).
        logger: also log each epoch's row there (experiment: ``out_dir``'s path in the run).

    Returns:
        ``{"best_epoch", "best": {val metrics}, "rows": [...], "resumed_from": epoch}``.
    """
    # cfg.threads for this training only: a stage that set it for good (DAgger trains with
    # 1) made every later stage of the same process train with it, so that R and S depended
    # on whether the recipe ran in one command or two.
    with torch_threads(cfg.threads):
        return _fit(name, model, data, train_idx, val_idx, loss_fn, cfg, Path(out_dir),
                    progress, params, logger)  # fmt: skip


def _fit(name, model, data, train_idx, val_idx, loss_fn, cfg, out_dir, progress, params, logger):
    out_dir.mkdir(parents=True, exist_ok=True)
    device = resolve_device(cfg.device)
    model.to(device)
    optim = torch.optim.Adam(params or model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    rows: list[dict[str, Any]] = []
    best_state, best_score, best_epoch, start_epoch = None, -float("inf"), -1, 0
    ckpt_path = out_dir / "checkpoint.pt"
    if ckpt_path.exists():
        ckpt = load_artifact(ckpt_path, f"{name}'s resume checkpoint")
        model.load_state_dict(ckpt["model"])
        optim.load_state_dict(ckpt["optim"])
        gen.set_state(ckpt["generator"])
        torch.set_rng_state(ckpt["torch_rng"])
        rows, best_state, best_score = ckpt["rows"], ckpt["best_state"], ckpt["best_score"]
        best_epoch, start_epoch = ckpt["best_epoch"], ckpt["epoch"] + 1
    steps = (len(train_idx) + cfg.batch_size - 1) // cfg.batch_size
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.epochs * steps, initial=start_epoch * steps, desc=name, unit="step")
    log = make_logger(logger, out_dir, fresh=start_epoch == 0) if start_epoch < cfg.epochs else None
    for epoch in range(start_epoch, cfg.epochs):
        t0 = time.perf_counter()
        model.train()
        order = train_idx[torch.randperm(len(train_idx), generator=gen)]
        sums: dict[str, float] = {}
        for s in range(steps):
            part = order[s * cfg.batch_size : (s + 1) * cfg.batch_size]
            loss, stats = loss_fn(model, to_device(data.batch(part), device))
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()
            loss_value = float(loss.detach())  # float(loss) would warn: it requires grad
            for k, v in {"loss": loss_value, **stats}.items():
                sums[k] = sums.get(k, 0.0) + v * len(part)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(epoch=epoch, loss=f"{loss_value:.3f}", refresh=False)
        train = {k: v / len(train_idx) for k, v in sums.items()}
        val = _evaluate(model, data, val_idx, loss_fn, cfg.batch_size, device)
        row = {"epoch": epoch}
        row |= {f"train_{k}": round(v, 6) for k, v in train.items()}
        row |= {f"val_{k}": round(v, 6) for k, v in val.items()}
        row["seconds"] = round(time.perf_counter() - t0, 2)
        rows.append(row)
        if val[cfg.select] > best_score:
            best_score, best_epoch = val[cfg.select], epoch
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        _write_csv(rows, out_dir / "metrics.csv")
        plot_curves(rows, out_dir / "learning_curve.png", f"{name}: learning curve", cfg.select)
        save_atomic(
            {
                "model": model.state_dict(),
                "optim": optim.state_dict(),
                "generator": gen.get_state(),
                "torch_rng": torch.get_rng_state(),
                "rows": rows,
                "best_state": best_state,
                "best_score": best_score,
                "best_epoch": best_epoch,
                "epoch": epoch,
            },
            ckpt_path,
        )
        log_row(log, row, by="epoch")
        if bar is not None:
            bar.set_postfix(epoch=epoch, **{f"val_{cfg.select}": f"{val[cfg.select]:.3f}"})
    if bar is not None:
        bar.close()
    close_logger(log)
    if best_state is not None:
        model.load_state_dict(best_state)
    model.to("cpu")
    best = {k[4:]: v for k, v in rows[best_epoch].items() if k.startswith("val_")} if rows else {}
    return {"best_epoch": best_epoch, "best": best, "rows": rows, "resumed_from": start_epoch}
