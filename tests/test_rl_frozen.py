"""Stage 5's fast path (rl.frozen_layers): a frozen trunk, features in the replay, the learner
on the rest of Q. Real highway-env episodes, real TorchRL collectors, losses and buffers."""

import pytest
import torch
from conftest import TINY_RL, random_nets
from tensordict import TensorDict

from steer_torchrl.artifacts import load_network
from steer_torchrl.checkpoint import ArtifactError, load_artifact
from steer_torchrl.models import FusedCNNs, PaperCNN, init_q_from_policy
from steer_torchrl.rl import RLConfig, SafeAgent, make_rl_env, rl
from steer_torchrl.rl.replay import FeatureReplay

TINY = TINY_RL
CONV_BLOCKS = [f"features.conv{i}.{w}" for i in range(1, 5) for w in ("weight", "bias")]
# float16 storage keeps Q's values to ~2e-4 of float32's on these networks (measured: 1.9e-4
# at k = 4, 1.0e-4 at k = 2); the bound leaves a margin, and would catch bfloat16 (~1e-3).
FLOAT16_ATOL = 5e-4


@pytest.fixture(scope="module")
def nets(tmp_path_factory):
    return random_nets(tmp_path_factory.mktemp("nets"), threshold=2.0)


def _blocks(state, k):
    return {n: state[n] for n in CONV_BLOCKS[: 2 * k]}


@pytest.mark.parametrize("k", [1, 2, 4])
def test_fused_pass_taps_the_trunk_and_the_split_network_is_the_network(k):
    torch.manual_seed(0)
    q, s = PaperCNN(head="q").eval().to_channels_last(), PaperCNN(head="safety").eval()
    x = torch.randint(0, 256, (3, 6, 144, 192), dtype=torch.uint8)
    values, score, features = FusedCNNs([q, s], tap=k)(x)
    with torch.no_grad():
        assert torch.equal(features, q.features_at(x, k))
        assert torch.allclose(values, q(x), atol=1e-6) and torch.allclose(score, s(x), atol=1e-6)
        assert torch.allclose(q.from_features(features, k), q(x), atol=1e-6)
        # a float16 row changes Q's values by less than the stated tolerance
        assert torch.allclose(q.from_features(features.half(), k), q(x), atol=FLOAT16_ATOL)


def test_agent_with_a_trunk_decides_as_the_full_agent_and_p_costs_its_head():
    torch.manual_seed(1)
    p, s = PaperCNN(head="policy", dropout=0.0), PaperCNN(head="safety")
    q = PaperCNN(head="q", dropout=0.0)
    init_q_from_policy(q, p)
    obs = torch.randint(0, 256, (12, 6, 144, 192), dtype=torch.uint8)
    with torch.no_grad():
        threshold = float(s.eval()(obs).median())
    fast = SafeAgent(q, 0.0, p, s, threshold, trunk_layers=4)
    full = SafeAgent(q, 0.0, p, s, threshold)
    assert fast.p_shares_trunk and not SafeAgent(PaperCNN(head="q"), 0.0, p, s,
                                                 trunk_layers=4).p_shares_trunk  # fmt: skip
    a = fast(TensorDict(observation=obs, batch_size=[12]))
    b = full(TensorDict(observation=obs, batch_size=[12]))
    assert 0 < int(a["safety", "takeover"].sum()) < 12
    for key in ("action", ("safety", "takeover")):
        assert torch.equal(a[key], b[key]), key
    assert torch.allclose(a["action_value"], b["action_value"], atol=1e-6)
    assert torch.equal(a["features"], q.features_at(obs, 4))
    # P drives (policy evaluation): its keys from the trunk's features are P's greedy keys
    fast.p_drives = True
    td = fast(TensorDict(observation=obs, batch_size=[12]))
    with torch.no_grad():
        assert torch.equal(td["action"].argmax(-1), p.eval()(obs).argmax(-1))


@pytest.mark.parametrize("k", [2, 4])
def test_q_on_a_stored_feature_row_is_q_on_its_observation(k):
    # Real episodes of the game, acted in by the fast agent; the memory's rows, s and s',
    # give Q's values on the observations they came from (float16 storage, stated tolerance).
    torch.manual_seed(2)
    cfg = RLConfig(arm="random", frozen_layers=k, **TINY)
    env = make_rl_env(cfg)
    q = PaperCNN(head="q", dropout=0.0).eval()
    agent = SafeAgent(q, 0.3, trunk_layers=k)
    env.set_seed(0)
    steps = env.rollout(60, agent, break_when_any_done=False)
    memory = FeatureReplay(100, lambda o: q.features_at(o, k))
    at = memory.extend(steps)
    ok = at[:-1]  # the last step's successor is not written yet
    got = memory.get(ok)
    with torch.no_grad():
        for key in ("features", ("next", "features")):
            obs = steps["observation" if key == "features" else ("next", "observation")][: len(ok)]
            assert got[key].dtype == torch.float16
            assert torch.allclose(q.from_features(got[key], k), q(obs), atol=FLOAT16_ATOL), key
    assert torch.equal(got["action"], steps["action"][: len(ok)])
    if k == 4:
        assert memory.nbytes < 100 * (16 * 6 * 9 * 2 + 200)  # ~1.7 KB a row, not 81 KB


@pytest.mark.parametrize(("arm", "k"), [("il_safety", 4), ("random", 2)])
def test_frozen_blocks_do_not_change_over_a_run(arm, k, nets, tmp_path):
    # learning starts after the first checkpoint (10 frames): that checkpoint holds Q's init
    cfg = RLConfig(arm=arm, frozen_layers=k, lr=1e-3, **{**TINY, "learning_starts": 20})
    first = {}

    res = rl(cfg, tmp_path, **nets, progress=False)
    q, art = load_network(tmp_path / "q.pt", head="q")
    assert res["updates"] > 0 and art["metrics"]["frozen_layers"] == k
    if arm.startswith("il"):
        first = load_network(nets["policy"])[0].state_dict()
    else:
        cfg0 = RLConfig(arm=arm, frozen_layers=k, **{**TINY, "frames": 10, "learning_starts": 20})
        rl(cfg0, tmp_path / "init", **nets, progress=False)  # same seed: Q's init, no update
        first = load_network(tmp_path / "init" / "q.pt", head="q")[0].state_dict()
    state = q.state_dict()
    for name, value in _blocks(first, k).items():
        assert torch.equal(state[name], value), name
    trainable = CONV_BLOCKS[2 * k] if k < 4 else "fc.weight"
    assert not torch.equal(state[trainable], first[trainable]), trainable


def test_resume_with_another_frozen_layers_is_a_user_error(nets, tmp_path):
    rl(RLConfig(arm="il", frozen_layers=4, **{**TINY, "frames": 10}), tmp_path, **nets,
       progress=False)  # fmt: skip
    with pytest.raises(ArtifactError, match="rl.frozen_layers=4"):
        rl(RLConfig(arm="il", **TINY), tmp_path, **nets, progress=False)


def test_bad_frozen_layers_is_refused():
    with pytest.raises(ValueError, match=r"rl.frozen_layers=5 is out of range: .* \[0, 4\]"):
        RLConfig(frozen_layers=5)
    with pytest.raises(ValueError, match="feature_dtype"):
        RLConfig(feature_dtype="int8")


@pytest.mark.parametrize(
    "collector",
    [
        {"backend": "async", "num_collectors": 2},
        pytest.param(
            {"backend": "ray", "num_collectors": 2, "ray_address": "local", "ray_num_cpus": 2},
            marks=pytest.mark.ray,
        ),
    ],
    ids=["async", "ray"],  # multiprocess shares async's workers: tests/test_rl.py runs it
)
def test_frozen_trunk_with_collector_workers(collector, nets, tmp_path):
    # the features are computed in the workers, where the agent acts, and reach the memory
    from steer_torchrl.rl.collectors import CollectorConfig

    cfg = RLConfig(arm="il_safety", frozen_layers=4,
                   collector=CollectorConfig(**collector), **TINY)  # fmt: skip
    res = rl(cfg, tmp_path, **nets, progress=False)
    assert res["frames"] == 30 and res["updates"] > 0 and res["takeover_fraction"] == 1.0
    streams = load_artifact(tmp_path / "checkpoint.pt")["memory"]["streams"]
    assert len(streams) == 2 and all(s["slots"]["features"].shape[1:] == (16, 6, 9)
                                     for s in streams)  # fmt: skip


def test_frozen_trunk_transform_in_the_env_feeds_the_feature_memory():
    # The trunk as an env transform (models.FrozenTrunk, as TorchRL's R3MTransform): the
    # memory takes ("next", "features") from the batch and needs no encoder.
    from steer_torchrl.models import FrozenTrunk

    torch.manual_seed(4)
    q = PaperCNN(head="q", dropout=0.0).eval()
    env = make_rl_env(RLConfig(arm="random", **TINY)).append_transform(FrozenTrunk(q, 4))
    env.set_seed(1)
    steps = env.rollout(40, break_when_any_done=False)
    memory = FeatureReplay(100, encoder=None)
    got = memory.get(memory.extend(steps)[:-1])
    with torch.no_grad():
        want = q(steps["next", "observation"][:39])
        assert torch.allclose(q.from_features(got["next", "features"], 4), want, atol=FLOAT16_ATOL)
    with pytest.raises(KeyError, match="features"):
        FeatureReplay(10).extend(steps.exclude("features"))


@pytest.mark.parametrize("restart", ["terminal", "penalty"])
def test_frozen_trunk_with_the_restart_modes(restart, nets, tmp_path):
    res = rl(RLConfig(arm="random_safety", frozen_layers=4, restart=restart, **TINY), tmp_path,
             **nets, progress=False)  # fmt: skip
    assert res["frames"] == 30 and res["updates"] > 0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU (tools/gpu_check.sh)")
@pytest.mark.parametrize("k", [0, 4])
def test_stage_5_on_the_gpu_with_and_without_the_trunk(k, nets, tmp_path):
    # device=cuda: Q, the trunk and the acting policy on the GPU, the envs and the memory on
    # the CPU; the artifact loads anywhere.
    res = rl(RLConfig(arm="il_safety", frozen_layers=k, device="cuda", **TINY), tmp_path,
             **nets, progress=False)  # fmt: skip
    assert res["device"].startswith("cuda") and res["updates"] > 0
    q, _ = load_network(tmp_path / "q.pt", head="q")
    assert next(q.parameters()).device.type == "cpu"


def test_frozen_trunk_transform_declares_its_spec():
    from torchrl.envs.utils import check_env_specs

    from steer_torchrl.envs import make_env
    from steer_torchrl.models import FrozenTrunk

    env = make_env(network_input=True).append_transform(FrozenTrunk(PaperCNN(head="policy"), 2))
    assert env.observation_spec["features"].shape == (8, 33, 45)
    check_env_specs(env, seed=0)
    with pytest.raises(ValueError, match="blocks"):
        FrozenTrunk(PaperCNN(head="policy"), 5)
