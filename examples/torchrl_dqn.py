"""Example: the paper's safety module and learned reward around a plain TorchRL DQN.

No steer-torchrl runner: TorchRL's ``Collector``, ``ReplayBuffer``, ``DQNLoss`` and
``EGreedyModule`` do the work; steer-torchrl contributes the env and two transforms:
``LearnedReward`` (the reward is R(s)) and ``SafetyArbiter`` (P drives while S(s) is low).

    python examples/torchrl_dqn.py --frames 200                    # random networks
    python examples/torchrl_dqn.py --policy runs/quickstart/imitation/policy.pt \\
        --reward runs/quickstart/reward_induction/reward.pt --safety runs/quickstart/safety/safety.pt
"""

from __future__ import annotations

import argparse

from steer_torchrl.display import use_video_driver

use_video_driver(window=False)  # no window here: offscreen, unless SDL_VIDEODRIVER says

import torch  # noqa: E402
from tensordict.nn import TensorDictSequential  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402
from torchrl.data import LazyTensorStorage, ReplayBuffer  # noqa: E402
from torchrl.envs import ExcludeTransform, InitTracker  # noqa: E402
from torchrl.modules import EGreedyModule  # noqa: E402
from torchrl.objectives import DQNLoss, HardUpdate  # noqa: E402

from steer_torchrl.artifacts import load_network  # noqa: E402
from steer_torchrl.envs import make_env  # noqa: E402
from steer_torchrl.models import PaperCNN, make_qvalue_module  # noqa: E402
from steer_torchrl.transforms import LearnedReward, SafetyArbiter  # noqa: E402


def build(policy=None, reward=None, safety=None, threshold: float = 0.0):
    p = load_network(policy, head="policy")[0] if policy else PaperCNN(head="policy").eval()
    r = load_network(reward, head="reward")[0] if reward else PaperCNN(head="reward").eval()
    if safety:
        s, art = load_network(safety, head="safety")
        threshold = art["extra"]["threshold"]
    else:
        s = PaperCNN(head="safety").eval()
    env = make_env(network_input=True)
    env.append_transform(LearnedReward(r))
    env.append_transform(SafetyArbiter(s, p, threshold))
    env.append_transform(InitTracker())
    env.append_transform(ExcludeTransform("pixels"))  # keep the buffer small
    return env


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--policy")
    parser.add_argument("--reward")
    parser.add_argument("--safety")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    env = build(args.policy, args.reward, args.safety)
    q = make_qvalue_module(PaperCNN(head="q", dropout=0.0))
    explore = TensorDictSequential(q, EGreedyModule(env.action_spec, eps_init=0.05, eps_end=0.05))
    loss = DQNLoss(q, action_space=env.action_spec, delay_value=True, double_dqn=True)
    loss.make_value_estimator(gamma=0.9)
    target = HardUpdate(loss, value_network_update_interval=50)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-4)
    buffer = ReplayBuffer(storage=LazyTensorStorage(500), batch_size=8)
    collector = Collector(env, explore, frames_per_batch=20, total_frames=args.frames)
    stats = {"frames": 0, "updates": 0, "takeovers": 0, "reward": 0.0}
    for batch in collector:
        buffer.extend(batch.reshape(-1))
        stats["frames"] += batch.numel()
        stats["takeovers"] += int(batch["safety", "takeover"].sum())
        stats["reward"] += float(batch["next", "reward"].sum())
        if len(buffer) >= 40:
            out = loss(buffer.sample())
            optim.zero_grad()
            out["loss"].backward()
            optim.step()
            target.step()
            stats["updates"] += 1
    collector.shutdown()
    stats["avg_reward"] = stats["reward"] / max(1, stats["frames"])
    print(stats)
    return stats


if __name__ == "__main__":
    main()
