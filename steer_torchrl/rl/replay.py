"""The RL stage's replay memory: the 5000 most recent frames, each screen stored once, as uint8.

The paper's DDQN samples uniformly from "a replay memory of the 5,000 most recent frames". A
transition's two observations are 6x144x192 (frames t and t-5, then t+1 and t-4): even as
uint8, ``observation`` + ``("next", "observation")`` stored whole is 332 KB a transition. But
each of those channels is a screen the memory already holds, so each slot of the ring keeps
the env's ``frame`` once (the masked uint8 3x144x192 screen, 81 KB; 415 MB for 5000), the key
pressed in it and what followed (reward, done, terminated), and the pairs are rebuilt when
sampled, uint8 as the live ``observation`` is (the network divides by 255).

Layout (TorchRL's parts, one slot per screen, in time order around the ring):

* ``ReplayBuffer`` + :class:`FrameStorage` (``LazyTensorStorage``, gathering with
  ``index_select``) + the default ``RoundRobinWriter``: the ring. Slot fields: ``frame``
  (uint8 [3, 144, 192]), ``action``, ``reward``, ``done``,
  ``terminated`` (of the step taken from that screen), ``has_transition`` (False for an
  episode's last screen, which was never acted in), ``pos`` (absolute write count) and
  ``episode_start`` (``pos`` of the episode's first screen).
* :class:`FramePairSampler` (extends ``Sampler``): TorchRL's samplers draw slots; ours draws
  *transitions whose four frames are still in the ring* and returns, per draw, the four slots
  ``t, max(t-5, start), t+1, max(t-4, start)`` (the pairing rule,
  :func:`~steer_torchrl.transforms.earlier_frame`). It excludes a slot whose successor is not
  written yet, an episode's last screen, and the oldest slots whose earlier frame the ring
  already overwrote.
* :class:`RebuildFramePairs` (extends ``Transform``, the buffer's sample transform): stacks
  the four frames into ``observation`` / ``("next", "observation")``, then runs the recipe's
  observation transforms on both (:func:`~steer_torchrl.envs.observation_transforms`), as
  the live env runs them.

An episode's last screen takes a slot of its own (so a few fewer than 5000 transitions are
sampleable: the paper counts frames). :meth:`FrameReplay.extend` takes a collector's batch
``[T]`` of one env; it checks that batches follow each other (``next`` frame of the last
step == first frame of the batch) and closes the episode when they do not (e.g. after a
resume), so a broken stream never pairs frames from two episodes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase, is_tensor_collection
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.envs.transforms import Compose, Transform

from steer_torchrl.models.modules import FEATURES_KEY
from steer_torchrl.transforms.frame_pair import earlier_frame

__all__ = [
    "FEATURE_DTYPES",
    "FeaturePairSampler",
    "FeaturePairs",
    "FeatureReplay",
    "FramePairReplayBuffer",
    "FramePairReplayConfig",
    "FramePairSampler",
    "FrameReplay",
    "FrameStorage",
    "index_rows",
    "RebuildFramePairs",
    "StreamReplay",
]

FRAME_KEY = "frame"


def index_rows(x: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """``x[rows]`` for a 1-d int64 ``rows``, with ``index_select``, the memory format kept.

    The same values as ``x[rows]``. Advanced indexing gathers uint8 frames several times more
    slowly than ``index_select`` here, and ``index_select`` alone returns NCHW for an NHWC
    input; an NHWC tensor is gathered as the dense ``[N, H, W, C]`` it is.

    Examples:
        >>> import torch
        >>> x = torch.arange(24).view(4, 6).to(torch.uint8)
        >>> torch.equal(index_rows(x, torch.tensor([3, 1])), x[[3, 1]])
        True
    """
    if (
        x.dim() == 4
        and not x.is_contiguous()
        and x.is_contiguous(memory_format=torch.channels_last)
    ):
        return x.permute(0, 2, 3, 1).index_select(0, rows).permute(0, 3, 1, 2)
    return x.index_select(0, rows)


class FrameStorage(LazyTensorStorage):
    """TorchRL's ``LazyTensorStorage`` that gathers a tensor of indices with ``index_select``.

    A sample reads 4 frames a transition (128 uint8 frames for a batch of 32). A TensorDict's
    ``storage[index]`` gathers them with advanced indexing, which on uint8 frames costs
    several times what ``torch.index_select`` does (``BENCHMARKS.md``, "The uint8 frame path");
    the values are the same. Every other read (slices, ints) is ``LazyTensorStorage``'s.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> storage = FrameStorage(10)
        >>> storage.set(torch.arange(5), TensorDict(x=torch.arange(5) * 10, batch_size=[5]))
        >>> storage.get(torch.tensor([[4, 0], [1, 1]]))["x"].tolist()
        [[40, 0], [10, 10]]
    """

    def get(self, index):
        if (
            isinstance(index, torch.Tensor)
            and index.dtype == torch.long
            and index.dim() >= 1
            and self.initialized
            and is_tensor_collection(self._storage)
        ):
            if len(index) and int(index.max()) >= len(self):
                raise IndexError(f"index {int(index.max())} beyond the {len(self)} filled slots")
            flat = index.reshape(-1)
            return self._storage.apply(
                lambda x: index_rows(x, flat).unflatten(0, index.shape), batch_size=index.shape
            )
        return super().get(index)


def _logged_next(action: torch.Tensor, acted: torch.Tensor) -> dict[str, torch.Tensor]:
    """The key pressed at s' as the stream logged it, and whether one was (an episode's last
    screen was never acted in): what a SARSA target reads (``rl.pe_target=sarsa``)."""
    return {"logged_action": action, "logged": acted.reshape(-1, 1)}


class FramePairSampler(Sampler):
    """Uniform over rebuildable transitions; returns ``[B, 4]`` ring indices (see module doc).

    Examples:
        >>> memory = FrameReplay(capacity=100)
        >>> isinstance(memory.buffer.sampler, FramePairSampler)
        True
    """

    def __init__(self, gap: int = 5) -> None:
        self.gap = int(gap)

    def _meta(self, storage):
        meta = storage.get(slice(None))  # a view of the filled slots: no frame is copied
        return meta.get("pos"), meta.get("episode_start"), meta.get("has_transition")

    def valid(self, storage) -> torch.Tensor:
        """Bool mask over the filled slots: which start a sampleable transition."""
        if len(storage) == 0:
            return torch.zeros(0, dtype=torch.bool)
        pos, start, has = self._meta(storage)
        newest, oldest = pos.max(), pos.max() - len(storage) + 1
        earlier = earlier_frame(pos, start, self.gap)
        return has & (pos < newest) & (earlier >= oldest)

    def ring_index(self, storage, positions: torch.Tensor) -> torch.Tensor:
        """Ring slot of absolute positions (the filled slots are cyclic in time order)."""
        pos = self._meta(storage)[0]
        newest_slot = int(pos.argmax())
        return (newest_slot - (pos.max() - positions)) % len(storage)

    def quadruples(self, storage, slots: torch.Tensor) -> torch.Tensor:
        """Ring indices ``[B, 4]`` of frames t, t-gap, t+1, t+1-gap for transition slots."""
        pos, start, _ = self._meta(storage)
        p, s = pos[slots], start[slots]
        g = self.gap
        absolute = torch.stack([p, earlier_frame(p, s, g), p + 1, earlier_frame(p + 1, s, g)], -1)
        return self.ring_index(storage, absolute)

    def sample(self, storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        candidates = self.valid(storage).nonzero().squeeze(-1)
        if len(candidates) == 0:
            raise RuntimeError("the replay memory holds no complete transition yet")
        draw = torch.randint(len(candidates), (batch_size,), generator=self._rng)
        return self.quadruples(storage, candidates[draw]), {}

    def _sampleable_count(self, storage, batch_size: int) -> int:
        return int(self.valid(storage).sum())

    # Stateless: what it needs lives in the storage.
    def _empty(self) -> None:
        pass

    def dumps(self, path) -> None:
        pass

    def loads(self, path) -> None:
        pass

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        return None


class RebuildFramePairs(Transform):
    """Sample transform: slots ``[B, 4]`` (t, t-gap, t+1, t+1-gap) to transitions ``[B]``.

    Writes ``observation`` and ``("next", "observation")`` (``[B, 6, 144, 192]``, uint8 like
    the live env's, or what the recipe's observation transforms make of them), ``action``,
    ``("next", "reward" | "done" | "terminated")``, ``("next", "logged_action")`` and
    ``("next", "logged")`` (the key pressed at s', if one was) and ``index`` (the
    transition's absolute position in the stream).

    Args:
        reuse_buffer: write every sample's observations into buffers kept between calls: a
            sample's observations are then overwritten by the next sample, so use it only
            where each sample is consumed before the next is drawn (a learner's update). (A
            fresh buffer per batch pays its page faults.) Only with ``channels_last``:
            otherwise the observations are views of the gathered frames, no copy.
        channels_last: lay both observations out NHWC (``[B, 6, h, w]`` with channels-last
            strides) for a network whose convolutions are NHWC: two uint8 transposes here,
            instead of three float conversions in the DQN loss's three passes (online on s
            and s', target on s').
        transform: the recipe's observation transforms
            (:func:`~steer_torchrl.envs.observation_transforms`), run on ``observation`` and
            on ``("next", "observation")``; ``None`` for none.
    """

    def __init__(
        self,
        reuse_buffer: bool = False,
        channels_last: bool = False,
        transform: Transform | None = None,
    ) -> None:
        super().__init__(in_keys=[FRAME_KEY], out_keys=["observation"])
        self.reuse_buffer = reuse_buffer
        self.channels_last = channels_last
        self.observation_transform = transform if transform is not None else Compose()
        self._buffers: dict[str, torch.Tensor] = {}

    def _nhwc(self, name: str, u8: torch.Tensor) -> torch.Tensor:
        """``u8`` copied NHWC (into the buffer kept under ``name`` with ``reuse_buffer``)."""
        kept = self._buffers.get(name)
        if kept is None or kept.shape != u8.shape:
            kept = torch.empty(u8.shape, dtype=u8.dtype, memory_format=torch.channels_last)
            if self.reuse_buffer:
                self._buffers[name] = kept
        return kept.copy_(u8)

    def _pairs(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``[B, 4, 3, h, w]`` frames to the pairs (t, t-gap) and (t+1, t+1-gap), ``[B, 6, h, w]``."""
        obs, nxt = frames[:, :2].flatten(1, 2), frames[:, 2:].flatten(1, 2)  # views, no copy
        if not self.channels_last:
            return obs, nxt
        return self._nhwc("observation", obs), self._nhwc("next", nxt)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs, nxt = self._pairs(tensordict.get(FRAME_KEY))  # (t, t-gap), (t+1, t+1-gap)
        first = tensordict.exclude(FRAME_KEY)[:, 0].contiguous()
        second = tensordict.get("action")[:, 2], tensordict.get("has_transition")[:, 2]
        out = TensorDict(
            {
                "observation": obs,
                "action": first.get("action"),
                "index": first.get("pos"),
                "next": {
                    "observation": nxt,
                    "reward": first.get("reward"),
                    "done": first.get("done"),
                    "terminated": first.get("terminated"),
                    **_logged_next(*second),
                },
            },
            batch_size=tensordict.shape[:1],
        )
        if len(self.observation_transform):
            out = self.observation_transform(out)
            out.set("next", self.observation_transform(out.get("next")))
        return out


class FrameReplay:
    """The ring of the ``capacity`` most recent screens, sampled as transitions.

    Args:
        capacity: screens kept (paper: 5000 frames).
        gap: FramePair's gap in decisions (paper: 5).
        reuse_sample_buffer: :class:`RebuildFramePairs`'s ``reuse_buffer``: each sample's
            observations live until the next :meth:`sample` (faster sampling).
        channels_last: :class:`RebuildFramePairs`'s: samples NHWC, for NHWC convolutions.
        transform: :class:`RebuildFramePairs`'s: the recipe's observation transforms.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> frames = torch.randint(0, 256, (9, 3, 144, 192), dtype=torch.uint8)
        >>> obs = torch.cat([frames, frames[[0, 0, 0, 0, 0, 0, 1, 2, 3]]], 1)  # t and t-5
        >>> step = TensorDict({"frame": frames[:8], "observation": obs[:8],
        ...     "action": torch.zeros(8, 3).long(),
        ...     "next": {"frame": frames[1:], "observation": obs[1:], "reward": torch.zeros(8, 1),
        ...              "done": torch.zeros(8, 1).bool(), "terminated": torch.zeros(8, 1).bool()}},
        ...     batch_size=[8])
        >>> memory = FrameReplay(capacity=100)
        >>> memory.extend(step).tolist()  # where each step went
        [0, 1, 2, 3, 4, 5, 6, 7]
        >>> len(memory)  # the 8th step waits for its next frame
        7
        >>> bool((memory.get(torch.tensor([6]))["observation"] == obs[6]).all())
        True
    """

    key = FRAME_KEY  # what a slot stores of its screen

    def __init__(
        self,
        capacity: int = 5000,
        gap: int = 5,
        reuse_sample_buffer: bool = False,
        channels_last: bool = False,
        transform: Transform | None = None,
    ) -> None:
        self.capacity, self.gap = int(capacity), int(gap)
        self.sampler = FramePairSampler(gap)
        self.buffer = ReplayBuffer(
            storage=FrameStorage(self.capacity),
            sampler=self.sampler,
            transform=RebuildFramePairs(reuse_sample_buffer, channels_last, transform),
        )
        self.written = 0  # screens written since the start (absolute position of the next)
        self._episode_start = 0
        self._last_was_end = True  # the next screen starts an episode
        self._pending: torch.Tensor | None = None  # next frame of the newest, open step
        self._pending_row: torch.Tensor | None = None  # what its slot will store

    def __len__(self) -> int:
        """Sampleable transitions."""
        return int(self.sampler.valid(self.buffer.storage).sum())

    @property
    def nbytes(self) -> int:
        """Bytes the ring allocates (all slots, once the first batch is written)."""
        storage = self.buffer.storage
        return 0 if not storage.initialized else storage._storage.bytes()

    def extend(self, batch: TensorDictBase) -> torch.Tensor:
        """Write a time-ordered batch ``[T]`` of one env; returns each step's absolute position."""
        if batch.batch_dims != 1:
            raise ValueError(
                f"FrameReplay.extend takes one env's steps [T], got {tuple(batch.shape)}; "
                "use a single-env collector or write each env's slice in turn."
            )
        if FRAME_KEY not in batch.keys() or (FRAME_KEY,) not in batch.get("next").keys(True):
            raise KeyError(
                "the replay memory stores each step's 'frame' and ('next', 'frame') (the "
                "masked uint8 screen that FramePair pairs): collect from an env built with "
                "network_input=True (make_rl_env), or keep 'frame' where you exclude keys"
            )
        root = batch.get(FRAME_KEY)
        nxt = batch.get(("next", FRAME_KEY))
        done = batch.get(("next", "done")).reshape(-1)
        ends = done.clone()  # an episode (or a contiguous stretch of the stream) ends here
        ends[:-1] |= (nxt[:-1] != root[1:]).flatten(1).any(1)
        # The stored rows of the next screens needed: each episode's last, and the batch's
        # last step's (the stream's open end). Frames are the screens; features are computed.
        need = ends.clone()
        need[-1] = True
        idx = need.nonzero().squeeze(-1)
        next_rows = dict(zip(idx.tolist(), self._next_rows(batch, idx).unbind(0)))
        values = self._root_rows(batch)
        rows: list[tuple[torch.Tensor, int]] = []  # (stored row, step index or -1: last screen)
        if self._pending is not None and not torch.equal(self._pending, root[0]):
            rows.append((self._pending_row, -1))  # the stream broke: close the open episode
        at = torch.empty(len(batch), dtype=torch.long)
        for t in range(len(batch)):
            at[t] = self.written + len(rows)
            rows.append((values[t], t))
            if ends[t]:
                rows.append((next_rows[t], -1))
        self._pending = None if ends[-1] else nxt[-1].clone()
        self._pending_row = None if ends[-1] else next_rows[len(batch) - 1].clone()
        self._write(rows, batch)
        return at

    def _root_rows(self, batch: TensorDictBase) -> torch.Tensor:
        """What a slot stores of each step's screen ``[T, ...]``: the frame itself."""
        return batch.get(FRAME_KEY)

    def _next_rows(self, batch: TensorDictBase, steps: torch.Tensor) -> torch.Tensor:
        """What a slot stores of the next screens of ``steps``: the frames themselves."""
        return batch.get(("next", FRAME_KEY))[steps]

    def _write(self, rows: list[tuple[torch.Tensor, int]], batch: TensorDictBase) -> None:
        steps = torch.tensor([t for _, t in rows])
        has = steps >= 0
        src = steps.clamp_min(0)
        starts = []
        for _, t in rows:
            if self._last_was_end:
                self._episode_start = self.written + len(starts)
            starts.append(self._episode_start)
            self._last_was_end = t < 0

        def pick(key):
            value = batch.get(key)[src]
            return value * has.view(-1, *[1] * (value.dim() - 1)).to(value.dtype)

        slots = TensorDict(
            {
                self.key: torch.stack([f for f, _ in rows]),
                "action": pick("action"),
                "reward": pick(("next", "reward")).to(torch.float32),
                "done": pick(("next", "done")),
                "terminated": pick(("next", "terminated")),
                "has_transition": has,
                "pos": self.written + torch.arange(len(rows)),
                "episode_start": torch.tensor(starts),
            },
            batch_size=[len(rows)],
        )
        self.buffer.extend(slots)
        self.written += len(rows)

    def get(self, positions: torch.Tensor) -> TensorDictBase:
        """The transitions at absolute ``positions`` (as :meth:`extend` returned them)."""
        storage = self.buffer.storage
        slots = self.sampler.ring_index(storage, positions.reshape(-1))
        return self.buffer._transform(storage.get(self.sampler.quadruples(storage, slots)))

    def sample(self, batch_size: int) -> TensorDictBase:
        """``batch_size`` transitions drawn uniformly (with replacement)."""
        return self.buffer.sample(batch_size)

    def state_dict(self) -> dict[str, Any]:
        """Plain tensors and numbers (``torch.load(weights_only=True)`` reads them)."""
        storage = self.buffer.storage
        slots = {}
        if len(storage):
            filled = storage.get(slice(None))
            slots = filled[filled.get("pos").argsort()].to_dict()  # oldest first
        return {
            "slots": slots,
            "written": self.written,
            "episode_start": self._episode_start,
            "last_was_end": self._last_was_end,
            "pending": self._pending,
            **({} if self.key == FRAME_KEY else {"pending_row": self._pending_row}),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.buffer.empty()
        if state["slots"]:
            n = len(state["slots"]["pos"])
            # Oldest first into an empty ring keeps the slots cyclic in time order.
            self.buffer.extend(TensorDict(state["slots"], batch_size=[n]))
        self.written = state["written"]
        self._episode_start = state["episode_start"]
        self._last_was_end = state["last_was_end"]
        self._pending = state["pending"]
        self._pending_row = state.get("pending_row", self._pending)


class FeaturePairSampler(FramePairSampler):
    """Uniform over stored transitions of a :class:`FeatureReplay`: ``[B, n + 1]`` ring
    indices (t, ..., t+n; n = 1: t and t+1). A feature row is a whole observation (the frame
    pair is inside it), so only the successors must be written; no earlier frame is needed.
    With ``n`` > 1 a transition is sampleable once its n successors are written (an
    episode's end among them shortens the return, :class:`FeaturePairs`), so that its
    n-step target never changes while it is in the memory (the loss caches it per index)."""

    def __init__(self, n: int = 1) -> None:
        super().__init__(gap=0)
        self.n = int(n)

    def valid(self, storage) -> torch.Tensor:
        if len(storage) == 0:
            return torch.zeros(0, dtype=torch.bool)
        pos, _, has = self._meta(storage)
        return has & (pos + self.n <= pos.max())

    def quadruples(self, storage, slots: torch.Tensor) -> torch.Tensor:
        """Ring indices ``[B, n + 1]`` of observations t, ..., t+n (the name is the frames')."""
        p = self._meta(storage)[0][slots]
        return self.ring_index(storage, p.unsqueeze(-1) + torch.arange(self.n + 1))


class FeaturePairs(Transform):
    """Sample transform of a :class:`FeatureReplay`: slots ``[B, 2]`` (t, t+1) to transitions
    ``[B]`` with ``features`` and ``("next", "features")`` (as stored: float16 by default),
    ``action``, ``("next", "reward" | "done" | "terminated")`` and ``index``.

    With ``n`` > 1 (slots ``[B, n + 1]``: ``rl.n_step``, not in the paper), the transition
    is the n-step one (DQfD's, Rainbow's): ``("next", "reward")`` is
    ``sum_{m<k} gamma^m r_{t+m}``, s' is s_{t+k} and ``steps_to_next_obs`` is k, where
    k = n, or fewer where the episode ends first (its done and terminated are then the last
    step's). TorchRL's TD(0) estimator discounts the bootstrap by ``gamma ** k`` when a
    sample carries ``steps_to_next_obs``, as it does for its own ``MultiStepTransform``.
    """

    def __init__(self, n: int = 1, gamma: float = 0.9) -> None:
        super().__init__(in_keys=[FEATURES_KEY], out_keys=[FEATURES_KEY])
        self.n, self.gamma = int(n), float(gamma)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        rows = tensordict.get(FEATURES_KEY)
        first = tensordict.exclude(FEATURES_KEY)[:, 0].contiguous()
        nxt = {"reward": first.get("reward"), "done": first.get("done"),
               "terminated": first.get("terminated")}  # fmt: skip
        extra, k = {}, torch.ones(len(rows), dtype=torch.long)
        if self.n > 1:
            done = tensordict.get("done")[:, : self.n].reshape(len(rows), self.n)
            has = tensordict.get("has_transition")[:, 1 : self.n].reshape(len(rows), -1)
            # step m is in the return while no earlier step ended its episode and each
            # screen up to it was acted in (a stream's break closes an episode without done)
            more = ~done[:, :-1] & has
            alive = torch.cat([torch.ones_like(done[:, :1]), more], 1).long().cumprod(1)
            k = alive.sum(1)  # steps in the return: n, or up to the episode's end
            disc = self.gamma ** torch.arange(self.n, dtype=torch.float32)
            reward = tensordict.get("reward")[:, : self.n].reshape(len(rows), self.n)
            nxt["reward"] = (reward * disc * alive).sum(1, keepdim=True)
            last = (k - 1).view(-1, 1, 1)  # the return's last step
            for key in ("done", "terminated"):
                nxt[key] = tensordict.get(key)[:, : self.n].gather(1, last).reshape(-1, 1)
            extra = {"steps_to_next_obs": k.view(-1, 1).to(torch.float32)}
        at = torch.arange(len(rows))
        second = tensordict.get("action")[at, k], tensordict.get("has_transition")[at, k]
        return TensorDict(
            {
                FEATURES_KEY: rows[:, 0],
                "action": first.get("action"),
                "index": first.get("pos"),
                **extra,
                "next": {FEATURES_KEY: rows[at, k], **nxt, **_logged_next(*second)},
            },
            batch_size=tensordict.shape[:1],
        )


#: Storage dtypes of :class:`FeatureReplay` (``rl.feature_dtype``).
FEATURE_DTYPES = {"float16": torch.float16, "bfloat16": torch.bfloat16, "float32": torch.float32}


class FeatureReplay(FrameReplay):
    """Stage 5's fast-path memory (``rl.frozen_layers`` > 0): the most recent observations as
    the frozen trunk's features, one row per observation.

    The ring, its slots and its stream bookkeeping are :class:`FrameReplay`'s; a slot stores
    the trunk's ``features`` of its observation (``[c, h, w]``, ``dtype``) instead of a frame,
    and s' is the next row within the episode (:class:`FeaturePairSampler`). The acting side
    wrote ``features`` for every state it acted in (:class:`~steer_torchrl.rl.agent.SafeAgent`
    with ``trunk_layers``); ``encoder`` computes them for the screens it never acted in (an
    episode's last, and the batch's open end), from ``("next", "observation")``, unless the
    batch carries ``("next", "features")`` (the trunk as an env transform,
    :class:`~steer_torchrl.models.FrozenTrunk`). The recipe's observation transforms ran
    before the trunk (in the env), so none run here. Frames still decide where the stream
    breaks, as in :class:`FrameReplay`.

    Args:
        capacity: observations kept (paper: 5000 frames).
        encoder: observations ``[n, 6, h, w]`` to features ``[n, c, h', w']`` (the trunk).
        dtype: ``"float16"`` (default: 864 values a row at k = 4 are 1.7 KB; Q's values
            move by ~1e-4, ``tests/test_rl_frozen.py``), ``"bfloat16"`` or ``"float32"``.
        n_step, gamma: n-step transitions (:class:`FeaturePairs`; 1, the default, is the
            paper's one-step), discounted by ``gamma``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from steer_torchrl.models import PaperCNN
        >>> q = PaperCNN(head="q").eval()
        >>> encoder = lambda obs: q.features_at(obs, 4)
        >>> frames = torch.randint(0, 256, (9, 3, 144, 192), dtype=torch.uint8)
        >>> obs = torch.cat([frames, frames[[0, 0, 0, 0, 0, 0, 1, 2, 3]]], 1)
        >>> step = TensorDict({"frame": frames[:8], "features": encoder(obs[:8]),
        ...     "action": torch.zeros(8, 3).long(),
        ...     "next": {"frame": frames[1:], "observation": obs[1:], "reward": torch.zeros(8, 1),
        ...              "done": torch.zeros(8, 1).bool(), "terminated": torch.zeros(8, 1).bool()}},
        ...     batch_size=[8])
        >>> memory = FeatureReplay(100, encoder)
        >>> _ = memory.extend(step)
        >>> memory.sample(4)["next", "features"].shape, memory.nbytes < 100 * 2 * 16 * 6 * 9 + 10_000
        (torch.Size([4, 16, 6, 9]), True)
    """

    key = FEATURES_KEY

    def __init__(
        self,
        capacity: int = 5000,
        encoder=None,
        dtype: str = "float16",
        n_step: int = 1,
        gamma: float = 0.9,
    ) -> None:
        if dtype not in FEATURE_DTYPES:
            raise ValueError(f"feature dtype must be one of {list(FEATURE_DTYPES)}, got {dtype!r}")
        self.capacity, self.gap = int(capacity), 0
        self.encoder, self.dtype = encoder, FEATURE_DTYPES[dtype]
        self.sampler = FeaturePairSampler(n_step)
        self.buffer = ReplayBuffer(
            storage=FrameStorage(self.capacity),
            sampler=self.sampler,
            transform=FeaturePairs(n_step, gamma),
        )
        self.written, self._episode_start, self._last_was_end = 0, 0, True
        self._pending: torch.Tensor | None = None
        self._pending_row: torch.Tensor | None = None

    def _store(self, x: torch.Tensor) -> torch.Tensor:
        x = x.detach().to("cpu").to(self.dtype)
        if self.dtype == torch.float16 and not bool(torch.isfinite(x).all()):
            raise ValueError(
                "the trunk's features overflow float16 (beyond 65504): run with "
                "rl.feature_dtype=bfloat16 or float32"
            )
        return x

    def _root_rows(self, batch: TensorDictBase) -> torch.Tensor:
        if FEATURES_KEY not in batch.keys():
            raise KeyError(
                "the feature memory stores each step's 'features' (rl.frozen_layers > 0): act "
                "with SafeAgent(trunk_layers=k), or put the FrozenTrunk transform in the env"
            )
        return self._store(batch.get(FEATURES_KEY))

    def _next_rows(self, batch: TensorDictBase, steps: torch.Tensor) -> torch.Tensor:
        nxt = batch.get("next")
        if FEATURES_KEY in nxt.keys():
            return self._store(nxt.get(FEATURES_KEY)[steps])
        if self.encoder is None:
            raise ValueError("FeatureReplay needs encoder= (the trunk) for the next screens")
        with torch.no_grad():
            return self._store(self.encoder(nxt.get("observation")[steps]))


class StreamReplay:
    """One :class:`FrameReplay` per collector worker, sampled as one memory.

    A frame ring rebuilds each transition's frame pairs from the frames around it, so every
    ring must hold one continuous stream: batches of several workers written into one ring
    would break an episode at every batch and pair the first ``gap`` frames after each break
    with the wrong past. Each worker (``steer_torchrl.rl.collectors.worker_batches``) gets its own
    ring of ``capacity / workers`` screens, so the memory as a whole still holds the
    ``capacity`` most recent screens; :meth:`sample` draws uniformly over all transitions.

    Examples:
        >>> memory = StreamReplay(capacity=5000, workers=2)
        >>> [m.capacity for m in memory.streams]
        [2500, 2500]
    """

    def __init__(
        self,
        capacity: int = 5000,
        gap: int = 5,
        workers: int = 1,
        reuse_sample_buffer: bool = False,
        channels_last: bool = False,
        transform: Transform | None = None,
        stream=None,
    ) -> None:
        # stream: capacity -> a ring (a FeatureReplay for the fast path); default FrameReplay
        if stream is None:

            def stream(n: int) -> FrameReplay:
                return FrameReplay(n, gap, reuse_sample_buffer, channels_last, transform)

        self.streams = [stream(capacity // workers) for _ in range(workers)]

    def __len__(self) -> int:
        return sum(len(m) for m in self.streams)

    def extend(self, batch: TensorDictBase, worker: int = 0) -> torch.Tensor:
        """Write worker ``worker``'s time-ordered steps ``[T]``."""
        return self.streams[worker].extend(batch)

    def sample(self, batch_size: int) -> TensorDictBase:
        """``batch_size`` transitions drawn uniformly over every stream (with replacement).

        Each carries ``stream`` (int64): with ``index``, it names the transition uniquely.
        """
        if len(self.streams) == 1:
            sample = self.streams[0].sample(batch_size)
            sample.set("stream", torch.zeros(sample.shape, dtype=torch.long))
            return sample
        sizes = torch.tensor([len(m) for m in self.streams], dtype=torch.float)
        counts = torch.bincount(
            torch.multinomial(sizes, batch_size, replacement=True), minlength=len(sizes)
        )
        parts = []
        for w, (m, n) in enumerate(zip(self.streams, counts)):
            if n > 0:
                part = m.sample(int(n))
                part.set("stream", torch.full(part.shape, w, dtype=torch.long))
                parts.append(part)
        return torch.cat(parts) if len(parts) > 1 else parts[0]

    def state_dict(self) -> dict[str, Any]:
        return {"streams": [m.state_dict() for m in self.streams]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if "streams" not in state:
            raise ValueError(
                "the checkpoint's replay memory is one ring, a layout older than this version's "
                "worker streams: start a new run directory (or rerun the stage with --from)"
            )
        if len(state["streams"]) != len(self.streams):
            raise ValueError(
                f"the checkpoint's replay memory has {len(state['streams'])} worker streams, "
                f"this run collects with {len(self.streams)}: resume with the same "
                "collector.num_collectors (or start a new run directory)"
            )
        for m, s in zip(self.streams, state["streams"]):
            m.load_state_dict(s)


class FramePairReplayBuffer(ReplayBuffer):
    """:class:`FrameReplay` as a TorchRL ``ReplayBuffer``: what ``ReplayBufferTrainer`` (and so
    ``DQNTrainer``) takes, with each screen stored once, as uint8.

    ``extend`` takes one env's steps in time order (a single-env collector's batch ``[T]``, or
    the ``reshape(-1)`` of its ``[1, T]``, which is what ``DQNTrainer``'s
    ``ReplayBufferTrainer(flatten_tensordicts=True)`` passes) and writes them into the ring;
    ``sample`` returns full transitions ``[B]`` with both frame pairs rebuilt, exactly the
    observations the agent saw. The ring and its sampler are :class:`FrameReplay`'s (the
    storage is shared with its inner buffer, which TorchRL's storages allow).

    One stream only. A frame ring rebuilds each pair from the frames around it, so several
    envs' steps flattened into one batch (``[envs, T]`` to ``[envs * T]``: a batched env or
    several collector workers) would break each env's stream at every batch and pair its
    first ``gap`` frames with the wrong past. ``extend`` refuses such a batch where it can see
    one (the collector's ``("collector", "traj_ids")`` changes without an episode's end);
    :class:`StreamReplay`, one ring per worker, is our own loop's answer.

    Args:
        capacity: screens kept (paper: 5000 frames).
        gap: FramePair's gap in decisions (paper: 5).
        batch_size: transitions per :meth:`sample` (and per step of ``iter(buffer)``).
        reuse_sample_buffer, channels_last, transform: :class:`FrameReplay`'s.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> frames = torch.randint(0, 256, (9, 3, 144, 192), dtype=torch.uint8)
        >>> steps = TensorDict({"frame": frames[:8], "action": torch.zeros(8, 3).long(),
        ...     "next": {"frame": frames[1:], "reward": torch.zeros(8, 1),
        ...              "done": torch.zeros(8, 1).bool(), "terminated": torch.zeros(8, 1).bool()}},
        ...     batch_size=[8])
        >>> buffer = FramePairReplayBuffer(capacity=100, batch_size=4)
        >>> _ = buffer.extend(steps)
        >>> len(buffer), buffer.sample()["next", "observation"].shape
        (7, torch.Size([4, 6, 144, 192]))
    """

    def __init__(
        self,
        capacity: int = 5000,
        gap: int = 5,
        batch_size: int | None = 32,
        reuse_sample_buffer: bool = False,
        channels_last: bool = False,
        transform: Transform | None = None,
    ) -> None:
        frames = FrameReplay(capacity, gap, reuse_sample_buffer, channels_last, transform)
        super().__init__(
            storage=frames.buffer.storage, sampler=frames.sampler, batch_size=batch_size
        )
        self.frames = frames

    def __len__(self) -> int:
        """Sampleable transitions."""
        return len(self.frames)

    @property
    def write_count(self) -> int:
        """Screens written so far (steps, plus one last screen per episode end)."""
        return self.frames.written

    @property
    def nbytes(self) -> int:
        """Bytes the ring allocates (all ``capacity`` slots, from the first write on)."""
        return self.frames.nbytes

    def extend(self, data: TensorDictBase, *, update_priority: bool | None = None) -> torch.Tensor:
        """Write one env's time-ordered steps ``[T]``; returns each step's absolute position."""
        if data.batch_dims == 2 and data.shape[0] == 1:
            data = data[0]
        ids = data.get(("collector", "traj_ids"), None) if data.batch_dims == 1 else None
        if ids is not None and len(data) > 1:
            ended = data.get(("next", "done")).reshape(-1)[:-1]
            if ((ids[1:] != ids[:-1]) & ~ended).any():
                raise ValueError(
                    "FramePairReplayBuffer holds one env's stream, but this batch interleaves "
                    "several (its trajectory ids change without an episode's end): collect "
                    "with one env and one collector worker, or use StreamReplay"
                )
        return self.frames.extend(data)

    def add(self, data: TensorDictBase) -> int:
        """Write one step (a ``[]`` tensordict)."""
        return int(self.extend(data.unsqueeze(0))[0])

    def sample(self, batch_size: int | None = None, return_info: bool = False) -> Any:
        """``batch_size`` (default: the buffer's) transitions drawn uniformly, with replacement."""
        batch_size = self.batch_size if batch_size is None else batch_size
        if batch_size is None:
            raise RuntimeError("give sample() a batch_size, or the buffer one (batch_size=)")
        out = self.frames.sample(batch_size)
        return (out, {}) if return_info else out

    def empty(self, empty_write_count: bool = True) -> None:
        """Forget every screen (a fresh ring)."""
        empty = {"slots": {}, "written": 0, "episode_start": 0, "last_was_end": True}
        self.frames.load_state_dict({**empty, "pending": None})

    def state_dict(self) -> dict[str, Any]:
        """:meth:`FrameReplay.state_dict`: plain tensors and numbers."""
        return self.frames.state_dict()

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.frames.load_state_dict(state_dict)


@dataclass
class FramePairReplayConfig:
    """TorchRL config of :class:`FramePairReplayBuffer` (``replay_buffer/steer_frame_pair``).

    The constructor's fields. A virtual subclass of TorchRL's ``ReplayBufferBaseConfig`` once
    :func:`steer_torchrl.torchrl_configs.register` has run, so that importing this module
    leaves TorchRL's config package and Hydra's ConfigStore alone.

    Examples:
        >>> from hydra.utils import instantiate
        >>> buffer = instantiate(FramePairReplayConfig(capacity=100, batch_size=8))
        >>> buffer.frames.capacity, buffer.batch_size
        (100, 8)
    """

    capacity: int = 5000
    gap: int = 5
    batch_size: int | None = 32
    reuse_sample_buffer: bool = False
    channels_last: bool = False
    _partial_: bool = False
    _target_: str = "steer_torchrl.rl.replay.FramePairReplayBuffer"

    def __post_init__(self) -> None:
        """TorchRL's configs all have one (``ConfigBase``); there is nothing to check here."""
