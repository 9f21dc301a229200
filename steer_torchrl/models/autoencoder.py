"""Convolutional autoencoder for the paper's unsupervised stage 1 (encoder F0).

The encoder *is* :class:`PaperCNN`'s convolution stack, built by the same function and so
with the same parameter names (``features.conv1`` .. ``features.conv4``): after training,
``init_from(policy, autoencoder, layers=("features",))`` hands F0 to the policy network.

The decoder mirrors the encoder: for each block, nearest upsampling back to the size before
the max-pool, then a 4x4 transposed convolution that undoes the valid convolution's shrink.
Upsampling to explicit sizes (not a factor of 2) restores the rows and columns the floor of
each pool dropped (141 -> 70 -> 141), so the output is exactly 6x144x192. A sigmoid keeps the
reconstruction in [0, 1], the range of the observation.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
import torch.nn.functional as F
from torch import nn

from steer_torchrl.models.cnn import CNNConfig, glorot_init_, make_features, network_input

__all__ = ["ConvAutoencoder"]


def _block_sizes(cfg: CNNConfig) -> list[tuple[int, int]]:
    """Spatial size after each convolution (before its pool), block 1 first."""
    sizes, h, w = [], cfg.height, cfg.width
    for _ in cfg.conv_channels:
        h, w = h - cfg.kernel_size + 1, w - cfg.kernel_size + 1
        sizes.append((h, w))
        h, w = h // cfg.pool_size, w // cfg.pool_size
    return sizes


class ConvAutoencoder(nn.Module):
    """Autoencoder whose encoder is exactly :class:`PaperCNN`'s ``features``.

    Only the convolution fields of the config are used (channels, kernel, pool, input size);
    the FC, dropout and head fields are ignored. Trained with :meth:`loss` (MSE).

    Args:
        cfg: the CNN config whose convolutions to mirror; ``None`` gives the paper's.
        **overrides: fields of :class:`CNNConfig` to change.

    Examples:
        >>> import torch
        >>> ae = ConvAutoencoder()
        >>> x = torch.rand(2, 6, 144, 192)
        >>> ae(x).shape, ae.encode(x).shape
        (torch.Size([2, 6, 144, 192]), torch.Size([2, 16, 6, 9]))
        >>> ae.loss(x).item() > 0
        True
    """

    def __init__(self, cfg: CNNConfig | None = None, **overrides: object) -> None:
        super().__init__()
        self.cfg = cfg = CNNConfig.resolve(cfg, **overrides)
        self.features = make_features(cfg)
        channels = (cfg.in_channels, *cfg.conv_channels)
        layers: OrderedDict[str, nn.Module] = OrderedDict()
        for i, size in reversed(list(enumerate(_block_sizes(cfg), start=1))):
            layers[f"up{i}"] = nn.Upsample(size=size, mode="nearest")
            layers[f"deconv{i}"] = nn.ConvTranspose2d(channels[i], channels[i - 1], cfg.kernel_size)
            layers[f"relu{i}" if i > 1 else "out"] = nn.ReLU() if i > 1 else nn.Sigmoid()
        self.decoder = nn.Sequential(layers)
        if cfg.weight_init == "glorot":
            glorot_init_(self)

    def _fold(self, net: nn.Module, x: torch.Tensor) -> torch.Tensor:
        # Fold any leading batch dims ([], [B], [T, B]) into one for the 2-d layers.
        batch = x.shape[:-3]
        y = net(x.reshape(-1, *x.shape[-3:]))
        return y.reshape(*batch, *y.shape[-3:])

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """F0(x): ``[..., 6, 144, 192]`` (uint8 or floats in [0, 1]) -> ``[..., 16, 6, 9]``."""
        return self._fold(self.features, network_input(x, self.cfg))

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Reconstruction in [0, 1] from a code of :meth:`encode`'s shape."""
        return self._fold(self.decoder, z)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Reconstruct ``x`` (same shape; floats in [0, 1] whatever ``x``'s dtype)."""
        return self.decode(self.encode(x))

    def loss(self, x: torch.Tensor) -> torch.Tensor:
        """Mean squared reconstruction error (of ``x`` in [0, 1]), the stage-1 objective."""
        x = network_input(x, self.cfg)
        return F.mse_loss(self(x), x)
