"""Example: a custom transform added to a recipe through config alone.

The paper suggests "external features" such as road boundaries "easily extracted using simple
image processing algorithms (e.g., the Hough Transform)". ``RoadEdges`` is such a feature as a
TorchRL transform: it reads the screen and writes the angles of the two strongest straight
edges it finds, under ``("features", "road_edges")``. Nothing in steer-torchrl knows it; a
recipe adds it with one override:

    PYTHONPATH=. steer-torchrl run imitation \\
        'env.extra_transforms=[{_target_: examples.external_features.RoadEdges, threshold: 60}]'

(``PYTHONPATH=.`` from the repository root makes ``examples`` importable; your own
transforms only need to be importable).
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import ObservationTransform


class RoadEdges(ObservationTransform):
    """Angles (rad) of the two longest Hough lines of the screen's edges; 0 where none.

    Keys: reads ``pixels``; writes ``("features", "road_edges")`` float32 ``[..., 2]``.

    Args:
        threshold: Hough accumulator threshold (votes a line needs).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> frame = torch.zeros(288, 384, 3, dtype=torch.uint8)
        >>> frame[:, 180:184] = 255  # one vertical line
        >>> out = RoadEdges()(TensorDict(pixels=frame))["features", "road_edges"]
        >>> out.shape
        torch.Size([2])
    """

    def __init__(self, threshold: int = 60) -> None:
        super().__init__(in_keys=["pixels"], out_keys=[("features", "road_edges")])
        self.threshold = int(threshold)

    def _one(self, frame: np.ndarray) -> np.ndarray:
        edges = cv2.Canny(cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY), 50, 150)
        lines = cv2.HoughLinesP(
            edges, 1, np.pi / 180, self.threshold, minLineLength=40, maxLineGap=10
        )
        out = np.zeros(2, np.float32)
        if lines is not None:
            segs = lines.reshape(-1, 4).astype(np.float32)  # (N, 1, 4) in OpenCV 4, (N, 4) in 5
            length = np.hypot(segs[:, 2] - segs[:, 0], segs[:, 3] - segs[:, 1])
            best = segs[np.argsort(-length)[:2]]
            angles = np.arctan2(best[:, 3] - best[:, 1], best[:, 2] - best[:, 0])
            out[: len(angles)] = angles
        return out

    def _apply_transform(self, pixels: torch.Tensor) -> torch.Tensor:
        flat = pixels.reshape(-1, *pixels.shape[-3:]).cpu().numpy()
        out = np.stack([self._one(f) for f in flat])
        return torch.from_numpy(out).reshape(*pixels.shape[:-3], 2)

    def _reset(self, tensordict, tensordict_reset):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        lead = observation_spec["pixels"].shape[:-3]
        observation_spec["features", "road_edges"] = Unbounded(
            shape=(*lead, 2), dtype=torch.float32
        )
        return observation_spec
