"""Where the RL stage's frames come from: TorchRL's ``Collector`` in-process, in local worker
processes, or on Ray actors (beyond one machine).

One front door, :func:`make_collector`, turns a :class:`CollectorConfig` (the recipes'
``collector`` group, ``conf/collector/``) into TorchRL's
``Collector(..., backend=...)``:

===============  ==========================================  =================================
``backend``      TorchRL collector                           each batch
===============  ==========================================  =================================
``sync``         ``Collector`` in this process (default)     ``[T]`` of the one env
``multiprocess`` ``MultiSyncCollector`` (``backend="process",  ``[W, T / W]``: every worker's
                 sync=True``), spawned processes             slice, stacked in worker order
``async``        ``MultiAsyncCollector`` (``sync=False``)    ``[T]`` of whichever worker was
                                                             ready first
``ray``          ``RayCollector``: one ``Collector`` actor   ``[W, T / W]`` (``ray_sync``) or
                 per worker, local instance or a cluster     ``[T]`` of one worker
===============  ==========================================  =================================

``T`` is ``frames_per_batch``: every backend yields that many frames a batch, so the stage's
frame counts (epochs, checkpoints) mean the same whatever collects them.

What the learner has to know:

* **Weights.** Workers hold a copy of the policy. After Q's updates call
  :func:`push_policy_weights` (TorchRL's ``update_policy_weights_``): the parameters *and
  buffers* of the whole policy module go out (P's frozen ones too, ~1.4 MB, cheap). Python
  attributes (a ``bool`` flag on the module) do not: keep such state in a registered buffer.
  In-process it is a no-op (the collector runs the learner's own module).
* **Worker streams.** Each env gets a :class:`WorkerTag`: frames carry ``worker`` (int64
  ``[..., 1]``), so :func:`worker_batches` splits any backend's batch into per-worker,
  time-ordered ``[t]`` pieces (what a replay memory that checks frame continuity needs).
* **Seeds.** Worker ``w`` seeds its env (and, in a worker process, torch, numpy and
  ``random``) with :func:`worker_seed` ``(seed, w)``: worker 0 gets ``seed`` itself, so one
  in-process collector drives exactly as ``env.set_seed(seed)`` did; the others get distinct
  seeds derived from it.
* **Threads.** Each worker runs ``worker_threads`` torch threads (1: batch-1 inference is many
  small ops that extra threads slow down, see :mod:`steer_torchrl.threads`).
* **Faults.** A worker that dies (killed, out of memory, a lost Ray node) raises
  :class:`WorkerDied` in the learner within seconds, naming the worker and its exit signal
  or code: iterate :func:`watch_workers` ``(collector)`` rather than the collector, and push
  with :func:`push_policy_weights`. TorchRL has no API that replaces one worker, so the
  run stops there; stage 5 saves a checkpoint first.
* **Checkpoints.** Workers only step envs and run the policy; the learner's loop (this process)
  is the one place that saves. Code that can run on both sides can ask :func:`is_learner`.
  Worker processes are *spawned* and import the main module as ``__mp_main__``: scripts must
  keep their work under ``if __name__ == "__main__":``.

The env factory must pickle: a module-level function or a ``functools.partial`` of one over
picklable arguments (dataclass configs and ``nn.Module`` networks are), e.g.
``partial(make_rl_env, cfg, reward_net, safety_net, safe_policy, threshold)``. Lambdas work
too (TorchRL cloudpickles factories).

Examples:
    >>> from functools import partial
    >>> from steer_torchrl.rl.collectors import CollectorConfig, make_collector, worker_batches
    >>> from steer_torchrl.models import PaperCNN, make_qvalue_module
    >>> from steer_torchrl.rl import RLConfig, make_rl_env
    >>> env_fn = partial(make_rl_env, RLConfig(), PaperCNN(head="reward"))
    >>> policy = make_qvalue_module(PaperCNN(head="q"))
    >>> collector = make_collector(CollectorConfig(), env_fn, policy, 4, 8, seed=0)
    >>> [(w, b.shape) for batch in collector for w, b in worker_batches(batch)]
    [(0, torch.Size([4])), (0, torch.Size([4]))]
    >>> collector.shutdown()
"""

# No ``from __future__ import annotations``: OmegaConf reads CollectorConfig's annotations as
# real types, so the dataclass can serve as the recipes' ``collector`` schema.

import dataclasses
import datetime
import functools
import importlib.util
import inspect
import os
import queue
import random
import re
import signal
import threading
import time
import weakref
from collections.abc import Callable, Iterator, Mapping
from typing import Any, Dict, Optional  # noqa: UP035 -- OmegaConf needs typing's Dict/Optional

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.collectors import BaseCollector, Collector
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform
from torchrl.weight_update import SharedMemWeightSyncScheme

from steer_torchrl.ranges import Range, RangeError, check_ranges, ranged

__all__ = [
    "BACKENDS",
    "WORKER_ENV_VAR",
    "WORKER_KEY",
    "CollectorConfig",
    "WorkerDied",
    "WorkerEnv",
    "WorkerTag",
    "dead_worker",
    "is_learner",
    "make_collector",
    "push_policy_weights",
    "ray_init_config",
    "shutdown_collector",
    "watch_workers",
    "worker_batches",
    "worker_seed",
]

BACKENDS = ("sync", "multiprocess", "async", "ray")
#: The frame entry naming the worker that collected it.
WORKER_KEY = "worker"
#: Set (to the worker's index) in every collector worker process and Ray actor.
WORKER_ENV_VAR = "STEER_TORCHRL_COLLECTOR_WORKER"


@dataclasses.dataclass
class CollectorConfig:
    """How the RL stage collects frames (Hydra group ``collector``).

    Attributes:
        backend: ``sync`` (in-process), ``multiprocess`` (workers in lock step),
            ``async`` (first ready worker first) or ``ray`` (Ray actors).
        num_collectors: workers (envs); ``sync`` has exactly one.
        worker_threads: torch intra-op threads in each worker (1; 0 leaves torch's default).
        learner_threads: torch threads of the learner's updates (batch-32 convolutions,
            which threads do speed up on idle cores). With local
            workers, also the learner process's count; ``None``: in-process, the updates
            keep ``RLConfig.threads``; with workers, TorchRL's rule, the current count minus
            the workers (at least 1).
        ray_address: ``None``: Ray's own lookup (``RAY_ADDRESS``, else the cluster last
            started on this machine, else a new local instance); ``"local"``: always a new
            local instance; ``"auto"``: the running cluster, or fail; ``"HOST:6379"``: a
            cluster's head node, the learner on one of the nodes; ``"ray://HOST:10001"``: Ray
            Client. Either way each actor opens a torch.distributed (gloo) connection back to
            the learner's host for the weight pushes, so that host must be reachable.
        ray_num_cpus: CPUs of a new local instance (``None``: all cores). Not sent with a
            cluster address; with ``ray_address=None`` Ray refuses it if it finds a cluster.
        ray_sync: ``True``: every batch holds a slice of every worker, like
            ``multiprocess``; ``False``: one worker's batch, first ready first, like ``async``.
            With ``True`` the weights go over a gloo group, whose first push waits up to
            :data:`RAY_SYNC_TIMEOUT` for every actor (TorchRL's own wait is 60 s).
        ray_worker_cpus: CPUs each collector actor reserves (Ray places actors by it).
        ray_worker_memory_mb: memory each actor reserves (``None``: none reserved).
        ray_worker_resources: Ray custom resources each actor reserves, e.g.
            ``{"collector_node": 1}``: the actors go only to nodes started with that resource
            (``ray start --resources='{"collector_node": 2}'``), so the learner's node keeps its
            cores. Amounts ``> 0``; ``CPU``, ``GPU`` and ``memory`` are the fields above.
        ray_init: more ``ray.init`` keyword arguments, e.g. ``runtime_env`` (code and env
            vars for the cluster's nodes) or ``namespace``.
    """

    backend: str = "sync"
    num_collectors: int = ranged(1, ge=1, what="the workers")
    worker_threads: int = ranged(1, ge=0, what="each worker's torch threads (0: torch's default)")
    learner_threads: Optional[int] = ranged(None, ge=1, also=(None,), what="the learner's threads")  # noqa: UP045
    ray_address: Optional[str] = None  # noqa: UP045
    ray_num_cpus: Optional[int] = ranged(None, ge=1, also=(None,), what="the local instance's CPUs")  # noqa: UP045
    ray_sync: bool = False
    ray_worker_cpus: float = ranged(1.0, ge=0.0, what="the CPUs each actor reserves")
    ray_worker_memory_mb: Optional[int] = ranged(  # noqa: UP045
        None, ge=1, also=(None,), what="the memory each actor reserves"
    )
    #: name -> amount each actor reserves, each in RESOURCE_RANGE (> 0): _check_resources
    ray_worker_resources: Dict[str, float] = dataclasses.field(default_factory=dict)  # noqa: UP006
    ray_init: Dict[str, Any] = dataclasses.field(default_factory=dict)  # noqa: UP006

    def __post_init__(self) -> None:
        check_ranges(self, "collector.")
        self.ray_worker_resources = _check_resources(self.ray_worker_resources)
        if self.backend not in BACKENDS:
            raise ValueError(f"collector backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.backend == "sync" and self.num_collectors != 1:
            raise ValueError(
                f"backend 'sync' collects in this process with one env, got num_collectors="
                f"{self.num_collectors}; use backend 'multiprocess', 'async' or 'ray' for more"
            )

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any] | None) -> "CollectorConfig":
        """From a mapping (e.g. Hydra's ``cfg.collector``); unknown keys are errors."""
        from omegaconf import DictConfig, OmegaConf

        if isinstance(cfg, DictConfig):  # plain containers all the way down, for ray.init
            cfg = OmegaConf.to_container(cfg, resolve=True)
        cfg = dict(cfg or {})
        allowed = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(cfg) - allowed)
        if unknown:
            raise KeyError(f"unknown key(s) {unknown} in collector; allowed: {sorted(allowed)}")
        for key in ("ray_init", "ray_worker_resources"):
            if cfg.get(key) is not None:
                cfg[key] = dict(cfg[key])
        return cls(**cfg)

    @property
    def remote(self) -> bool:
        """Whether the envs run outside this process."""
        return self.backend != "sync"

    @property
    def lock_step(self) -> bool:
        """Whether every batch holds a slice of every worker (``[W, T / W]``)."""
        return self.backend == "multiprocess" or (self.backend == "ray" and self.ray_sync)


_RAY_BUILTIN = ("CPU", "GPU", "memory", "object_store_memory")
#: The range of each amount in ``collector.ray_worker_resources`` (a mapping: not ``ranged``).
RESOURCE_RANGE = Range(gt=0, what="a custom resource's amount")


def _check_resources(resources: Mapping[str, Any] | None) -> dict[str, float]:
    """``collector.ray_worker_resources`` as ``{name: float}``, or a one-line error.

    Examples:
        >>> _check_resources({"collector_node": 1})
        {'collector_node': 1.0}
        >>> _check_resources({"collector_node": 0})
        Traceback (most recent call last):
        ...
        steer_torchrl.ranges.RangeError: collector.ray_worker_resources['collector_node']=0 is out of range: a custom resource's amount must be > 0
    """
    if resources is None:
        return {}
    if not isinstance(resources, Mapping):
        raise TypeError(
            f"collector.ray_worker_resources must map resource names to amounts, e.g. "
            f"{{collector_node: 1}}, got {resources!r}"
        )
    out: dict[str, float] = {}
    for name, amount in resources.items():
        if not isinstance(name, str) or not name or name in _RAY_BUILTIN:
            raise ValueError(
                f"collector.ray_worker_resources: {name!r} is not a custom resource name "
                f"(CPU and memory are collector.ray_worker_cpus and ray_worker_memory_mb)"
            )
        if amount not in RESOURCE_RANGE:
            raise RangeError(
                f"collector.ray_worker_resources[{name!r}]={amount!r} is out of range: "
                f"{RESOURCE_RANGE.what} must be {RESOURCE_RANGE}"
            )
        out[name] = float(amount)
    return out


def is_learner() -> bool:
    """``False`` inside a collector worker (process or Ray actor), ``True`` elsewhere.

    Examples:
        >>> is_learner()
        True
    """
    return os.environ.get(WORKER_ENV_VAR) is None


def worker_seed(seed: int, worker: int) -> int:
    """Worker ``worker``'s seed: ``seed`` itself for worker 0, a distinct derived one otherwise.

    Derived with numpy's ``SeedSequence``, not ``seed + worker``: a resumed run reseeds with
    ``seed + frames``, and a linear rule would hand another run's worker the same stream.

    Examples:
        >>> worker_seed(7, 0), worker_seed(7, 1) != worker_seed(8, 0)
        (7, True)
    """
    if worker == 0:
        return int(seed)
    return int(np.random.SeedSequence([int(seed) % 2**32, int(worker)]).generate_state(1)[0])


class WorkerTag(Transform):
    """Write the collecting worker's index into every frame.

    Keys: writes ``worker`` (int64 ``[..., 1]``, constant) on reset and on every step; reads
    nothing (no truth, no pixels).

    Args:
        worker: the index to write.

    Examples:
        >>> from steer_torchrl.envs import make_env
        >>> env = make_env().append_transform(WorkerTag(3))
        >>> env.rollout(2)["next", "worker"].flatten().tolist()
        [3, 3]
    """

    def __init__(self, worker: int) -> None:
        super().__init__(in_keys=[], out_keys=[WORKER_KEY])
        self.worker = int(worker)

    def _tag(self, td: TensorDictBase) -> TensorDictBase:
        value = torch.full((*td.batch_size, 1), self.worker, dtype=torch.long, device=td.device)
        return td.set(WORKER_KEY, value)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._tag(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._tag(next_tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._tag(tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[WORKER_KEY] = Unbounded(
            shape=(*observation_spec.shape, 1), dtype=torch.long, device=observation_spec.device
        )
        return observation_spec


class WorkerEnv:
    """A worker's env factory: the user's factory, seeded, tagged, in a 1-thread worker.

    Called where the env lives: in this process for ``sync``, in the worker process or Ray
    actor otherwise, where it first marks the process as a worker (:func:`is_learner`),
    ignores SIGINT (the learner stops its workers), sets the torch thread count and seeds
    torch, numpy and ``random``. Picklable when
    ``create_env_fn`` is.

    Args:
        create_env_fn: returns the env (a TorchRL ``EnvBase``).
        worker: the worker's index.
        seed: the run's seed (the env gets :func:`worker_seed` of it); ``None`` leaves it.
        threads: torch threads in a worker process (0 leaves torch's default).
        remote: whether it is called in a worker (process or actor) rather than the learner.
    """

    def __init__(
        self,
        create_env_fn: Callable[..., EnvBase],
        worker: int = 0,
        seed: int | None = None,
        threads: int = 1,
        remote: bool = False,
    ) -> None:
        self.create_env_fn = create_env_fn
        self.worker, self.seed, self.threads, self.remote = int(worker), seed, int(threads), remote

    def __call__(self, **kwargs: Any) -> EnvBase:
        seed = None if self.seed is None else worker_seed(self.seed, self.worker)
        if self.remote:
            os.environ[WORKER_ENV_VAR] = str(self.worker)
            if threading.current_thread() is threading.main_thread():
                # Ctrl-C at a terminal reaches the whole process group. The learner stops the
                # workers itself; one interrupted on its own printed a KeyboardInterrupt
                # traceback from its exit finalizers beside the learner's one line.
                signal.signal(signal.SIGINT, signal.SIG_IGN)
            if self.threads:
                torch.set_num_threads(self.threads)
            if seed is not None:  # exploration (EGreedy draws from torch's global RNG)
                torch.manual_seed(seed)
                np.random.seed(seed % 2**32)
                random.seed(seed)
        env = self.create_env_fn(**kwargs)
        if seed is not None:
            env.set_seed(seed)
        return env.append_transform(WorkerTag(self.worker))

    def __repr__(self) -> str:
        return (
            f"WorkerEnv({self.create_env_fn!r}, worker={self.worker}, seed={self.seed}, "
            f"remote={self.remote})"
        )


def ray_init_config(cfg: CollectorConfig) -> dict[str, Any]:
    """``ray.init`` keyword arguments for ``cfg`` (used only if Ray is not initialised yet).

    A new local instance gets ``num_cpus=cfg.ray_num_cpus`` and no dashboard (on a small
    machine its processes cost a core); ``cfg.ray_init`` overrides either.

    Examples:
        >>> ray_init_config(CollectorConfig(backend="ray", ray_address="local", ray_num_cpus=2))
        {'address': 'local', 'num_cpus': 2, 'include_dashboard': False}
        >>> ray_init_config(CollectorConfig(backend="ray", ray_address="ray://head:10001"))
        {'address': 'ray://head:10001'}
    """
    out: dict[str, Any] = {"address": cfg.ray_address}
    if cfg.ray_address in (None, "local"):  # may start an instance: size it
        if cfg.ray_num_cpus is not None:
            out["num_cpus"] = int(cfg.ray_num_cpus)
        out["include_dashboard"] = False
    out.update(cfg.ray_init)
    return out


def make_collector(
    cfg: CollectorConfig | Mapping[str, Any] | None,
    create_env_fn: Callable[..., EnvBase],
    policy: nn.Module,
    frames_per_batch: int,
    total_frames: int,
    seed: int | None = None,
    **collector_kwargs: Any,
) -> BaseCollector:
    """TorchRL's collector for ``cfg``: iterate it for batches, ``shutdown()`` it at the end.

    Args:
        cfg: a :class:`CollectorConfig`, a mapping of its fields, or ``None`` (in-process).
        create_env_fn: the env factory (pickled to the workers unless ``sync``).
        policy: the acting module (``TensorDictModule``); workers get a copy, refreshed by
            :func:`push_policy_weights`.
        frames_per_batch: frames in every yielded batch (all workers together); lock-step
            backends need a multiple of ``num_collectors``.
        total_frames: frames until the iterator stops (a multiple of ``frames_per_batch``),
            or -1 for endless.
        seed: the run's seed: worker ``w``'s env gets :func:`worker_seed` ``(seed, w)``.
        **collector_kwargs: more ``Collector`` arguments (``exploration_type``, ...).

    Returns:
        The collector (a ``torchrl.collectors.BaseCollector``).

    Raises:
        ValueError: frame counts the backend cannot split.
        ImportError: ``ray`` asked for but not installed.
    """
    if not isinstance(cfg, CollectorConfig):
        cfg = CollectorConfig.from_mapping(cfg)
    n = int(cfg.num_collectors)
    if cfg.lock_step and frames_per_batch % n:
        raise ValueError(
            f"backend {cfg.backend!r} splits each batch of {frames_per_batch} frames evenly "
            f"across {n} workers; pick a frames_per_batch divisible by {n}"
        )
    if total_frames > 0 and total_frames % frames_per_batch:
        raise ValueError(
            f"total_frames={total_frames} is not a multiple of frames_per_batch={frames_per_batch}"
        )
    env_fns = [WorkerEnv(create_env_fn, w, seed, cfg.worker_threads, cfg.remote) for w in range(n)]
    scheme = None
    common = dict(frames_per_batch=frames_per_batch, total_frames=total_frames, **collector_kwargs)
    if cfg.backend == "sync":
        return Collector(env_fns[0], policy, **common)
    if cfg.backend in ("multiprocess", "async"):
        lock_step = cfg.backend == "multiprocess"
        options: dict[str, Any] = {"num_sub_threads": max(1, cfg.worker_threads)}
        if cfg.learner_threads is not None:
            options["num_threads"] = int(cfg.learner_threads)
        if lock_step:
            options["cat_results"] = "stack"
        scheme = _WatchedSharedMemScheme(**_process_weight_sync())  # TorchRL's, but for its wait
        try:
            collector = Collector(
                env_fns,
                policy,
                backend="process",
                num_collectors=n,
                sync=lock_step,
                backend_options=options,
                weight_sync_schemes={"policy": scheme},
                **common,
            )
        except BaseException:
            # A worker that dies starting up: left to the scheme's __del__, its shutdown runs
            # at interpreter exit, where its Queue.put cannot start a feeder thread and
            # waits for ever. Shut it down now, while threads still start.
            scheme.shutdown()
            raise
        scheme.watch = _watcher(collector)
        collector._deaths = _DeathOrder(collector.procs)  # noqa: SLF001 -- ours, for dead_worker
    else:
        if importlib.util.find_spec("ray") is None:
            raise ImportError(
                "backend 'ray' needs Ray: pip install 'steer-torchrl[ray]' (or 'ray[default]')"
            )
        if total_frames < 0:  # RayCollector stops at once on -1 (torchrl 0.14.1); endless is inf
            common["total_frames"] = float("inf")
        if cfg.ray_sync:  # the gloo group's wait, in the learner and (before its env) each actor
            _raise_ray_sync_timeout()
            env_fns = [functools.partial(_in_ray_actor, fn) for fn in env_fns]
        remote = {"num_cpus": cfg.ray_worker_cpus}
        if cfg.ray_worker_memory_mb is not None:
            remote["memory"] = int(cfg.ray_worker_memory_mb) * 1024**2
        if cfg.ray_worker_resources:  # Ray's custom resources: placement on the nodes having them
            remote["resources"] = dict(cfg.ray_worker_resources)
        collector = Collector(
            env_fns,
            policy,
            backend="ray",
            num_collectors=n,
            sync=cfg.ray_sync,
            backend_options={"ray_init_config": ray_init_config(cfg), "remote_configs": remote},
            **common,
        )
        collector._actors = list(collector.remote_collectors)  # noqa: SLF001 -- ours, for _ray_fault
        collector._actor_ids = [a._actor_id.hex() for a in collector._actors]  # noqa: SLF001
    push_policy_weights(collector)  # Ray connects its weight sync on the first push
    return collector


#: How long the learner and the actors of a ``ray_sync`` collector wait for each other at the
#: first weight push. TorchRL's Ray weight sync (``torchrl.weight_update._ray``) joins them in
#: a gloo process group with a fixed 60 s timeout (``_DIST_TIMEOUT``, no setting): an actor
#: that is still importing torch and building its env on a loaded machine misses it, and the
#: run stopped at its first push ("wait timeout ... keys: /weight-sync/...", twice on 2 cores).
RAY_SYNC_TIMEOUT = datetime.timedelta(minutes=10)


def _raise_ray_sync_timeout() -> None:
    """Raise TorchRL's module-level gloo timeout to :data:`RAY_SYNC_TIMEOUT` in this process.

    It is read when the group is made, so setting the module's attribute before the first
    push is enough; a TorchRL without it is left alone."""
    try:
        from torchrl.weight_update import _ray
    except ImportError:  # Ray is not installed: nothing waits
        return
    current = getattr(_ray, "_DIST_TIMEOUT", None)
    if isinstance(current, datetime.timedelta) and current < RAY_SYNC_TIMEOUT:
        _ray._DIST_TIMEOUT = RAY_SYNC_TIMEOUT  # noqa: SLF001 -- see RAY_SYNC_TIMEOUT


def _in_ray_actor(env_fn: Callable[[], EnvBase]) -> EnvBase:
    """A Ray actor's env, made after raising its gloo timeout (the actor makes its env in its
    constructor, before TorchRL connects its weight sync)."""
    _raise_ray_sync_timeout()
    return env_fn()


def _process_weight_sync() -> dict[str, Any]:
    """The worker processes' weight-sync options, named where TorchRL asks for a choice.

    TorchRL 0.15's default for a policy module, ``SharedMemWeightSyncScheme()`` without
    ``atomic``, warns (FutureWarning) that the default becomes ``atomic=True`` in 0.16. We keep
    what 0.14 does and 0.15's default still does, ``atomic=False`` (the workers read the
    learner's weights in place; :func:`push_policy_weights` after every batch is what the
    stage relies on either way), and say so, so that the run does not change under 0.16.
    0.14's scheme has no ``atomic``: there TorchRL's default is left as it is.
    """
    if "atomic" not in inspect.signature(SharedMemWeightSyncScheme).parameters:
        return {}
    return {"atomic": False}


class WorkerDied(RuntimeError):
    """A collector worker (a process or a Ray actor) died while the learner ran.

    Attributes:
        worker: its index (``None`` where Ray did not say which).
        how: how it ended: ``"killed by SIGKILL"``, ``"exit code 1"``, or Ray's account.
        pid: its process id, for a worker process (the number the kernel's OOM killer names
            in ``dmesg``); ``None`` for a Ray actor.

    Examples:
        >>> str(WorkerDied(1, "killed by SIGKILL", pid=4321))
        'collector worker 1 (pid 4321) died (killed by SIGKILL)'
        >>> str(WorkerDied(0, "unreachable, its node or process gone"))
        'collector worker 0 died (unreachable, its node or process gone)'
    """

    def __init__(self, worker: int | None, how: str, pid: int | None = None) -> None:
        self.worker, self.how, self.pid = worker, how, pid
        who = f"collector worker {'?' if worker is None else worker}"
        super().__init__(f"{who}{'' if pid is None else f' (pid {pid})'} died ({how})")

    def __reduce__(self):  # one arm per process (rl.parallel_arms): it crosses a pickle
        return (type(self), (self.worker, self.how, self.pid))


def _exit_text(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


def _stopped_by_torchrl(how: str) -> bool:
    # TorchRL's _check_for_faulty_process, on seeing one worker dead, calls terminate()
    # (SIGTERM) on the rest; a worker may also exit 0 on it.
    return how in ("killed by SIGTERM", "exit code 0")


def _cause_first(deaths: list[WorkerDied]) -> WorkerDied | None:
    """The death that caused the others, from deaths listed in the order they were seen.

    The first death that TorchRL's own shut-down (SIGTERM, or a clean exit 0 after it) cannot
    have made; where every death looks like one of TorchRL's, the first seen.

    Examples:
        >>> seen = [WorkerDied(0, "killed by SIGTERM"), WorkerDied(1, "killed by SIGKILL")]
        >>> _cause_first(seen).worker
        1
    """
    return next(
        (d for d in deaths if not _stopped_by_torchrl(d.how)), deaths[0] if deaths else None
    )


class _DeathOrder:
    """The order in which a collector's worker processes ended, seen as each one ends.

    One daemon thread per worker waits in ``os.waitid(..., WEXITED | WNOWAIT)``: woken by
    the kernel at the worker's death, it records the index and exit status without reaping
    the process, so that multiprocessing's own ``exitcode`` still works. TorchRL, on seeing
    one worker dead, terminates and closes the others (``_check_for_faulty_process``),
    after which their exit codes are gone and the order of the deaths cannot be told from
    the processes: this record keeps it.

    The order in the record is the order in which the threads got the GIL back, not quite
    the order of the deaths: on a loaded machine the thread of the worker that TorchRL
    terminated can get there first. So the cause is the first death that is not
    TorchRL's SIGTERM (:func:`_cause_first`), and the record's order decides only between
    deaths that all look like TorchRL's.
    """

    def __init__(self, procs) -> None:
        self.ended: list[WorkerDied] = []
        self._lock = threading.Lock()
        for i, proc in enumerate(procs):
            if proc.pid is not None:
                threading.Thread(target=self._wait, args=(i, proc.pid), daemon=True,
                                 name=f"steer-torchrl-worker-{i}-exit").start()  # fmt: skip

    def _wait(self, worker: int, pid: int) -> None:
        try:
            info = os.waitid(os.P_PID, pid, os.WEXITED | os.WNOWAIT)
        except OSError:  # reaped before this thread looked: the exit code still says
            return
        code = info.si_status if info.si_code == os.CLD_EXITED else -info.si_status
        with self._lock:
            self.ended.append(WorkerDied(worker, _exit_text(code), pid=pid))

    def first(self) -> WorkerDied | None:
        with self._lock:
            return _cause_first(self.ended)


def dead_worker(collector: BaseCollector) -> WorkerDied | None:
    """The dead worker process that caused a ``multiprocess`` or ``async`` collector's stop.

    From the deaths in the order seen, where the collector was made by :func:`make_collector`
    (its ``_DeathOrder``); otherwise from the processes' exit codes, where a worker that
    TorchRL itself terminated on seeing another one die (its own check sends SIGTERM to the
    rest) is named only if no other died.
    """
    deaths = getattr(collector, "_deaths", None)
    first = deaths.first() if deaths is not None else None
    if first is not None:
        return first
    dead: list[WorkerDied] = []
    for i, proc in enumerate(getattr(collector, "procs", ()) or ()):
        try:
            code = proc.exitcode
        except ValueError:  # closed by TorchRL: one it terminated itself
            continue
        if code is not None:
            dead.append(WorkerDied(i, _exit_text(code), pid=proc.pid))
    # a signal other than TorchRL's SIGTERM, or an error exit, before those TorchRL stopped
    dead.sort(key=lambda d: (_stopped_by_torchrl(d.how), not d.how.startswith("killed")))
    return _cause_first(dead)


def _ray_fault(collector: BaseCollector, err: BaseException) -> WorkerDied | None:
    """A Ray actor's death (``RayActorError``, directly or as the cause) as :class:`WorkerDied`."""
    if importlib.util.find_spec("ray") is None:
        return None
    from ray.exceptions import ActorUnavailableError, RayActorError

    while err is not None and not isinstance(err, RayActorError):
        err = err.__cause__ or err.__context__
    if err is None:
        return None
    worker = None
    actor_id = getattr(err, "actor_id", None)
    # The ids as make_collector found them: TorchRL's shutdown empties _remote_collectors.
    ids = getattr(collector, "_actor_ids", None) or [
        a._actor_id.hex() for a in getattr(collector, "_remote_collectors", ()) or ()
    ]
    if actor_id is not None and actor_id in ids:
        worker = ids.index(actor_id)
    text = " ".join(str(err).split())
    pid = re.search(r"\bpid: (\d+)", text)
    detail = re.search(
        r"Worker exit detail: (.*?)(?: There are some potential| The actor never|$)", text
    )
    how = "Ray actor" + (f" pid {pid.group(1)}" if pid else "")
    if detail:
        how += f": {detail.group(1).strip()}"
    elif isinstance(err, ActorUnavailableError):  # e.g. its node lost: Ray cannot reach it
        how += ": unreachable, its node or process gone"
    else:
        how += ": its process is gone"
    return WorkerDied(worker, how)


def _dead_ray_actor(collector: BaseCollector, grace: float) -> WorkerDied | None:
    """The first of a Ray collector's actors that no longer answers, as :class:`WorkerDied`.

    A weight push to a dead actor fails in gloo ("Connection closed by peer"), not with Ray's
    ``RayActorError``: each actor is then asked whether it is ready, and a dead one answers
    with the error that says which it is and how it died. One that is only slow is left be.
    """
    import ray
    from ray.exceptions import GetTimeoutError, RayActorError

    for actor in collector._actors:  # noqa: SLF001 -- ours (make_collector)
        try:
            ray.get(actor.__ray_ready__.remote(), timeout=grace)
        except RayActorError as err:
            return _ray_fault(collector, err)
        except GetTimeoutError:
            continue
    return None


def _fault(collector: BaseCollector, err: BaseException, grace: float = 3.0) -> WorkerDied | None:
    """What ``err``, raised by the collector, says about a dead worker (``None``: nothing).

    Reading a dead worker's last batch can fail before its exit code is known (a refused
    connection to its shared memory): wait up to ``grace`` seconds for the code."""
    if isinstance(err, WorkerDied):
        return err
    fault = _ray_fault(collector, err)
    if fault is None and getattr(collector, "_actors", None):
        fault = _dead_ray_actor(collector, grace)
    deadline = time.monotonic() + grace
    while fault is None and getattr(collector, "procs", None):
        fault = dead_worker(collector)
        if fault is not None or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    return fault


def _watcher(collector: BaseCollector) -> Callable[[], None]:
    ref = weakref.ref(collector)  # the collector holds the scheme that holds this

    def watch() -> None:
        live = ref()
        fault = dead_worker(live) if live is not None else None
        if fault is not None:
            raise fault

    return watch


class _WatchedSharedMemScheme(SharedMemWeightSyncScheme):
    """TorchRL's default weight sync for worker processes, whose wait for the workers'
    acknowledgements gives up on a dead worker.

    TorchRL 0.14.1's ``SharedMemWeightSyncScheme`` waits for each ack with a
    ``Queue.get()`` without timeout: a worker killed before it acknowledged hangs the
    learner for ever in the weight push. Here the wait polls, and between polls
    ``watch`` raises :class:`WorkerDied` for a dead worker. The rest is TorchRL's.
    """

    watch: Callable[[], None] | None = None

    def _wait_for_ack(self, worker_ids=None, timeout=None) -> None:
        if worker_ids is None:
            targets = list(self._ack_queues)
        else:
            targets = [worker_ids] if isinstance(worker_ids, int) else list(worker_ids)
        for idx in targets:
            while True:
                try:
                    self._ack_queues[idx].get(timeout=0.25)
                    break
                except queue.Empty:
                    if self.watch is not None:
                        self.watch()

    def __getstate__(self):  # the workers get the scheme; the watch stays with the learner
        state = super().__getstate__()
        state.pop("watch", None)
        return state


def watch_workers(collector: BaseCollector) -> Iterator[TensorDictBase]:
    """Iterate ``collector``'s batches; a dead worker raises :class:`WorkerDied`.

    TorchRL's iterators notice a dead worker themselves, but say so in ways that vary
    with timing (its process check, a refused connection to the dead worker's shared
    memory, a Ray ``ActorDiedError``): each becomes one :class:`WorkerDied` here.

    Examples:
        >>> for batch in watch_workers(collector):  # doctest: +SKIP
        ...     push_policy_weights(collector)
    """
    batches = iter(collector)
    while True:
        try:
            batch = next(batches)
        except StopIteration:
            return
        except Exception as err:
            fault = _fault(collector, err)
            if fault is None:
                raise
            raise fault from err
        yield batch


def shutdown_collector(collector: BaseCollector, grace: float = 5.0) -> None:
    """``collector.shutdown()``, and no worker process outlives it.

    After a worker died, TorchRL may have terminated the others without waiting for them
    (its async check closes them while they still run): each is waited for up to ``grace``
    seconds, then killed, so that none is left an orphan."""
    try:
        collector.shutdown()
    finally:
        for proc in getattr(collector, "procs", ()) or ():
            try:
                proc.join(grace)
                if proc.is_alive():
                    proc.kill()
                    proc.join(grace)
            except (ValueError, AssertionError):  # closed by TorchRL, or not started
                pass


def push_policy_weights(collector: BaseCollector, policy: nn.Module | None = None) -> None:
    """Send the learner's current policy weights (parameters and buffers) to the workers.

    Call it after the updates of each batch. ``policy`` defaults to the module the collector
    was built with (the learner's own, updated in place by the optimiser). Lock-step backends
    collect their next batch with the new weights; ``async`` and async Ray may hand over one
    batch per worker that was already under way with the previous ones.

    Raises:
        WorkerDied: a worker is dead (before the push, or while the push waited for it).

    Examples:
        >>> push_policy_weights(collector)  # doctest: +SKIP
    """
    if type(collector) is Collector:  # in-process: it runs the learner's own module
        return
    fault = dead_worker(collector)
    if fault is not None:
        raise fault
    try:
        if policy is None:
            collector.update_policy_weights_()
        else:
            collector.update_policy_weights_(policy)
    except Exception as err:
        fault = _fault(collector, err)
        if fault is None:
            raise
        raise fault from err


def worker_batches(batch: TensorDictBase) -> Iterator[tuple[int, TensorDictBase]]:
    """Split a batch of any backend into ``(worker, frames)``, each time-ordered ``[t]``.

    Handles ``[T]`` (in-process, or one worker's batch) and ``[W, t]`` (lock step).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> b = TensorDict({"worker": torch.tensor([[[0]] * 3, [[1]] * 3])}, [2, 3])
        >>> [(w, part.shape) for w, part in worker_batches(b)]
        [(0, torch.Size([3])), (1, torch.Size([3]))]
    """
    parts = batch.unbind(0) if batch.batch_dims == 2 else (batch,)
    if batch.batch_dims not in (1, 2):
        raise ValueError(f"expected a batch [T] or [W, T], got batch_size {batch.batch_size}")
    for part in parts:
        tag = part.get(WORKER_KEY, None)
        yield (0 if tag is None else int(tag.reshape(-1)[0])), part
