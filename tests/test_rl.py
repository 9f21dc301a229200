"""Stage 5 (double DQN on R): every arm, IL initialisation, policy evaluation, SIGKILL resume."""

import csv
import importlib.util
import json
import math
import os
import signal
import subprocess
import sys
import time

import pytest
import torch
from conftest import TINY_RL, random_nets, stderr_once_stopped
from tensordict import TensorDict

from steer_torchrl.artifacts import load_network
from steer_torchrl.checkpoint import load_artifact
from steer_torchrl.cli import main
from steer_torchrl.devices import resolve_device
from steer_torchrl.models import PaperCNN
from steer_torchrl.rl import (
    ARMS,
    RLConfig,
    SafeAgent,
    batch_sums,
    make_learner,
    margin_loss,
    rl,
    set_policy_evaluation,
)

# Tiny budgets: 10-frame batches and epochs, 4-sample minibatches, one update per 2 frames.
TINY = TINY_RL
CONV = ("features.conv1.weight", "features.conv2.bias", "features.conv4.weight")


@pytest.fixture(scope="module")
def nets(tmp_path_factory):
    """Randomly initialised P, R, S artifacts; S's threshold 2 makes every state unsafe."""
    return random_nets(tmp_path_factory.mktemp("nets"), threshold=2.0)


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("arm", ARMS)
def test_every_arm_runs_a_tiny_budget(arm, nets, tmp_path):
    res = rl(RLConfig(arm=arm, **TINY), tmp_path, **nets, progress=False)
    rows = _rows(tmp_path / "metrics.csv")
    assert [r["epoch"] for r in rows] == ["0", "1", "2"]
    assert [r["frames"] for r in rows] == ["10", "20", "30"]
    assert (tmp_path / "rl_curves.png").stat().st_size > 1000
    q, art = load_network(tmp_path / "q.pt", head="q")
    assert art["extra"] == {"arm": arm, "frames": 30} and res["updates"] > 0
    assert res["takeover_fraction"] == (1.0 if arm.endswith("safety") else 0.0)
    evaluating = [float(r["policy_evaluation_fraction"]) for r in rows]
    assert evaluating == ([1.0, 0.0, 0.0] if arm.startswith("il") else [0.0, 0.0, 0.0])
    for key in ("avg_reward", "avg_action_value", "lane_fraction", "reward_lane_agreement",
                "q_p_agreement"):  # fmt: skip
        assert all(math.isfinite(float(r[key])) for r in rows), key
    assert all(0 <= float(r["q_p_agreement"]) <= 1 for r in rows)
    assert -1 <= res["avg_reward"] <= 1 and res["td_loss"] >= 0
    assert res["device"] == str(resolve_device("auto"))  # where it ran, recorded
    assert art["metrics"]["device"] == res["device"]


def test_q_p_agreement_compares_qs_greedy_key_with_ps():
    p = PaperCNN(head="policy").eval()
    obs = torch.rand(2, 3, 6, 144, 192)  # [workers, T, ...] as a 2-worker collector gives
    with torch.no_grad():
        logits = p(obs)
    n = obs.shape[0] * obs.shape[1]
    for values, expect in ((logits, n), (-logits, 0)):  # Q ranks keys as P does, or reversed
        b = TensorDict(
            {
                "observation": obs,
                "action_value": values,
                "truth": {"in_designated_lane": torch.ones(2, 3, 1, dtype=torch.bool)},
                "next": {
                    "reward": torch.zeros(2, 3, 1),
                    "restart_reason": torch.zeros(2, 3, 1, dtype=torch.long),
                    "truth": {
                        "off_road_event": torch.zeros(2, 3, 1, dtype=torch.bool),
                        "crash_event": torch.zeros(2, 3, 1, dtype=torch.bool),
                    },
                },
            },
            batch_size=[2, 3],
        )
        assert batch_sums(b, False, p)["q_p_agree"] == expect
        b["action"] = torch.nn.functional.one_hot(logits.argmax(-1), 3)  # P drove: its keys
        assert batch_sums(b, True, p)["q_p_agree"] == expect
        assert "q_p_agree" not in batch_sums(b, False)


def test_il_initialisation_is_wired_into_the_stage(nets, tmp_path):
    # lr 0: the saved Q is the initial Q.
    rl(RLConfig(arm="il", lr=0.0, **{**TINY, "frames": 20}), tmp_path, **nets, progress=False)
    p, _ = load_network(nets["policy"])
    q, _ = load_network(tmp_path / "q.pt", head="q")
    for name, value in q.state_dict().items():
        if name.startswith(("features.", "fc.")):
            assert torch.equal(value, p.state_dict()[name]), name
    assert q.head.weight.abs().max() <= 1e-3 and q.head.bias.abs().max() <= 1e-3
    assert not torch.equal(q.head.weight, p.head.weight)
    assert q.cfg.dropout == 0.0


def test_the_target_network_is_copied_every_target_update_interval_updates():
    # TorchRL 0.14's HardUpdate copies on the (interval + 1)-th step, 0.15's on the interval-th
    # (its off-by-one fix); make_learner asks for what gives rl.target_update_interval on either.
    _, loss_fn, target, _ = make_learner(
        RLConfig(target_update_interval=3), PaperCNN(head="q", dropout=0.0)
    )
    key = ("module", "0", "module", "head", "bias")
    online = loss_fn.value_network_params[key]
    theta_ = loss_fn.target_value_network_params[key]
    copied = []
    for _ in range(7):
        online.data += 1.0  # an optimiser step
        target.step()
        copied.append(torch.equal(online.data, theta_.data))
    assert copied == [False, False, True, False, False, True, False]


def test_policy_evaluation_gives_gradients_to_the_last_two_fc_layers_only():
    q, p = PaperCNN(head="q", dropout=0.0), PaperCNN(head="policy")
    actor, loss_fn, _, _ = make_learner(RLConfig(), q)
    driver = SafeAgent(q, 0.05, p)
    set_policy_evaluation(q, driver, True)
    obs = torch.rand(4, 6, 144, 192)
    batch = TensorDict(
        {
            "observation": obs,
            "action": torch.eye(3, dtype=torch.long)[[0, 1, 2, 0]],
            "next": {
                "observation": obs.flip(0),
                "reward": torch.rand(4, 1),
                "done": torch.zeros(4, 1, dtype=torch.bool),
                "terminated": torch.zeros(4, 1, dtype=torch.bool),
            },
        },
        batch_size=[4],
    )
    loss_fn(batch)["loss"].backward()
    with_grad = {
        n for n, x in q.named_parameters() if x.grad is not None and x.grad.abs().sum() > 0
    }
    assert with_grad == {"fc.weight", "fc.bias", "head.weight", "head.bias"}
    assert driver.p_drives
    set_policy_evaluation(q, driver, False)
    assert all(x.requires_grad for x in q.parameters()) and not driver.p_drives


def test_policy_evaluation_phase_leaves_the_trunk_as_p_made_it(nets, tmp_path):
    cfg = RLConfig(arm="il", lr=1e-3, **{**TINY, "frames": 20, "policy_eval_frames": 20})
    rl(cfg, tmp_path, **nets, progress=False)
    p, _ = load_network(nets["policy"])
    q, _ = load_network(tmp_path / "q.pt", head="q")
    for name in CONV:
        assert torch.equal(q.state_dict()[name], p.state_dict()[name]), name
    assert not torch.equal(q.fc.weight, p.fc.weight) and q.head.weight.abs().max() > 1e-3


@pytest.mark.faults  # SIGKILLs the learner in real time: CI's fault step (.ci/run)
@pytest.mark.parametrize("frozen_layers", [0, 4])
def test_sigkill_then_rerun_continues_the_run(frozen_layers, nets, tmp_path):
    # frozen_layers=4: the fast path's memory (feature rows, not screens) resumes as well
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "steer_torchrl", "rl", "--out", str(out), "--arm",
           "il_safety", "--policy", nets["policy"], "--reward", nets["reward"], "--safety",
           nets["safety"], "--no-progress", "--frozen-layers", str(frozen_layers)]  # fmt: skip
    for key, value in {**TINY, "frames": 60, "policy_eval_frames": 20}.items():
        cmd += [f"--{key.replace('_', '-')}", str(value)]
    env = {**os.environ, "SDL_VIDEODRIVER": "offscreen"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while not (out / "checkpoint.pt").exists():
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        assert time.monotonic() < deadline, "no checkpoint within 120 s"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "q.pt").exists(), "the run finished before it was killed"
    ck = load_artifact(out / "checkpoint.pt")
    at_kill = ck["frames"]
    assert 10 <= at_kill < 60 and ck["frozen_layers"] == frozen_layers
    slots = ck["memory"]["streams"][0]["slots"]
    assert ("features" if frozen_layers else "frame") in slots
    assert ("frame" if frozen_layers else "features") not in slots
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["resumed_from"] == at_kill and result["frames"] == 60
    rows = _rows(out / "metrics.csv")
    assert [int(r["epoch"]) for r in rows] == list(range(6))
    assert [int(r["frames"]) for r in rows] == [10, 20, 30, 40, 50, 60]
    assert [float(r["policy_evaluation_fraction"]) for r in rows] == [1, 1, 0, 0, 0, 0]
    q, art = load_network(out / "q.pt", head="q")
    assert art["extra"]["frames"] == 60
    if frozen_layers:  # the frozen blocks are still P's after the kill and the resume
        p = load_network(nets["policy"])[0].state_dict()
        for name in ("features.conv1.weight", "features.conv4.bias"):
            assert torch.equal(q.state_dict()[name], p[name]), name


def test_cli_help_and_config_errors(capsys, tmp_path):
    with pytest.raises(SystemExit) as exit_:
        main(["rl", "--help"])
    assert exit_.value.code == 0 and "--policy-eval-frames" in capsys.readouterr().out
    for bad, say in ((["--frames", "33"], "multiple of frames_per_batch"),
                     (["--conv-dtype", "half"], "invalid choice")):  # fmt: skip
        with pytest.raises(SystemExit) as exit_:
            main(["rl", "--out", str(tmp_path), *bad])
        err = capsys.readouterr().err
        assert exit_.value.code == 2 and say in err and "Traceback" not in err
    with pytest.raises(ValueError, match="multiple of frames_per_batch"):
        RLConfig(frames=25, frames_per_batch=10)
    with pytest.raises(ValueError, match="arm must be one of"):
        RLConfig(arm="nope")
    with pytest.raises(ValueError, match="needs reward="):
        rl(RLConfig(arm="il", **TINY), tmp_path, reward=PaperCNN(head="reward"))


def test_arms_without_safety_ignore_a_given_safety_module(nets, tmp_path):
    # A threshold of inf would make the arbiter take over everywhere, were it installed.
    res = rl(
        RLConfig(arm="il", safety_threshold=math.inf, **{**TINY, "frames": 20}),
        tmp_path,
        **nets,
        progress=False,
    )
    assert res["takeover_fraction"] == 0.0


def test_driver_safety_module_decides_as_the_arbiter_and_presses_p_s_key():
    # The driver's in-policy safety module must take the SafetyArbiter's decisions (threshold,
    # hold, reset) on the same states, and press P's greedy key where it takes over.
    from steer_torchrl.transforms import SafetyArbiter
    from steer_torchrl.transforms.safety_arbiter import greedy_keys

    torch.manual_seed(1)
    q, s, p = PaperCNN(head="q", dropout=0.0), PaperCNN(head="safety"), PaperCNN(head="policy")
    obs = torch.rand(12, 6, 144, 192)
    is_init = torch.zeros(12, dtype=torch.bool)
    is_init[[0, 7]] = True
    with torch.no_grad():
        threshold = float(s.eval()(obs).median())
    driver = SafeAgent(q, 0.0, p, s, threshold, hold=2)
    arbiter = SafetyArbiter(s, p, threshold, hold=2)
    got, want = [], []
    for t in range(12):
        td = driver(TensorDict(observation=obs[t], is_init=is_init[t : t + 1]))
        got.append(bool(td["safety", "takeover"]))
        ref = TensorDict(observation=obs[t])
        if is_init[t]:
            ref = arbiter._reset(None, ref)
        else:
            ref = arbiter._call(ref)
        want.append(bool(ref["safety", "takeover"]))
        assert torch.allclose(td["safety", "score"], ref["safety", "score"], atol=1e-6)
        key = greedy_keys(p, obs[t], torch.long) if got[-1] else None
        if key is None:
            with torch.no_grad():
                assert td["action"].argmax() == q(obs[t]).argmax()  # epsilon 0: Q's greedy key
        else:
            assert torch.equal(td["action"], key)
    assert got == want and 0 < sum(got) < 12


@pytest.mark.slow
def test_compiled_driver_decides_as_the_eager_one_and_still_pickles():
    # rl.compile=true: the networks' pass through torch.compile must press the same keys and
    # write the same values; a collector must still be able to send the policy to a worker.
    import pickle

    torch.manual_seed(2)
    q, s, p = (PaperCNN(head=h, dropout=0.0).to_channels_last() for h in ("q", "safety", "policy"))
    obs = torch.rand(6, 6, 144, 192)
    with torch.no_grad():
        threshold = float(s.eval()(obs).median())
    eager, compiled = (SafeAgent(q, 0.0, p, s, threshold, compile=c) for c in (False, True))
    for t in range(len(obs)):
        a, b = (d(TensorDict(observation=obs[t], is_init=torch.zeros(1, dtype=torch.bool)))
                for d in (eager, compiled))  # fmt: skip
        assert torch.equal(a["action"], b["action"])
        assert torch.equal(a["safety", "takeover"], b["safety", "takeover"])
        torch.testing.assert_close(a["action_value"], b["action_value"], atol=1e-5, rtol=1e-5)
    assert "_compiled" in compiled.__dict__  # it did compile
    clone = pickle.loads(pickle.dumps(compiled))  # compiled code stays behind
    assert "_compiled" not in clone.__dict__ and clone.compile_networks
    td = clone(TensorDict(observation=obs[0], is_init=torch.zeros(1, dtype=torch.bool)))
    assert td["action"].shape == (3,)
    batch = TensorDict(observation=obs, is_init=torch.zeros(6, 1, dtype=torch.bool), batch_size=[6])
    assert compiled(batch)["action"].shape == (6, 3)  # another shape: eager, no recompile


def _spawned_children(pid: int) -> list[int]:
    """Live processes whose parent is ``pid`` and that multiprocessing spawned (Linux /proc)."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                spawned = b"spawn_main" in f.read()
        except OSError:
            continue
        if ppid == pid and spawned:
            found.append(int(entry))
    return found


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.faults  # SIGKILLs the run in real time: CI's fault step (.ci/run)
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_arms_side_by_side_die_with_a_killed_run(sig, nets, tmp_path):
    # rl.parallel_arms trains arms in spawned processes; a SIGKILLed run must not leave them
    # training (and writing checkpoints) behind while a rerun resumes the same arms. A SIGTERMed
    # one stops them and exits (it waited for each arm's whole budget).
    import shutil

    for name, stage in (("policy", "imitation"), ("reward", "reward_induction"),
                        ("safety", "safety")):  # fmt: skip
        (tmp_path / stage).mkdir()
        shutil.copy(nets[name], tmp_path / stage / f"{name}.pt")
    cmd = [sys.executable, "-m", "steer_torchrl.cli", "run", "quickstart", f"run_dir={tmp_path}",
           "stages=[rl]", "rl.arms=[random,il]", "rl.parallel_arms=2", "rl.frames=100000",
           "rl.epoch_frames=50", "rl.checkpoint_frames=50"]  # fmt: skip
    env = {**os.environ, "SDL_VIDEODRIVER": "offscreen"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 150
    while len(_spawned_children(proc.pid)) < 2 or not list(tmp_path.glob("rl/*/checkpoint.pt")):
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        assert time.monotonic() < deadline, "the arms did not start within 150 s"
        time.sleep(0.2)
    workers = _spawned_children(proc.pid)
    proc.send_signal(sig)
    err = stderr_once_stopped(proc, 60, "the run", sig.name)
    if sig == signal.SIGTERM:
        assert proc.returncode == 143, err.decode()[-2000:]
        said = err.decode()  # after the arms' progress bars (stderr, no newline)
        assert "steer-torchrl run: interrupted" in said and "Traceback" not in said, said[-2000:]
    deadline = time.monotonic() + 20
    while any(_alive(w) for w in workers):
        assert time.monotonic() < deadline, "arm processes outlived the killed run"
        time.sleep(0.2)


@pytest.mark.parametrize(
    "collector",
    [
        {"backend": "multiprocess", "num_collectors": 2},
        pytest.param(
            {"backend": "ray", "num_collectors": 2, "ray_address": "local", "ray_num_cpus": 2},
            marks=pytest.mark.ray,
        ),
    ],
    ids=["multiprocess", "ray"],
)
def test_rl_stage_with_two_collector_workers(collector, nets, tmp_path):
    # The RL stage end to end with its env stepped in two worker processes (or Ray actors):
    # every worker's frames reach its own replay stream, policy evaluation (P driving, a
    # buffer pushed with the weights) ends on time in the workers too, the run resumes.
    from steer_torchrl.rl.collectors import CollectorConfig

    cfg = RLConfig(arm="il", collector=CollectorConfig(**collector), **TINY)
    res = rl(cfg, tmp_path, **nets, progress=False)
    rows = _rows(tmp_path / "metrics.csv")
    assert [r["frames"] for r in rows] == ["10", "20", "30"] and res["updates"] > 0
    assert [float(r["policy_evaluation_fraction"]) for r in rows] == [1.0, 0.0, 0.0]
    streams = load_artifact(tmp_path / "checkpoint.pt")["memory"]["streams"]
    assert len(streams) == 2 and all(s["written"] > 0 for s in streams)
    again = rl(cfg, tmp_path, **nets, progress=False)  # finished: nothing more to collect
    assert again["resumed_from"] == 30 and again["updates"] == res["updates"]


def test_margin_loss_is_zero_once_ps_key_leads_by_the_margin():
    keys = torch.tensor([[0, 1, 0], [0, 1, 0]])
    ahead = torch.tensor([[0.0, 1.0, 0.2], [-1.0, 0.0, -0.8]])  # P's key first by >= 0.8
    assert margin_loss(ahead, keys, 0.8) == 0
    behind = torch.tensor([[0.5, 0.0, 0.0], [0.0, 0.0, 0.0]], requires_grad=True)
    loss = margin_loss(behind, keys, 0.8)
    assert loss.item() == pytest.approx((1.3 + 0.8) / 2)
    loss.backward()  # raises the demonstrated key, lowers the leading other one
    assert behind.grad[:, 1].tolist() == [-0.5, -0.5] and behind.grad[0, 0] == 0.5


def test_pe_margin_makes_q_rank_ps_key_first_after_policy_evaluation(nets, tmp_path):
    p, _ = load_network(nets["policy"])
    obs = torch.rand(64, 6, 144, 192)
    with torch.no_grad():
        p_key = p.eval()(obs).argmax(-1)
    ranked = {}
    for margin in (0.0, 1.0):
        cfg = RLConfig(arm="il", **{**TINY, "frames": 60, "policy_eval_frames": 60,
                                    "utd": 1.0, "batch_size": 8, "lr": 3e-3},  # fmt: skip
                       pe_margin=margin)  # fmt: skip
        rl(cfg, tmp_path / str(margin), **nets, progress=False)
        q, _ = load_network(tmp_path / str(margin) / "q.pt", head="q")
        with torch.no_grad():
            ranked[margin] = float((q.eval()(obs).argmax(-1) == p_key).float().mean())
    assert ranked[1.0] > 0.9 and ranked[1.0] > ranked[0.0], ranked


def test_cached_target_loss_is_torchrls_double_dqn_loss_across_target_updates():
    # CachedTargetDQNLoss must give DQNLoss's loss and gradients on every update, with
    # transitions sampled again (cache hits), across a HardUpdate (theta~ changes: the cache
    # must not serve stale values), and equal to it while dropout is active (no caching).
    from torchrl.objectives import DQNLoss, HardUpdate

    from steer_torchrl.models import make_qvalue_module
    from steer_torchrl.rl.loss import CachedTargetDQNLoss

    def learner(cls, dropout):
        torch.manual_seed(5)
        q = PaperCNN(head="q", dropout=dropout, height=72, width=96)
        loss = cls(make_qvalue_module(q), loss_function="l2", delay_value=True, double_dqn=True)
        loss.make_value_estimator(gamma=0.9)
        return (
            loss,
            HardUpdate(loss, value_network_update_interval=2),
            torch.optim.Adam(loss.parameters(), lr=1e-2),
        )

    g = torch.Generator().manual_seed(0)
    obs = torch.rand(10, 6, 72, 96, generator=g)
    for dropout in (0.0, 0.5):
        ref, cached = learner(DQNLoss, dropout), learner(CachedTargetDQNLoss, dropout)
        for step in range(7):
            idx = torch.randint(0, 9, (6,), generator=g)
            sample = TensorDict(
                {
                    "observation": obs[idx],
                    "action": torch.nn.functional.one_hot(idx % 3, 3),
                    "index": idx,
                    "next": {
                        "observation": obs[idx + 1],
                        "reward": (idx.float() / 9)[:, None],
                        "done": torch.zeros(6, 1, dtype=torch.bool),
                        "terminated": torch.zeros(6, 1, dtype=torch.bool),
                    },
                },
                batch_size=[6],
            )
            losses = []
            for loss_fn, target, optim in (ref, cached):
                torch.manual_seed(step)  # the same dropout masks on both sides
                out = loss_fn(sample.clone())["loss"]
                optim.zero_grad()
                out.backward()
                losses.append((out.detach(), [p.grad.clone() for p in loss_fn.parameters()]))
                optim.step()
                target.step()
            (a, ga), (b, gb) = losses
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
            for x, y in zip(ga, gb, strict=True):
                torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-6)
        loss = cached[0]
        if dropout == 0.0:  # 7 updates of 6 draws from 9 transitions: most came from the cache
            assert loss.target_lookups == 42 and loss.target_hits > 0
        else:
            assert loss.target_lookups == 0  # dropout on: TorchRL's own forward throughout


@pytest.mark.parametrize("dropout", [0.0, 0.5])  # our cached forward; TorchRL's (dropout on)
def test_an_interrupt_inside_the_loss_stays_an_interrupt_and_the_loss_still_works(dropout):
    # Ctrl-C (KeyboardInterrupt) or SIGTERM (Terminated) while the loss runs Q: tensordict
    # 0.15's to_module context turned them into "RuntimeError: Converting a tensordict to
    # boolean value", so `steer-torchrl run` said "internal error" instead of where it stopped.
    from steer_torchrl.models import make_qvalue_module
    from steer_torchrl.rl.loss import CachedTargetDQNLoss

    torch.manual_seed(5)
    q = PaperCNN(head="q", dropout=dropout, height=72, width=96)
    loss = CachedTargetDQNLoss(make_qvalue_module(q), loss_function="l2", delay_value=True,
                               double_dqn=True)  # fmt: skip
    loss.make_value_estimator(gamma=0.9)
    idx = torch.arange(4)
    sample = TensorDict(
        {
            "observation": torch.rand(4, 6, 72, 96),
            "action": torch.nn.functional.one_hot(idx % 3, 3),
            "index": idx,
            "next": {
                "observation": torch.rand(4, 6, 72, 96),
                "reward": torch.ones(4, 1),
                "done": torch.zeros(4, 1, dtype=torch.bool),
                "terminated": torch.zeros(4, 1, dtype=torch.bool),
            },
        },
        batch_size=[4],
    )
    assert loss._stochastic() == (dropout > 0)
    torch.manual_seed(0)  # the same dropout masks for the loss before and after
    before = loss(sample.clone())["loss"].detach()
    calls = {"n": 0}

    def interrupt(*_):
        calls["n"] += 1
        if calls["n"] in (1, 3):  # the online pass, then (second try) the target's
            raise KeyboardInterrupt

    hook = q.register_forward_pre_hook(interrupt)
    loss._cache.clear()  # the target values are computed again, under the hook
    for _ in range(2):
        with pytest.raises(KeyboardInterrupt):
            loss(sample.clone())
    hook.remove()
    torch.manual_seed(0)
    torch.testing.assert_close(loss(sample.clone())["loss"].detach(), before)


def test_bfloat16_convolutions_in_the_stage(nets, tmp_path):
    # rl.conv_dtype=bfloat16: Q learns and R, S, P, Q act with bf16 convolutions; the saved Q
    # says so (and keeps float32 weights), so whoever loads it runs it as it was trained.
    cfg = RLConfig(arm="random_safety", conv_dtype="bfloat16", **TINY)
    res = rl(cfg, tmp_path, **nets, progress=False)
    assert res["updates"] > 0 and math.isfinite(res["td_loss"]) and res["td_loss"] >= 0
    q, _ = load_network(tmp_path / "q.pt", head="q")
    assert q.cfg.conv_dtype == "bfloat16"
    assert all(p.dtype == torch.float32 for p in q.parameters())
    rows = _rows(tmp_path / "metrics.csv")
    assert all(math.isfinite(float(r["avg_action_value"])) for r in rows)
    with pytest.raises(ValueError, match="conv_dtype must be one of"):
        RLConfig(conv_dtype="float16")


def test_rounds_agent_acts_in_the_precision_q_was_trained_in():
    # Rounds 2..: Q comes from q.pt (rl.conv_dtype=bfloat16 recorded in it), S and P from
    # their float32 artifacts; the agent runs them in Q's precision, fused, as stage 5 did.
    from steer_torchrl.rl import SafeAgent

    q = PaperCNN(head="q", conv_dtype="bfloat16")
    s, p = PaperCNN(head="safety"), PaperCNN(head="policy")
    agent = SafeAgent.deployed(q, s, p, 2.0)
    td = agent(TensorDict({"observation": torch.rand(6, 144, 192)}, []))
    assert td["action"].shape == (3,) and agent.takeovers == 1
    assert s.cfg.conv_dtype == p.cfg.conv_dtype == "bfloat16" and agent.fused is not None


def test_resuming_another_arms_checkpoint_is_a_user_error(nets, tmp_path):
    from steer_torchrl.checkpoint import ArtifactError, save_atomic

    save_atomic({"arm": "random"}, tmp_path / "checkpoint.pt")
    with pytest.raises(ArtifactError, match="holds a 'random' run; use another --out"):
        rl(RLConfig(arm="il", **TINY), tmp_path, **nets, progress=False)


@pytest.mark.slow
@pytest.mark.ray
@pytest.mark.skipif(
    importlib.util.find_spec("ray") is None, reason="needs ray (pip install -e '.[dev]')"
)
# ray_sync=True: its first push timed out in TorchRL's gloo rendezvous (60 s, "wait timeout
# ... keys: /weight-sync/.../0/1") on a loaded 2-core machine, before RAY_SYNC_TIMEOUT.
@pytest.mark.parametrize("ray_sync", [False, True], ids=["ray_async", "ray_sync"])
def test_il_safety_stage_on_ray_actors_with_daggers_channels_last_p(ray_sync, nets, tmp_path):
    # Stage 5 as a recipe runs it: the IL + Safety arm's SafeAgent (Q, P, S, the fused pass)
    # on Ray actors, its weights pushed over gloo after every batch. P comes as DAgger saves
    # it, its conv weights channels-last (not contiguous), which gloo refuses to send.
    from steer_torchrl.artifacts import save_network
    from steer_torchrl.rl.collectors import CollectorConfig

    torch.manual_seed(5)
    nhwc = PaperCNN(head="policy", dropout=0.2, channels_last=True)
    assert not nhwc.features.conv1.weight.is_contiguous()
    policy = save_network(nhwc, tmp_path / "dagger_policy.pt", "dagger")
    collector = CollectorConfig(backend="ray", num_collectors=2, ray_address="local",
                                ray_num_cpus=2, ray_sync=ray_sync,
                                ray_init={"log_to_driver": False})  # fmt: skip
    cfg = RLConfig(arm="il_safety", collector=collector, **TINY)
    out = tmp_path / "run"
    res = rl(cfg, out, policy, nets["reward"], nets["safety"], progress=False)
    rows = _rows(out / "metrics.csv")
    assert [r["frames"] for r in rows] == ["10", "20", "30"] and res["updates"] > 0
    assert res["takeover_fraction"] == 1.0  # S's threshold 2: P drove every state, on the actors
    streams = load_artifact(out / "checkpoint.pt")["memory"]["streams"]
    assert len(streams) == 2 and all(s["written"] > 0 for s in streams)
