"""The paper's convolutional network (Hilleli & El-Yaniv, Fig. "policy network's architecture").

One trunk serves all four networks of the paper: the policy P (3-way softmax), the reward
network R and the safety network S (one tanh unit each) and the Q-network (3 linear units).
Only the head differs, so parameters can be copied between them by name (see ``init.py``).

Parameter names are part of the public API, because initialisation copies by name:

    features.conv1 .. features.conv4   4x4 convolutions (each followed by ReLU + 2x2 max-pool)
    fc                                 the 100-unit fully connected layer
    head                               the last fully connected layer (3 or 1 units)
"""

from __future__ import annotations

import contextlib
import enum
from collections import OrderedDict
from dataclasses import dataclass, field, replace

import torch
from torch import nn

from steer_torchrl.models.pool import MaxPool2x2
from steer_torchrl.ranges import check_ranges, ranged

__all__ = [
    "CNNConfig",
    "Head",
    "PaperCNN",
    "conv_autocast",
    "conv_output_shape",
    "feature_shape",
    "network_input",
]

CONV_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


class Head(str, enum.Enum):
    """Which of the paper's four networks a :class:`PaperCNN` is.

    ``policy`` outputs 3 logits (softmax gives P over the keys none/left/right), ``reward`` and
    ``safety`` one tanh unit in [-1, 1], ``q`` 3 linear action values.
    """

    POLICY = "policy"
    REWARD = "reward"
    SAFETY = "safety"
    Q = "q"

    @property
    def out_features(self) -> int:
        """Number of units of the last layer for this head."""
        return 1 if self in (Head.REWARD, Head.SAFETY) else 3


@dataclass
class CNNConfig:
    """Hyperparameters of :class:`PaperCNN`; the defaults are the paper's.

    Attributes:
        head: which network this is (``"policy"``, ``"reward"``, ``"safety"`` or ``"q"``).
        in_channels: input channels; two RGB frames stacked on channels (t and t - 0.5 s).
        height: input height after preprocessing (paper: 144).
        width: input width after preprocessing (paper: 192).
        conv_channels: output channels of the four convolutions (paper: 6, 8, 16, 16).
        kernel_size: square kernel of every convolution, valid padding, stride 1 (paper: 4).
        pool_size: max-pool window and stride after every convolution (paper: 2).
        fc_units: units of the hidden fully connected layer (paper: 100).
        dropout: dropout rate applied to the FC100 activations, before the head. The paper
            says only "dropout for regularization" (Srivastava et al. 2014); 0.5 is that
            paper's recommended rate for hidden units. Set 0 to disable.
        out_features: units of the head; ``None`` takes the head's default (3 or 1).
        weight_init: ``"glorot"`` (Glorot-uniform weights, zero biases: the defaults of
            Lasagne, the library the paper used) or ``"torch"`` (PyTorch's defaults).
        channels_last: store the conv weights channels-last (NHWC). Same results (to ~1e-6)
            and, on the 2-core CPU of ``tools/bench_train.py``, a faster training step,
            because oneDNN's convolutions with so few channels prefer NHWC; inputs may stay
            NCHW (the first convolution converts them).
        conv_dtype: ``"float32"`` (the default) or ``"bfloat16"``: the convolutions, ReLUs
            and pools run under ``torch.autocast`` in bfloat16 (mixed precision: the weights
            stay float32, FC100, the head and whatever loss follows run in float32 on the
            features cast back). On CPUs with AMX / AVX512-BF16 oneDNN's bf16 convolutions
            make a batch-32 update faster (``tools/bench_learner.py``); the outputs
            move by ~1e-3 (bf16 keeps 8 bits of mantissa). Without such a CPU it is slower.

    Examples:
        >>> from steer_torchrl.models import CNNConfig, PaperCNN
        >>> cfg = CNNConfig(head="reward", dropout=0.0)
        >>> PaperCNN(cfg).head.out_features  # the reward head: one tanh unit
        1
    """

    head: Head | str = Head.POLICY
    in_channels: int = ranged(6, ge=1)
    height: int = ranged(144, ge=1)
    width: int = ranged(192, ge=1)
    conv_channels: tuple[int, ...] = field(default=(6, 8, 16, 16))
    kernel_size: int = ranged(4, ge=1)
    pool_size: int = ranged(2, ge=1)
    fc_units: int = ranged(100, ge=1)
    dropout: float = ranged(0.5, ge=0.0, lt=1.0, what="the dropout rate")
    out_features: int | None = ranged(None, ge=1, also=(None,))
    weight_init: str = "glorot"
    channels_last: bool = False
    conv_dtype: str = "float32"

    def __post_init__(self) -> None:
        check_ranges(self)
        self.head = Head(self.head)
        self.conv_channels = tuple(self.conv_channels)
        if self.conv_dtype not in CONV_DTYPES:
            raise ValueError(
                f"conv_dtype must be one of {sorted(CONV_DTYPES)}, got {self.conv_dtype!r}"
            )
        if self.weight_init not in ("glorot", "torch"):
            raise ValueError(f"weight_init must be 'glorot' or 'torch', got {self.weight_init!r}")

    @classmethod
    def resolve(cls, cfg: CNNConfig | None = None, **overrides: object) -> CNNConfig:
        """``cfg`` with ``overrides`` applied (the paper's defaults when ``cfg`` is None)."""
        if cfg is None:
            return cls(**overrides)  # type: ignore[arg-type]
        return replace(cfg, **overrides) if overrides else cfg  # type: ignore[arg-type]

    @property
    def num_outputs(self) -> int:
        """Units of the head (``out_features`` or the head's default)."""
        return self.out_features if self.out_features is not None else self.head.out_features


def conv_output_shape(cfg: CNNConfig) -> tuple[int, int, int]:
    """Shape (C, H, W) of the convolution stack's output, computed from the config.

    Each block is a valid convolution (size - k + 1) then a floor-dividing max-pool.

    Examples:
        >>> conv_output_shape(CNNConfig())
        (16, 6, 9)
    """
    h, w = cfg.height, cfg.width
    for _ in cfg.conv_channels:
        h = (h - cfg.kernel_size + 1) // cfg.pool_size
        w = (w - cfg.kernel_size + 1) // cfg.pool_size
        if h < 1 or w < 1:
            raise ValueError(f"input {cfg.height}x{cfg.width} is too small for {cfg}")
    return cfg.conv_channels[-1], h, w


def feature_shape(cfg: CNNConfig, blocks: int) -> tuple[int, int, int]:
    """Shape (C, H, W) after the first ``blocks`` conv blocks (conv + ReLU + pool) of ``cfg``.

    ``blocks`` = 0 is the input itself; ``len(cfg.conv_channels)`` is
    :func:`conv_output_shape`.

    Examples:
        >>> feature_shape(CNNConfig(), 4), feature_shape(CNNConfig(), 2)
        ((16, 6, 9), (8, 33, 45))
    """
    if not 0 <= blocks <= len(cfg.conv_channels):
        raise ValueError(
            f"blocks must be in [0, {len(cfg.conv_channels)}] for {cfg.conv_channels}, got {blocks}"
        )
    c, h, w = cfg.in_channels, cfg.height, cfg.width
    for c_out in cfg.conv_channels[:blocks]:
        c = c_out
        h = (h - cfg.kernel_size + 1) // cfg.pool_size
        w = (w - cfg.kernel_size + 1) // cfg.pool_size
    return c, h, w


def channels_last_like(x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``x`` (``[B, C, H, W]``) in channels-last where the convolution's ``weight`` is.

    oneDNN converts an NCHW input for an NHWC weight itself, at a higher cost than doing it
    first (measured at conv1, batch 1: ``BENCHMARKS.md``, "What made the decision fast").
    """
    if x.dim() == 4 and weight.is_contiguous(memory_format=torch.channels_last):
        return x.contiguous(memory_format=torch.channels_last)
    return x


def network_input(x: torch.Tensor, cfg: CNNConfig) -> torch.Tensor:
    """The network's first operation: uint8 images to floats in [0, 1]; floats pass as they are.

    Frames stay uint8 from the screen to the network (the env's ``observation``, the datasets,
    the replay memory), as in SB3, whose ``preprocess_obs`` divides image observations by 255
    (``normalize_images``). Here the rule is the tensor's dtype: uint8 is divided by 255, in
    the dtype the convolutions run in (``cfg.conv_dtype``: ``u8 / 255`` rounds once either
    way); a floating observation (from a transform a recipe added, say) is taken as it is.
    The memory format is kept (an NHWC uint8 batch stays NHWC).

    Examples:
        >>> import torch
        >>> network_input(torch.tensor([0, 51, 255], dtype=torch.uint8), CNNConfig()).tolist()
        [0.0, 0.20000000298023224, 1.0]
    """
    if x.dtype == torch.uint8:
        return x.to(CONV_DTYPES[cfg.conv_dtype]).div_(255.0)
    return x


def conv_autocast(cfg: CNNConfig, x: torch.Tensor) -> contextlib.AbstractContextManager:
    """The context the convolution stack of a ``cfg`` network runs in, for input ``x``.

    ``torch.autocast`` to ``cfg.conv_dtype`` on ``x``'s device where that is not float32;
    otherwise nothing (not ``autocast(enabled=False)``, which would switch off a caller's own
    autocast region). Leave the context before FC100: see ``CNNConfig.conv_dtype``.
    """
    if cfg.conv_dtype == "float32":
        return contextlib.nullcontext()
    return torch.autocast(x.device.type, dtype=CONV_DTYPES[cfg.conv_dtype])


def run_layers(layers: list[nn.Module], x: torch.Tensor, conv=None) -> torch.Tensor:
    """Apply a conv / ReLU / max-pool stack to ``x``, each ReLU that precedes a max-pool after it.

    Max-pooling and ReLU commute exactly (``relu(max(a, b)) == max(relu(a), relu(b))``, and
    the gradients are the same), so pooling first runs the ReLU on a quarter of the elements.
    ``conv(j, layer, x)``, if given, runs convolution ``layer`` (the ``j``-th layer) instead of
    ``layer(x)`` (see :class:`~steer_torchrl.models.FusedCNNs`).
    """
    i = 0
    while i < len(layers):
        layer = layers[i]
        if isinstance(layer, nn.ReLU) and i + 1 < len(layers):
            if isinstance(layers[i + 1], nn.MaxPool2d):
                x = torch.relu(layers[i + 1](x))
                i += 2
                continue
        x = conv(i, layer, x) if conv is not None and isinstance(layer, nn.Conv2d) else layer(x)
        i += 1
    return x


def make_features(cfg: CNNConfig) -> nn.Sequential:
    """The convolution stack ``conv1, relu1, pool1, ..., conv4, relu4, pool4``.

    Shared by :class:`PaperCNN` and the autoencoder so their parameter names agree.
    """
    layers: OrderedDict[str, nn.Module] = OrderedDict()
    c_in = cfg.in_channels
    for i, c_out in enumerate(cfg.conv_channels, start=1):
        layers[f"conv{i}"] = nn.Conv2d(c_in, c_out, cfg.kernel_size)
        layers[f"relu{i}"] = nn.ReLU()
        # 2x2 pools (the paper's) take the fast inference path of MaxPool2x2 (see pool.py).
        pool = MaxPool2x2() if cfg.pool_size == 2 else nn.MaxPool2d(cfg.pool_size)
        layers[f"pool{i}"] = pool
        c_in = c_out
    return nn.Sequential(layers)


def glorot_init_(module: nn.Module) -> None:
    """Glorot-uniform weights and zero biases for every conv and linear layer (Lasagne's)."""
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)):
            nn.init.xavier_uniform_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


class PaperCNN(nn.Module):
    """The paper's CNN: 4 x (conv 4x4 + ReLU + max-pool 2x2), FC 100 + ReLU, dropout, head.

    Input: ``[..., 6, 144, 192]``, uint8 (divided by 255 first: :func:`network_input`) or
    floats in [0, 1], any number of leading batch dimensions (none, ``[B]``, ``[T, B]``, ...). Output: ``[..., k]`` with ``k`` the head's units:

    * ``policy``: logits (the softmax is left to the loss / distribution for stability);
    * ``reward``, ``safety``: ``tanh`` of the head, in [-1, 1];
    * ``q``: linear action values.

    Args:
        cfg: hyperparameters; ``None`` gives the paper's policy network.
        **overrides: fields of :class:`CNNConfig` to change, e.g. ``head="q"``.

    Examples:
        >>> import torch
        >>> net = PaperCNN(head="reward").eval()
        >>> net(torch.rand(2, 6, 144, 192)).shape
        torch.Size([2, 1])
        >>> net.trunk(torch.rand(6, 144, 192)).shape
        torch.Size([100])
    """

    def __init__(self, cfg: CNNConfig | None = None, **overrides: object) -> None:
        super().__init__()
        self.cfg = cfg = CNNConfig.resolve(cfg, **overrides)
        self.features = make_features(cfg)
        c, h, w = conv_output_shape(cfg)
        self.flat_features = c * h * w
        self.fc = nn.Linear(self.flat_features, cfg.fc_units)
        self.dropout = nn.Dropout(cfg.dropout)
        self.head = nn.Linear(cfg.fc_units, cfg.num_outputs)
        if cfg.weight_init == "glorot":
            glorot_init_(self)
        if cfg.channels_last:
            self.features.to(memory_format=torch.channels_last)

    def to_channels_last(self) -> PaperCNN:
        """Convert the conv weights to channels-last in place (see ``CNNConfig.channels_last``).

        Same outputs to ~1e-6; on CPU a batch-32 forward pass is much faster (oneDNN prefers
        NHWC for so few channels) and batch 1 a little. Returns ``self``.
        """
        self.cfg = replace(self.cfg, channels_last=True)
        self.features.to(memory_format=torch.channels_last)
        return self

    def to_contiguous(self) -> PaperCNN:
        """Convert the conv weights back to contiguous NCHW in place (undoes
        :meth:`to_channels_last`, or a ``channels_last`` artifact's layout, e.g. DAgger's P).

        For weights that travel as flat buffers: torch.distributed's gloo backend (the Ray
        collectors' weight pushes) sends and receives contiguous tensors only. Returns ``self``.
        """
        self.cfg = replace(self.cfg, channels_last=False)
        self.features.to(memory_format=torch.contiguous_format)
        return self

    def set_conv_dtype(self, conv_dtype: str) -> PaperCNN:
        """Run the convolutions in ``conv_dtype`` from now on (see ``CNNConfig.conv_dtype``).

        The weights are untouched (float32). Returns ``self``.
        """
        self.cfg = replace(self.cfg, conv_dtype=conv_dtype)
        return self

    @property
    def head_type(self) -> Head:
        """Which network this is."""
        return self.cfg.head  # type: ignore[return-value]

    def _flatten_batch(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Size]:
        if x.dim() < 3:
            raise ValueError(f"expected [..., C, H, W], got shape {tuple(x.shape)}")
        batch = x.shape[:-3]
        # Conv2d wants exactly one batch dim; fold [T, B] (or none) into it and unfold after.
        return x.reshape(-1, *x.shape[-3:]), batch

    def _trunk_flat(self, x: torch.Tensor) -> torch.Tensor:
        # NHWC first, while still uint8: a quarter of the bytes a float transpose moves
        x = network_input(channels_last_like(x, self.features.conv1.weight), self.cfg)
        with conv_autocast(self.cfg, x):
            z = run_layers(list(self.features), x)
        return torch.relu(self.fc(z.flatten(1).to(self.fc.weight.dtype)))

    def trunk(self, x: torch.Tensor) -> torch.Tensor:
        """The 100-d feature: convolutions + FC100 + ReLU (no dropout, no head).

        Args:
            x: ``[..., C, H, W]`` observation.

        Returns:
            ``[..., fc_units]`` features.
        """
        flat, batch = self._flatten_batch(x)
        return self._trunk_flat(flat).reshape(*batch, -1)

    def features_at(self, x: torch.Tensor, blocks: int) -> torch.Tensor:
        """The output of the first ``blocks`` conv blocks on ``x`` (``[..., C, H, W]``).

        The network split in two (:meth:`from_features` is the rest): the frozen trunk of
        stage 5's fast path (``rl.frozen_layers``). ``[..., c, h, w]``, contiguous NCHW, in
        the convolutions' dtype.

        Examples:
            >>> import torch
            >>> q = PaperCNN(head="q").eval()
            >>> x = torch.rand(2, 6, 144, 192)
            >>> torch.allclose(q.from_features(q.features_at(x, 2), 2), q(x), atol=1e-6)
            True
        """
        flat, batch = self._flatten_batch(x)
        if blocks == 0:
            return x
        flat = network_input(channels_last_like(flat, self.features.conv1.weight), self.cfg)
        with conv_autocast(self.cfg, flat):
            z = run_layers(list(self.features)[: 3 * blocks], flat)
        return z.contiguous().reshape(*batch, *z.shape[1:])

    def from_features(self, z: torch.Tensor, blocks: int) -> torch.Tensor:
        """The head output from :meth:`features_at`'s ``blocks``-block features ``z``.

        ``z`` may be stored in a smaller float type (float16 in stage 5's replay): it is cast
        back to float32 first. Runs conv block ``blocks + 1`` onwards, FC100, dropout, head.
        """
        if blocks == 0:
            return self(z)
        flat, batch = self._flatten_batch(z)
        layers = list(self.features)[3 * blocks :]
        h = flat.to(self.fc.weight.dtype)
        if layers:
            h = channels_last_like(h, layers[0].weight)
            with conv_autocast(self.cfg, h):
                h = run_layers(layers, h)
        return self.head_from_conv(h).reshape(*batch, -1)

    def head_from_conv(self, h: torch.Tensor) -> torch.Tensor:
        """FC100, ReLU, dropout and the head (tanh for reward / safety) on the last conv
        block's output ``h`` (``[B, c, h, w]``)."""
        out = self.head(self.dropout(torch.relu(self.fc(h.flatten(1).to(self.fc.weight.dtype)))))
        if self.head_type in (Head.REWARD, Head.SAFETY):
            out = torch.tanh(out)
        return out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Head output for ``x`` of shape ``[..., C, H, W]``; see the class docstring."""
        flat, batch = self._flatten_batch(x)
        out = self.head(self.dropout(self._trunk_flat(flat)))
        if self.head_type in (Head.REWARD, Head.SAFETY):
            out = torch.tanh(out)
        return out.reshape(*batch, out.shape[-1])
