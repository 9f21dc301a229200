"""Tests of steer_torchrl.models: the paper's CNN, its heads, wrappers and initialisation."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from steer_torchrl.models import (
    ACTION_NAMES,
    CNNConfig,
    ConvAutoencoder,
    Head,
    PaperCNN,
    action_spec,
    conv_output_shape,
    freeze_all_but,
    init_from,
    init_q_from_policy,
    make_policy_module,
    make_qvalue_module,
    make_reward_module,
    make_safety_module,
    policy_evaluation_parameters,
)

OBS = (6, 144, 192)
BATCH_SHAPES = [(), (2,), (2, 2)]
HEADS = ["policy", "reward", "safety", "q"]
TRUNK = [f"features.conv{i}.{p}" for i in range(1, 5) for p in ("weight", "bias")]
TRUNK += ["fc.weight", "fc.bias"]


def obs(*batch: int) -> torch.Tensor:
    return torch.rand(*batch, *OBS)


def td_of(*batch: int) -> TensorDict:
    return TensorDict({"observation": obs(*batch)}, list(batch))


def params(net: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {n: p.detach().clone() for n, p in net.named_parameters()}


# --- architecture -----------------------------------------------------------------------------


def test_flatten_size_is_16x6x9() -> None:
    # 144x192 -> (conv 4x4 valid, pool 2) x4: 141x189, 70x94, 67x91, 33x45, 30x42, 15x21, 12x18, 6x9
    assert conv_output_shape(CNNConfig()) == (16, 6, 9)
    assert PaperCNN().flat_features == 864


@pytest.mark.parametrize("head", HEADS)
def test_parameter_count_matches_the_paper(head: str) -> None:
    k = 1 if head in ("reward", "safety") else 3
    conv = (6 * (6 * 16) + 6) + (8 * (6 * 16) + 8) + (16 * (8 * 16) + 16) + (16 * (16 * 16) + 16)
    fc = 864 * 100 + 100
    expected = conv + fc + (100 * k + k)
    net = PaperCNN(head=head)
    assert sum(p.numel() for p in net.parameters()) == expected
    assert expected == (94337 if k == 3 else 94135)


def test_forward_flops_match_hand_count() -> None:
    from torch.utils.flop_counter import FlopCounterMode

    # MACs per sample: conv = Cout*Cin*16*Hout*Wout at the sizes above, then FC and head.
    macs = 6 * 6 * 16 * 141 * 189 + 8 * 6 * 16 * 67 * 91 + 16 * 8 * 16 * 30 * 42
    macs += 16 * 16 * 16 * 12 * 18 + 864 * 100 + 100 * 3
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        PaperCNN()(obs(1))
    assert counter.get_total_flops() == 2 * macs


def test_parameter_names_are_stable() -> None:
    names = [n for n, _ in PaperCNN().named_parameters()]
    assert names == TRUNK + ["head.weight", "head.bias"]
    assert [n for n, _ in ConvAutoencoder().features.named_parameters()] == [
        n.removeprefix("features.") for n in TRUNK[:8]
    ]


def test_paper_defaults() -> None:
    cfg = CNNConfig()
    assert (cfg.in_channels, cfg.height, cfg.width) == OBS
    assert cfg.conv_channels == (6, 8, 16, 16)
    assert (cfg.kernel_size, cfg.pool_size, cfg.fc_units) == (4, 2, 100)
    assert cfg.head is Head.POLICY and cfg.num_outputs == 3
    assert 0 < cfg.dropout < 1
    net = PaperCNN()
    assert net.dropout.p == cfg.dropout
    # Glorot (Lasagne's default): zero biases.
    assert all(not m.bias.detach().any() for m in (net.fc, net.head, net.features.conv1))


def test_config_overrides_and_validation() -> None:
    net = PaperCNN(CNNConfig(height=64, width=80), head="q", dropout=0.0)
    assert net.head_type is Head.Q and net.cfg.height == 64
    assert net(torch.rand(3, 6, 64, 80)).shape == (3, 3)
    with pytest.raises(ValueError):
        CNNConfig(head="value")
    with pytest.raises(ValueError):
        CNNConfig(dropout=1.0)
    with pytest.raises(ValueError):
        conv_output_shape(CNNConfig(height=20, width=20))
    with pytest.raises(ValueError):
        PaperCNN()(torch.rand(144, 192))


@pytest.mark.parametrize("batch", BATCH_SHAPES)
@pytest.mark.parametrize("head", HEADS)
def test_output_shapes(head: str, batch: tuple[int, ...]) -> None:
    net = PaperCNN(head=head).eval()
    k = 1 if head in ("reward", "safety") else 3
    assert net(obs(*batch)).shape == (*batch, k)
    assert net.trunk(obs(*batch)).shape == (*batch, 100)


def test_batched_equals_unbatched() -> None:
    net = PaperCNN(head="q").eval()
    x = obs(2, 3)
    with torch.no_grad():
        y = net(x)
        torch.testing.assert_close(y[1, 2], net(x[1, 2]), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("head", ["reward", "safety"])
def test_tanh_range(head: str) -> None:
    net = PaperCNN(head=head).eval()
    with torch.no_grad():
        net.head.weight.mul_(1e3)  # saturate: the output must still lie in [-1, 1]
        net.head.bias.fill_(0.0)
        y = net(obs(8))
    assert float(y.abs().max()) <= 1.0
    assert float(y.abs().max()) > 0.99


def test_q_head_is_linear() -> None:
    net = PaperCNN(head="q").eval()
    with torch.no_grad():
        net.head.weight.zero_()
        net.head.bias.copy_(torch.tensor([5.0, -7.0, 0.5]))
        y = net(obs(2))
    torch.testing.assert_close(y, torch.tensor([[5.0, -7.0, 0.5]] * 2))


def test_channels_last_gives_the_same_outputs() -> None:
    torch.manual_seed(0)
    a = PaperCNN(head="q").eval()
    b = PaperCNN(head="q", channels_last=True).eval()
    b.load_state_dict(a.state_dict())
    assert b.features.conv2.weight.is_contiguous(memory_format=torch.channels_last)
    x = obs(2)
    with torch.no_grad():
        torch.testing.assert_close(a(x), b(x), rtol=1e-4, atol=1e-5)


def test_dropout_only_in_training() -> None:
    net = PaperCNN(head="q")
    x = obs(4)
    with torch.no_grad():
        net.train()
        a, b = net(x), net(x)
        net.eval()
        c, d = net(x), net(x)
    assert not torch.equal(a, b)
    assert torch.equal(c, d)


# --- determinism ------------------------------------------------------------------------------


def test_determinism_under_manual_seed() -> None:
    torch.manual_seed(0)
    a = PaperCNN(head="q")
    torch.manual_seed(0)
    b = PaperCNN(head="q")
    torch.manual_seed(1)
    c = PaperCNN(head="q")
    for (n, pa), pb, pc in zip(a.named_parameters(), b.parameters(), c.parameters()):
        assert torch.equal(pa, pb), n
        if not n.endswith("bias"):  # biases start at zero for every seed
            assert not torch.equal(pa, pc), n
    x = obs(2)
    torch.manual_seed(3)
    ya = a.train()(x)
    torch.manual_seed(3)
    yb = b.train()(x)
    assert torch.equal(ya, yb)  # same dropout masks too


# --- TensorDict modules -----------------------------------------------------------------------


def make_all() -> dict[str, torch.nn.Module]:
    return {
        "policy": make_policy_module(PaperCNN(head="policy").eval()),
        "reward": make_reward_module(PaperCNN(head="reward").eval()),
        "safety": make_safety_module(PaperCNN(head="safety").eval()),
        "q": make_qvalue_module(PaperCNN(head="q").eval()),
    }


def test_modules_read_only_observation() -> None:
    for name, module in make_all().items():
        assert list(module.in_keys) == ["observation"], name
        keys = [k if isinstance(k, tuple) else (k,) for k in module.in_keys]
        assert not any(k[0] == "truth" for k in keys), name


def test_modules_ignore_truth_in_the_input() -> None:
    # Same observation, different truth: identical outputs (and truth left as it was).
    x = obs(2)
    for name, module in make_all().items():
        outs = []
        for lane in (0.0, 3.0):
            td = TensorDict({"observation": x, "truth": {"lane": torch.full((2, 1), lane)}}, [2])
            outs.append(module(td))
        for key in module.out_keys:
            assert torch.equal(outs[0][key], outs[1][key]), (name, key)


@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_module_keys_and_shapes(batch: tuple[int, ...]) -> None:
    m = make_all()
    td = m["policy"](td_of(*batch))
    assert td["logits"].shape == (*batch, 3)
    assert td["action"].shape == (*batch, 3)
    assert torch.equal(td["action"].sum(-1), torch.ones(batch, dtype=td["action"].dtype))
    # Deterministic interaction (the default) is the argmax of P.
    assert torch.equal(td["action"].argmax(-1), td["logits"].argmax(-1))
    td = m["reward"](td_of(*batch))
    assert td["reward"].shape == (*batch, 1)
    td = m["safety"](td_of(*batch))
    assert td["safety", "score"].shape == (*batch, 1)
    td = m["q"](td_of(*batch))
    assert td["action_value"].shape == (*batch, 3)
    assert td["chosen_action_value"].shape == (*batch, 1)
    assert td["action"].shape == (*batch, 3)
    chosen = (td["action_value"] * td["action"]).sum(-1, keepdim=True)
    torch.testing.assert_close(chosen, td["chosen_action_value"])
    assert torch.equal(td["action"].argmax(-1), td["action_value"].argmax(-1))


def test_policy_nll_backpropagates() -> None:
    actor = make_policy_module(PaperCNN(head="policy"))
    td = td_of(4)
    target = torch.nn.functional.one_hot(torch.tensor([0, 1, 2, 1]), 3)
    nll = -actor.get_dist(td).log_prob(target).mean()
    nll.backward()
    assert actor.module[0].module.features.conv1.weight.grad is not None
    torch.testing.assert_close(
        nll, torch.nn.functional.cross_entropy(td["logits"], target.argmax(-1))
    )


def test_action_spec_and_wrong_head() -> None:
    spec = action_spec()
    assert spec.shape == (3,) and len(ACTION_NAMES) == 3 and ACTION_NAMES[0] == "none"
    with pytest.raises(ValueError, match="head"):
        make_qvalue_module(PaperCNN(head="policy"))
    with pytest.raises(ValueError, match="head"):
        make_reward_module(PaperCNN(head="q"))


# --- initialisation ---------------------------------------------------------------------------


def test_init_from_copies_exactly_the_named_layers() -> None:
    torch.manual_seed(0)
    src, dst = PaperCNN(head="q"), PaperCNN(head="q")
    with torch.no_grad():  # distinct biases too, so "unchanged" and "copied" are told apart
        for p in src.parameters():
            p.add_(1.0)
    before = params(dst)
    copied = init_from(dst, src, layers=("features.conv2", "fc"))
    expected = ["features.conv2.weight", "features.conv2.bias", "fc.weight", "fc.bias"]
    assert copied == expected
    src_p = params(src)
    for n, p in dst.named_parameters():
        if n in copied:
            assert torch.equal(p, src_p[n]), n
        else:
            assert torch.equal(p, before[n]), n
            assert not torch.equal(p, src_p[n]), n


def test_init_from_default_is_the_trunk() -> None:
    p, r = PaperCNN(head="policy"), PaperCNN(head="reward")
    before = params(r)
    assert init_from(r, p) == TRUNK
    assert torch.equal(r.head.weight, before["head.weight"])
    s = PaperCNN(head="safety")
    assert init_from(s, p) == TRUNK


def test_init_from_autoencoder_encoder() -> None:
    ae, policy = ConvAutoencoder(), PaperCNN()
    copied = init_from(policy, ae, layers=("features",))
    assert copied == TRUNK[:8]
    for n in copied:
        assert torch.equal(policy.get_parameter(n), ae.get_parameter(n))
    with pytest.raises(KeyError, match="fc.weight"):
        init_from(policy, ae)  # the autoencoder has no FC100


def test_init_from_errors_leave_dst_untouched() -> None:
    dst = PaperCNN(head="q")
    before = params(dst)
    with pytest.raises(KeyError):
        init_from(dst, PaperCNN(), layers=("features", "fc2"))
    with pytest.raises(ValueError, match="shape"):
        init_from(dst, PaperCNN(head="reward"), layers=("features", "head"))
    with pytest.raises(ValueError, match="shape"):
        init_from(dst, PaperCNN(conv_channels=(6, 8, 16, 8)))
    for n, p in dst.named_parameters():
        assert torch.equal(p, before[n]), n


def test_init_q_from_policy() -> None:
    torch.manual_seed(0)
    policy = PaperCNN(head="policy")
    with torch.no_grad():
        policy.head.bias.fill_(0.3)
    q = PaperCNN(head="q")
    copied = init_q_from_policy(q, policy)
    assert copied == TRUNK
    for n in TRUNK:
        assert torch.equal(q.get_parameter(n), policy.get_parameter(n)), n
    for n in ("weight", "bias"):
        w, pw = getattr(q.head, n), getattr(policy.head, n)
        assert float(w.detach().abs().max()) <= 1e-3
        assert not torch.equal(w, pw)
    # A uniform draw, not zeros: 300 weights on [-1e-3, 1e-3] reach near both ends.
    w = q.head.weight.detach()
    assert float(w.max()) > 8e-4 and float(w.min()) < -8e-4
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    q2 = PaperCNN(head="q")
    init_q_from_policy(q, policy, generator=g1)
    init_q_from_policy(q2, policy, generator=g2)
    assert torch.equal(q.head.weight, q2.head.weight)


def test_policy_evaluation_parameters_are_fc_and_head() -> None:
    q = PaperCNN(head="q")
    got = policy_evaluation_parameters(q)
    want = [q.fc.weight, q.fc.bias, q.head.weight, q.head.bias]
    assert len(got) == len(want) and all(a is b for a, b in zip(got, want))


def test_freeze_all_but() -> None:
    q = PaperCNN(head="q")
    trainable = freeze_all_but(q, ("fc", "head"))
    assert trainable == ["fc.weight", "fc.bias", "head.weight", "head.bias"]
    assert {id(p) for p in q.parameters() if p.requires_grad} == {
        id(p) for p in policy_evaluation_parameters(q)
    }
    q(obs(2)).sum().backward()
    assert q.features.conv1.weight.grad is None and q.fc.weight.grad is not None
    with pytest.raises(KeyError):
        freeze_all_but(q, ("fc", "haed"))
    assert q.head.weight.requires_grad  # the failed call changed nothing
    q.requires_grad_(True)
    assert all(p.requires_grad for p in q.parameters())


# --- autoencoder ------------------------------------------------------------------------------


@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_autoencoder_shapes(batch: tuple[int, ...]) -> None:
    ae = ConvAutoencoder()
    x = obs(*batch)
    assert ae.encode(x).shape == (*batch, 16, 6, 9)
    with torch.no_grad():
        y = ae(x)
    assert y.shape == x.shape
    assert float(y.min()) >= 0.0 and float(y.max()) <= 1.0


def test_autoencoder_learns() -> None:
    torch.manual_seed(0)
    ae = ConvAutoencoder(height=64, width=80)
    # Structured frames (per-channel level + a ramp): pure noise is incompressible.
    ramp = torch.linspace(0, 1, 80)
    x = (torch.rand(4, 6, 1, 1) * 0.5 + 0.5 * ramp).expand(4, 6, 64, 80).contiguous()
    opt = torch.optim.Adam(ae.parameters(), lr=1e-2)
    losses = []
    for _ in range(20):
        loss = ae.loss(x)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.7 * losses[0]  # about 0.47x with seed 0


def test_fast_pool_equals_torch_pool_and_training_keeps_torch_gradients():
    from steer_torchrl.models.pool import MaxPool2x2

    x = torch.randn(3, 6, 141, 189)
    with torch.no_grad():  # the index-free path
        assert torch.equal(MaxPool2x2()(x), torch.nn.functional.max_pool2d(x, 2))
    xg = x.clone().requires_grad_(True)
    xr = x.clone().requires_grad_(True)
    g = torch.randn(3, 6, 70, 94)
    assert torch.equal(
        torch.autograd.grad(MaxPool2x2()(xg), xg, g)[0],
        torch.autograd.grad(torch.nn.functional.max_pool2d(xr, 2), xr, g)[0],
    )
    assert isinstance(PaperCNN().features.pool1, torch.nn.MaxPool2d)


@pytest.mark.parametrize("channels_last", [False, True])
def test_fused_networks_equal_each_network_alone(channels_last):
    from steer_torchrl.models import FusedCNNs

    torch.manual_seed(0)
    nets = [PaperCNN(head=h, channels_last=channels_last).eval() for h in ("safety", "q", "policy")]
    for shape in ((6, 144, 192), (1, 6, 144, 192), (2, 3, 6, 144, 192)):
        x = torch.rand(shape)
        with torch.no_grad():
            outs = FusedCNNs(nets)(x)
            for net, out in zip(nets, outs):
                assert torch.allclose(out, net(x), atol=1e-6), (net.head_type, shape)
    # Held by reference: a learning network's new weights are used at once.
    with torch.no_grad():
        nets[1].features.conv1.weight.add_(1.0)
        assert torch.allclose(FusedCNNs(nets)(x)[1], nets[1](x), atol=1e-5)
    with pytest.raises(ValueError, match="first layer"):
        FusedCNNs([nets[0], PaperCNN(head="q", kernel_size=3)])
    # Block-diagonal conv2..conv4 with networks of different widths, and of different depths
    # (which run one after the other).
    other = [PaperCNN(head="q", conv_channels=(6, 4, 12, 8)).eval(),
             PaperCNN(head="reward", conv_channels=(6, 8, 16)).eval()]  # fmt: skip
    for pair in ([nets[0], other[0]], [nets[0], other[1]]):
        with torch.no_grad():
            outs = FusedCNNs(pair)(x)
        for net, out in zip(pair, outs):
            assert torch.allclose(out, net(x), atol=1e-6)


def test_bfloat16_convolutions_mixed_precision():
    import copy

    from steer_torchrl.models import FusedCNNs

    torch.manual_seed(0)
    fp32 = PaperCNN(head="q", dropout=0.0, channels_last=True)
    bf16 = copy.deepcopy(fp32).set_conv_dtype("bfloat16")
    seen = {}
    bf16.features.conv1.register_forward_hook(lambda m, i, o: seen.update(conv1=o.dtype))
    bf16.fc.register_forward_hook(lambda m, i, o: seen.update(fc_in=i[0].dtype, fc=o.dtype))
    x = torch.rand(8, 6, 144, 192)
    a, b = fp32(x), bf16(x)
    # The convolutions ran in bf16, FC100 and the head in float32, the weights stay float32.
    assert seen == {"conv1": torch.bfloat16, "fc_in": torch.float32, "fc": torch.float32}
    assert b.dtype == torch.float32 and bf16.features.conv1.weight.dtype == torch.float32
    assert not torch.equal(a, b) and torch.allclose(a, b, atol=2e-2)
    a.sum().backward()
    b.sum().backward()
    for (name, p32), p16 in zip(fp32.named_parameters(), bf16.parameters()):
        assert p16.grad.dtype == torch.float32, name
        cos = torch.nn.functional.cosine_similarity(p32.grad.flatten(), p16.grad.flatten(), 0)
        assert cos > 0.99, (name, float(cos))
    # The fused decision pass runs in the networks' precision, as each would alone.
    s = PaperCNN(head="safety", channels_last=True, conv_dtype="bfloat16").eval()
    with torch.no_grad():
        values, score = FusedCNNs([bf16, s])(x[:1])
        assert torch.allclose(values, bf16(x[:1]), atol=1e-3)
        assert torch.allclose(score, s(x[:1]), atol=1e-3)
        assert not torch.equal(values, fp32(x[:1]))
    with pytest.raises(ValueError, match="first layer"):
        FusedCNNs([fp32, s])
    with pytest.raises(ValueError, match="conv_dtype must be one of"):
        CNNConfig(conv_dtype="half")
    # float32 does not switch off a caller's own autocast region.
    fp32.features.conv1.register_forward_hook(lambda m, i, o: seen.update(conv1=o.dtype))
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        fp32(x[:1])
    assert seen["conv1"] == torch.bfloat16
