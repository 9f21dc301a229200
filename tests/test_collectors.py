"""Collectors: in-process, two spawned workers (lock step and async), a local Ray.

The policy is Q with a zeroed head, so its ``action_value`` is the head's bias whatever the
screen: a worker's frames show which weights it drove with.
"""

import importlib.util
from functools import partial

import pytest
import torch
from omegaconf import OmegaConf

from steer_torchrl.models import PaperCNN, make_qvalue_module
from steer_torchrl.pipeline import builtin_recipe_dirs
from steer_torchrl.rl import RLConfig, make_rl_env
from steer_torchrl.rl.collectors import (
    BACKENDS,
    WORKER_ENV_VAR,
    CollectorConfig,
    is_learner,
    make_collector,
    push_policy_weights,
    ray_init_config,
    worker_batches,
    worker_seed,
)

CONF = builtin_recipe_dirs()[1] / "collector"
SEED = 11
OLD, NEW = (1.0, 2.0, 3.0), (3.0, 2.0, 1.0)


def _set_q(q: PaperCNN, bias) -> None:
    with torch.no_grad():
        q.head.weight.zero_()
        q.head.bias.copy_(torch.tensor(bias))


@pytest.fixture
def setup():
    """An arm-free RL env factory (R only) and a greedy Q whose action values are OLD."""
    torch.manual_seed(0)
    env_fn = partial(make_rl_env, RLConfig(), PaperCNN(head="reward"))
    q = PaperCNN(head="q")
    _set_q(q, OLD)
    return env_fn, q, make_qvalue_module(q)


def _values(part) -> set[tuple[float, ...]]:
    return {tuple(v) for v in part["action_value"].tolist()}


def _first_frame(env_fn, policy) -> torch.Tensor:
    collector = make_collector(None, env_fn, policy, 2, 2, seed=SEED)
    try:
        return next(iter(collector))["observation"][0]
    finally:
        collector.shutdown()


def test_conf_files_are_collector_configs():
    names = sorted(p.stem for p in CONF.glob("*.yaml"))
    assert names == sorted(BACKENDS)
    schema = OmegaConf.structured(CollectorConfig)  # the dataclass works as a Hydra schema
    for name in names:
        text = (CONF / f"{name}.yaml").read_text()
        assert text.startswith("# "), f"{name}.yaml: first line says what it is"
        cfg = CollectorConfig.from_mapping(
            OmegaConf.merge(schema, OmegaConf.load(CONF / f"{name}.yaml"))
        )
        assert cfg.backend == name and cfg.remote == (name != "sync")
        assert type(cfg.ray_init) is dict  # plain containers, as ray.init wants them


def test_config_errors_say_what_to_do(setup):
    with pytest.raises(ValueError, match="one of"):
        CollectorConfig(backend="threads")
    with pytest.raises(ValueError, match="use backend 'multiprocess'"):
        CollectorConfig(backend="sync", num_collectors=2)
    with pytest.raises(KeyError, match="ray_adress"):
        CollectorConfig.from_mapping({"backend": "ray", "ray_adress": "auto"})
    env_fn, _, policy = setup
    with pytest.raises(ValueError, match="divisible by 2"):  # raised before any worker starts
        make_collector(
            CollectorConfig(backend="multiprocess", num_collectors=2), env_fn, policy, 5, 10
        )
    with pytest.raises(ValueError, match="multiple of frames_per_batch"):
        make_collector(None, env_fn, policy, 4, 10)


def test_seeds_learner_and_ray_options(monkeypatch):
    seeds = [worker_seed(SEED, w) for w in range(4)]
    assert (
        seeds[0] == SEED
        and len(set(seeds)) == 4
        and seeds == [worker_seed(SEED, w) for w in range(4)]
    )
    assert worker_seed(SEED, 1) != worker_seed(SEED + 1, 0)
    assert is_learner()
    monkeypatch.setenv(WORKER_ENV_VAR, "1")
    assert not is_learner()
    local = ray_init_config(CollectorConfig(backend="ray", ray_address="local", ray_num_cpus=2))
    assert local == {"address": "local", "num_cpus": 2, "include_dashboard": False}
    cluster = CollectorConfig(
        backend="ray", ray_address="auto", ray_num_cpus=2, ray_init={"namespace": "x"}
    )
    assert ray_init_config(cluster) == {"address": "auto", "namespace": "x"}


def test_ray_worker_resources_are_custom_resources_above_zero():
    cfg = CollectorConfig.from_mapping({"backend": "ray", "ray_worker_resources": {"node": 1}})
    assert (
        cfg.ray_worker_resources == {"node": 1.0} and CollectorConfig().ray_worker_resources == {}
    )
    with pytest.raises(ValueError, match=r"\['node'\]=0 is out of range: .* must be > 0"):
        CollectorConfig(backend="ray", ray_worker_resources={"node": 0})
    with pytest.raises(ValueError, match="'CPU' is not a custom resource name"):
        CollectorConfig(backend="ray", ray_worker_resources={"CPU": 1})


def test_in_process_collector_runs_the_learners_module(setup):
    env_fn, q, policy = setup
    collector = make_collector(CollectorConfig(), env_fn, policy, 3, 6, seed=SEED)
    batches = []
    for batch in collector:
        batches.append(batch)
        _set_q(q, NEW)
        push_policy_weights(collector)  # a no-op: the collector runs `policy` itself
    collector.shutdown()
    (w0, b0), (w1, b1) = (next(worker_batches(b)) for b in batches)
    assert (w0, w1, b0.shape, b1.shape) == (0, 0, torch.Size([3]), torch.Size([3]))
    assert _values(b0) == {OLD} and _values(b1) == {NEW}
    # worker 0's seed is the run's: the same first screen as the env seeded by hand
    env = make_rl_env(RLConfig(), PaperCNN(head="reward"))
    env.set_seed(SEED)
    assert torch.equal(env.reset()["observation"], b0["observation"][0])


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["multiprocess", "async"])
def test_two_worker_processes(backend, setup):
    env_fn, q, policy = setup
    first = _first_frame(env_fn, policy)  # in-process, seed SEED
    cfg = CollectorConfig(backend=backend, num_collectors=2)
    fpb = 4
    collector = make_collector(cfg, env_fn, policy, fpb, 16 * fpb, seed=SEED)
    seen: dict[int, list] = {0: [], 1: []}  # worker -> [(pushed yet, action values)]
    pushed, starts = False, {}
    try:
        for i, batch in enumerate(collector):
            assert batch.shape == ((2, fpb // 2) if backend == "multiprocess" else (fpb,))
            for w, part in worker_batches(batch):
                assert part.batch_dims == 1 and (part["worker"] == w).all()
                assert (part["next", "worker"] == w).all()
                starts.setdefault(w, part["observation"][0])
                seen[w].append((pushed, _values(part)))
            if not pushed and i >= 3 and all(seen.values()):  # both have driven with OLD
                _set_q(q, NEW)  # the learner's update, in place, in this process
                push_policy_weights(collector)
                pushed = True
            if pushed and all(seen[w][-1] == (True, {NEW}) for w in seen):
                break
    finally:
        collector.shutdown()
    # both workers collected, each its own trajectory from its own seed; worker 0 = in-process
    assert sorted(starts) == [0, 1] and not torch.equal(starts[0], starts[1])
    assert torch.equal(starts[0], first)
    for w, log in seen.items():
        assert log[0] == (False, {OLD}), f"worker {w} did not start with the learner's weights"
        assert log[-1] == (True, {NEW}), f"worker {w} never drove with the pushed weights: {log}"
        if backend == "multiprocess":  # lock step: the very next batch has the new weights
            assert [vals for was_pushed, vals in log if was_pushed][0] == {NEW}


@pytest.mark.slow
@pytest.mark.ray
@pytest.mark.skipif(
    importlib.util.find_spec("ray") is None, reason="needs ray (pip install -e '.[dev]')"
)
def test_ray_local_instance(setup):
    import ray

    env_fn, q, policy = setup
    cfg = CollectorConfig(
        backend="ray",
        num_collectors=2,
        ray_address="local",  # our own instance, never another job's cluster on this machine
        ray_num_cpus=2,
        ray_sync=True,
        ray_init={"log_to_driver": False},
    )
    collector = make_collector(cfg, env_fn, policy, 4, 16, seed=SEED)
    values = []
    try:
        for i, batch in enumerate(collector):
            assert batch.shape == (2, 2)
            parts = list(worker_batches(batch))
            assert [w for w, _ in parts] == [0, 1]
            assert not torch.equal(parts[0][1]["observation"][0], parts[1][1]["observation"][0])
            values.append([_values(p) for _, p in parts])
            if i == 1:
                _set_q(q, NEW)
                push_policy_weights(collector)
    finally:
        collector.shutdown()
    assert values == [[{OLD}, {OLD}]] * 2 + [[{NEW}, {NEW}]] * 2
    assert not ray.is_initialized()  # the collector started Ray, so it stopped it


@pytest.mark.slow
def test_worker_acts_with_pushed_channels_last_weights(setup):
    """The RL stage keeps Q NHWC with worker processes: the worker acts with the learner's NHWC
    conv weights, before and after an in-place update (worker processes share the weights'
    memory, so this holds even before the push the stage makes after each batch)."""
    env_fn, _, _ = setup
    torch.manual_seed(1)
    q = PaperCNN(head="q", dropout=0.0)  # as the stage's Q (RLConfig.q_dropout)
    q.to_channels_last()
    assert q.features.conv1.weight.is_contiguous(memory_format=torch.channels_last)
    policy = make_qvalue_module(q)
    collector = make_collector(CollectorConfig("async", 1), env_fn, policy, 4, 80, seed=SEED)

    def acted_with_q(batch) -> bool:
        with torch.no_grad():
            return torch.allclose(q(batch["observation"]), batch["action_value"], atol=1e-5)

    try:
        batches = iter(collector)
        assert acted_with_q(next(batches))
        with torch.no_grad():
            q.features.conv1.weight.mul_(-2.0)  # the learner's update, in place (as Adam's)
        push_policy_weights(collector)
        # async: a batch already in flight predates the update; a later one must not
        assert any(acted_with_q(b) for b in batches)
    finally:
        collector.shutdown()


def test_worker_processes_name_torchrls_weight_sync():
    # TorchRL 0.15 warns that SharedMemWeightSyncScheme's default becomes atomic=True in 0.16;
    # the worker processes keep 0.14's in-place weights, asked for by name (no warning).
    import inspect

    from torchrl.weight_update import SharedMemWeightSyncScheme

    from steer_torchrl.rl.collectors import _process_weight_sync, _WatchedSharedMemScheme

    kwargs = _process_weight_sync()
    if "atomic" not in inspect.signature(SharedMemWeightSyncScheme).parameters:  # 0.14
        assert kwargs == {}
        return
    assert kwargs == {"atomic": False}
    scheme = _WatchedSharedMemScheme(**kwargs)  # the scheme make_collector gives the workers
    assert isinstance(scheme, SharedMemWeightSyncScheme)
    assert scheme.atomic is False and scheme._warn_atomic_default is False


@pytest.mark.slow
def test_workers_act_with_the_pushed_anchor(setup):
    """rl.anchor_anneal changes SafeAgent's anchor between batches: the workers press the keys
    of the anchor the learner pushed. Q's greedy key is 2 everywhere (OLD); P's is 0, and at
    weight 50, log P decides."""
    from steer_torchrl.rl import SafeAgent

    env_fn, q, _ = setup
    p = PaperCNN(head="policy")
    with torch.no_grad():
        p.head.weight.zero_()
        p.head.bias.copy_(torch.tensor([5.0, 0.0, 0.0]))
    agent = SafeAgent(q, 0.0, p, anchor=(0.0, 50.0))
    cfg = CollectorConfig(backend="multiprocess", num_collectors=2)
    collector = make_collector(cfg, env_fn, agent, 4, 24, seed=SEED)
    keys = []
    try:
        for i, batch in enumerate(collector):
            keys.append(set(batch["action"].argmax(-1).reshape(-1).tolist()))
            if i == 1:
                agent.anchor = (0.0, 0.0)  # annealed away: Q's own keys
                push_policy_weights(collector)
    finally:
        collector.shutdown()
    assert keys == [{0}, {0}, {2}, {2}, {2}, {2}]
