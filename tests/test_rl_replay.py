"""The RL replay memory: uint8 frames stored once, observations rebuilt exactly as the env made them."""

import pytest
import torch

from steer_torchrl.checkpoint import load_artifact, save_atomic
from steer_torchrl.envs import EnvConfig, make_env
from steer_torchrl.game import GameConfig
from steer_torchrl.rl.replay import FrameReplay

STEPS, CAPACITY, CHUNK = 40, 25, 7


@pytest.fixture(scope="module")
def rollout():
    # 1.2 s episodes: the 40 steps cross three episode ends (truncations), so the ring holds
    # last screens, pairs clipped at episode starts and, at capacity 25, overwritten history.
    env = make_env(EnvConfig(game=GameConfig(duration=1.2), network_input=True))
    env.set_seed(0)
    roll = env.rollout(STEPS, break_when_any_done=False)
    assert roll["next", "done"].sum() >= 2
    return roll


def _fill(roll, capacity=CAPACITY):
    memory = FrameReplay(capacity=capacity)
    at = torch.cat([memory.extend(roll[i : i + CHUNK]) for i in range(0, len(roll), CHUNK)])
    return memory, at


def _expected_valid(roll, at, written, capacity, gap=5):
    """An independent statement of which steps the ring can rebuild."""
    done = roll["next", "done"].reshape(-1).tolist()
    valid, start = [], at[0].item()
    for t in range(len(roll)):
        if t and done[t - 1]:
            start = at[t].item()
        has_next = t < len(roll) - 1 or done[t]  # the newest open step waits for its next
        if has_next and max(at[t].item() - gap, start) >= written - capacity:
            valid.append(t)
    return valid


def _assert_same(memory, roll, at, steps):
    got = memory.get(at[steps])
    for key in ("observation", ("next", "observation"), "action", ("next", "done")):
        assert torch.equal(got[key], roll[key][steps]), key
    assert torch.equal(got["next", "terminated"], roll["next", "terminated"][steps])
    assert torch.equal(got["index"], at[steps])


def test_memory_rebuilds_exactly_the_observations_the_env_produced(rollout):
    memory, at = _fill(rollout)
    valid = _expected_valid(rollout, at, memory.written, CAPACITY)
    assert memory.written == STEPS + int(rollout["next", "done"].sum())  # + one last screen each
    assert len(memory) == len(valid) and 0 < len(valid) < STEPS
    _assert_same(memory, rollout, at, torch.tensor(valid))
    # Sampling (TorchRL's ReplayBuffer + our sampler + rebuild transform) draws only those.
    batch = memory.sample(200)
    steps = torch.searchsorted(at, batch["index"])
    assert set(steps.tolist()) <= set(valid) and len(set(steps.tolist())) > len(valid) // 2
    assert torch.equal(batch["observation"], rollout["observation"][steps])
    assert torch.equal(batch["next", "observation"], rollout["next", "observation"][steps])


def test_memory_state_dict_round_trip_continues_the_ring(rollout, tmp_path):
    first, rest = rollout[:30], rollout[30:]
    memory, _ = _fill(first)
    save_atomic(memory.state_dict(), tmp_path / "memory.pt")
    restored = FrameReplay(capacity=CAPACITY)
    restored.load_state_dict(load_artifact(tmp_path / "memory.pt"))  # weights_only=True
    assert len(restored) == len(memory)
    a, b = memory.extend(rest), restored.extend(rest)
    assert torch.equal(a, b) and len(restored) == len(memory)
    full_at = torch.cat([_fill(first)[1], a])
    valid = torch.tensor(_expected_valid(rollout, full_at, memory.written, CAPACITY))
    _assert_same(restored, rollout, full_at, valid)


def test_memory_closes_the_episode_when_the_stream_breaks(rollout):
    # Two stretches that do not follow each other (as after a resume): no pair may mix them.
    assert not rollout["next", "done"][0:8].any() and not rollout["next", "done"][26:34].any()
    memory = FrameReplay(capacity=100)
    a = memory.extend(rollout[0:8])
    b = memory.extend(rollout[26:34])
    assert b[0] == a[-1] + 2  # the open step's next screen was written as a last screen
    steps = torch.tensor([0, 7])
    got = memory.get(a[steps])
    assert torch.equal(got["next", "observation"], rollout["next", "observation"][steps])
    assert not got["next", "done"].any()  # closed for pairing, not a terminal transition
    # The second stretch starts a new episode: its t-5 frames come from itself, not from a.
    got = memory.get(b[:7])
    own = rollout["observation"][26:33, :3]
    assert torch.equal(got["observation"][:, 3:], own[[0, 0, 0, 0, 0, 0, 1]])


def test_memory_of_5000_frames_fits_half_a_gigabyte(rollout):
    memory = FrameReplay(capacity=5000)
    memory.extend(rollout[:2])
    naive = 5000 * 2 * 6 * 144 * 192 * 4  # float32 observation + next observation
    assert memory.nbytes < 0.5e9 < naive / 10


def test_reused_sample_buffer_gives_the_same_transitions_and_is_overwritten(rollout):
    plain, _ = _fill(rollout)
    reused = FrameReplay(capacity=CAPACITY, reuse_sample_buffer=True, channels_last=True)
    for i in range(0, len(rollout), CHUNK):
        reused.extend(rollout[i : i + CHUNK])
    torch.manual_seed(3)
    a = plain.sample(16)
    torch.manual_seed(3)
    b = reused.sample(16)
    assert torch.equal(a["index"], b["index"])
    assert torch.equal(a["observation"], b["observation"])
    assert torch.equal(a["next", "observation"], b["next", "observation"])
    kept = b["observation"].clone()
    c = reused.sample(16)  # the next sample writes into the same buffer, as documented
    assert c["observation"].data_ptr() == b["observation"].data_ptr()
    assert not torch.equal(kept, b["observation"]) or torch.equal(kept, c["observation"])


def test_samples_are_uint8_as_the_live_observation(rollout):
    memory, _ = _fill(rollout)
    sample = memory.sample(8)
    for key in ("observation", ("next", "observation")):
        assert sample[key].dtype == torch.uint8 and sample[key].shape == (8, 6, 144, 192)
    assert sample["next", "reward"].dtype == torch.float32  # only the observations are frames


def test_a_batch_without_frames_is_refused_with_what_to_do(rollout):
    with pytest.raises(KeyError, match="network_input=True"):
        FrameReplay(capacity=CAPACITY).extend(rollout.exclude("frame", ("next", "frame")))


@pytest.mark.parametrize("reuse", [False, True])
def test_channels_last_samples_are_the_same_transitions_laid_out_nhwc(rollout, reuse):
    plain, _ = _fill(rollout)
    nhwc = FrameReplay(capacity=CAPACITY, reuse_sample_buffer=reuse, channels_last=True)
    for i in range(0, len(rollout), CHUNK):
        nhwc.extend(rollout[i : i + CHUNK])
    for _ in range(2):  # the second sample goes through the kept buffers too
        seed = torch.seed()
        torch.manual_seed(seed)
        a = plain.sample(8)
        torch.manual_seed(seed)
        b = nhwc.sample(8)
        assert torch.equal(a["index"], b["index"])
        for key in ("observation", ("next", "observation")):
            assert b[key].shape == a[key].shape
            assert b[key].is_contiguous(memory_format=torch.channels_last)
            assert not a[key].is_contiguous(memory_format=torch.channels_last)
            assert torch.equal(a[key], b[key])


def test_a_one_ring_checkpoint_of_an_older_version_is_refused_with_what_to_do(rollout):
    from steer_torchrl.rl.replay import StreamReplay

    old, _ = _fill(rollout)  # FrameReplay's own state: one ring, no worker streams
    with pytest.raises(ValueError, match="older than this version.*new run directory"):
        StreamReplay(capacity=CAPACITY).load_state_dict(old.state_dict())
