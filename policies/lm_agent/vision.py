"""Frame encoder: RGB frames to visual tokens, many for the current frame and few for history.

As in NaVid, one convolutional encoder sees every frame; its feature map is average-pooled to a
``current_grid x current_grid`` grid for the current frame and a coarser ``history_grid`` grid
for history frames, each cell one token, projected to the language model's width. Learned
embeddings mark the token's grid cell, whether it is current or history, and the frame's age.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from flowdec.errors import FrameError
from policies.lm_agent.config import LMAgentConfig

#: Ages at or beyond this share one age embedding.
MAX_AGE = 128


def prepare_frame(frame: np.ndarray, size: int) -> np.ndarray:
    """Check an HxWx3 uint8 RGB frame and resize it (area interpolation) to size x size x 3."""
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8:
        raise FrameError(
            f"frame must be a uint8 numpy array, got {type(frame).__name__} "
            f"{getattr(frame, 'dtype', '')}"
        )
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.shape[0] < 1 or frame.shape[1] < 1:
        raise FrameError(f"frame must be HxWx3, got shape {frame.shape}")
    if frame.shape[:2] == (size, size):
        return np.ascontiguousarray(frame)
    return cv2.resize(frame, (size, size), interpolation=cv2.INTER_AREA)


def frames_to_tensor(frames: np.ndarray) -> torch.Tensor:
    """(N, S, S, 3) uint8 -> (N, 3, S, S) float32 in [-1, 1]."""
    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float()
    return x / 127.5 - 1.0


class FrameEncoder(nn.Module):
    """Convolutional encoder with two pooled token read-outs.

    ``features(x)``: (N, 3, S, S) -> (N, C, S/8, S/8). ``current_tokens`` / ``history_tokens``:
    features -> (N, g*g, d_model) for g = current_grid / history_grid.
    """

    def __init__(self, config: LMAgentConfig):
        super().__init__()
        c1, c2, c3, c4 = config.vision_channels
        self.config = config
        self.net = nn.Sequential(
            nn.Conv2d(3, c1, 5, stride=2, padding=2),
            nn.GELU(),
            nn.Conv2d(c1, c2, 3, stride=2, padding=1),
            nn.GroupNorm(8 if c2 % 8 == 0 else 1, c2),
            nn.GELU(),
            nn.Conv2d(c2, c3, 3, stride=2, padding=1),
            nn.GroupNorm(8 if c3 % 8 == 0 else 1, c3),
            nn.GELU(),
            nn.Conv2d(c3, c4, 3, stride=1, padding=1),
            nn.GELU(),
        )
        d = config.d_model
        self.proj_current = nn.Linear(c4, d)
        self.proj_history = nn.Linear(c4, d)
        self.cell_current = nn.Parameter(torch.zeros(config.current_grid**2, d))
        self.cell_history = nn.Parameter(torch.zeros(config.history_grid**2, d))
        self.age = nn.Embedding(MAX_AGE, d)
        nn.init.normal_(self.cell_current, std=0.02)
        nn.init.normal_(self.cell_history, std=0.02)
        nn.init.normal_(self.age.weight, std=0.02)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3, S, S) float in [-1, 1] -> (N, C, S/8, S/8)."""
        return self.net(x)

    def _pool(self, feats: torch.Tensor, grid: int) -> torch.Tensor:
        return F.adaptive_avg_pool2d(feats, grid).flatten(2).transpose(1, 2)  # (N, g*g, C)

    def current_tokens(self, feats: torch.Tensor) -> torch.Tensor:
        """(N, C, h, w) -> (N, current_grid**2, d_model), age 0."""
        tok = self.proj_current(self._pool(feats, self.config.current_grid))
        return tok + self.cell_current + self.age.weight[0]

    def history_tokens(self, feats: torch.Tensor, ages: torch.Tensor) -> torch.Tensor:
        """(N, C, h, w), ages (N,) int64 >= 1 -> (N, history_grid**2, d_model)."""
        tok = self.proj_history(self._pool(feats, self.config.history_grid))
        age = self.age(ages.clamp(max=MAX_AGE - 1))[:, None, :]
        return tok + self.cell_history + age
