"""Veil correction: a learned, gated global colour map that takes a veil off a frame before
encoding.

Haze, the whitening under snow, and exposure or white-balance errors lift, grey and tint a whole
frame. The velocity U-Net normalises its features (GroupNorm) and, measured on the shipped model,
left most of such a veil in place: under snow its output stayed 56 luma levels too bright (its
input: 69; ``docs/benchmark/issue16/README.md``). A per-frame colour-affine map ``y -> A y + b``
fitted with the clean frame known would lift snow from 10.7 to 22.6 dB and fog from 15.0 to
20.4 dB on 128 unseen-scene pairs; this module predicts that map blind, from the frame alone.

Model (:class:`VeilNet`): 72 frame statistics (:func:`frame_features`, read from the frame
resized to 128x128: per-channel and luma percentiles, mean and colour covariance, saturation,
gradients, local contrast, dark and bright channels, a white top-hat that sees snow flakes) ->
a two-layer MLP -> 12 affine parameters (``A = I + dA``, ``b``) and a gate logit. The gate is a
ramp from ``gate_low`` (no correction) to ``gate_high`` (all of it); fitting sets ``gate_low``
so that a chosen share of clean training frames (99.5% by default) is left exactly as it is.

Training (:mod:`flowdec.training.fit_veil`, ``flowdec fit-veil``) runs under the model folder's
own protocol, never the evaluation code. Family-aware: clean training frames corrupted by
:class:`~flowdec.augment_family.FamilyCorruptor`, the target the clean frame for the veil
branches (haze, snow, photometric) and the corrupted frame itself for every other branch (noise,
compression, blur and the held-out branch are the flow's job), plus clean frames as their own
target. Held-out: the release's recipe, the target clean for its PixMix and SimSiam-style
branches (mixing pictures laid over the frame, colour jitter).

A folder holds ``veil.json`` (format, :class:`VeilConfig`, how it was fitted) and
``veil.safetensors`` (the MLP and the feature normalisation).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import nn

from flowdec.checkpoint import HeadFiles, LearnedHead
from flowdec.config import ConfigBase
from flowdec.errors import ConfigError, FrameError

#: side of the square frame the features are read from (frames of other sizes are resized)
FEATURE_SIDE = 128
#: length of :func:`frame_features`' rows
NUM_FEATURES = 72
#: outputs of the MLP: 9 entries of dA, 3 of b, the gate logit
NUM_OUTPUTS = 13
#: folder of the veil correction inside a FlowDec model folder
VEIL_SUBDIR = "veil"
CONFIG_NAME = "veil.json"
WEIGHTS_NAME = "veil.safetensors"
VEIL_FORMAT = "flowdec-veil"
VEIL_FORMAT_VERSION = 1
VEIL_FILES = HeadFiles(CONFIG_NAME, WEIGHTS_NAME, VEIL_FORMAT, VEIL_FORMAT_VERSION, "veil model")

_PERCENTILES = (1, 5, 10, 25, 50, 75, 90, 95, 99)
_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)
_TOPHAT_KERNEL = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))


def _check_frames(frames: np.ndarray) -> None:
    if not (
        isinstance(frames, np.ndarray)
        and frames.dtype == np.uint8
        and frames.ndim == 4
        and frames.shape[-1] == 3
    ):
        got = getattr(frames, "shape", None), getattr(frames, "dtype", type(frames).__name__)
        raise FrameError(f"veil correction needs (B, H, W, 3) uint8 frames, got {got}")


def _percentiles(rows: np.ndarray, q: tuple[float, ...]) -> np.ndarray:
    """(B, N) -> (B, len(q)): numpy's default (linear) percentiles, from one sort per row."""
    ranked = np.sort(rows, axis=1)
    pos = np.asarray(q, dtype=np.float64) / 100.0 * (rows.shape[1] - 1)
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, rows.shape[1] - 1)
    frac = (pos - lo).astype(rows.dtype)
    return ranked[:, lo] + frac * (ranked[:, hi] - ranked[:, lo])


def frame_features(frames: np.ndarray) -> np.ndarray:
    """(B, H, W, 3) uint8 frames -> (B, :data:`NUM_FEATURES`) float32 statistics.

    Read from each frame resized to ``FEATURE_SIDE`` x ``FEATURE_SIDE`` (area interpolation),
    in [0, 1]: percentiles of each channel (27) and of luma (9), mean colour (3), colour
    covariance (6), saturation percentiles (4), luma gradient percentiles and mean (6), 8x8
    block contrast (3), dark and bright channel over 8x8 blocks (5 + 5), white top-hat (4).
    """
    _check_frames(frames)
    side = FEATURE_SIDE
    if frames.shape[1:3] != (side, side):
        frames = np.stack(
            [cv2.resize(f, (side, side), interpolation=cv2.INTER_AREA) for f in frames]
        )
    y = frames.astype(np.float32) / 255.0
    n = len(y)
    flat = y.reshape(n, -1, 3)
    r, g, b = flat[..., 0], flat[..., 1], flat[..., 2]
    channels = np.stack([_percentiles(c, _PERCENTILES) for c in (r, g, b)], axis=2)
    out = [channels.reshape(n, -1)]
    luma = y @ _LUMA
    out.append(_percentiles(luma.reshape(n, -1), _PERCENTILES))
    mean = flat.mean(axis=1)
    out.append(mean)
    centred = flat - mean[:, None]
    cov = centred.transpose(0, 2, 1) @ centred / flat.shape[1]
    iu = np.triu_indices(3)
    out.append(cov[:, iu[0], iu[1]])
    high = np.maximum(np.maximum(r, g), b)
    low = np.minimum(np.minimum(r, g), b)
    out.append(_percentiles(high - low, (10, 50, 90, 99)))
    gx = np.abs(np.diff(luma, axis=2)).reshape(n, -1)
    gy = np.abs(np.diff(luma, axis=1)).reshape(n, -1)
    grad = np.concatenate([gx, gy], axis=1)
    out.append(_percentiles(grad, (50, 75, 90, 95, 99)))
    out.append(grad.mean(axis=1, keepdims=True))
    blocks = side // 8
    block_luma = luma.reshape(n, blocks, 8, blocks, 8)
    out.append(_percentiles(block_luma.std(axis=(2, 4)).reshape(n, -1), (10, 50, 90)))
    dark = low.reshape(n, blocks, 8, blocks, 8).min(axis=(2, 4)).reshape(n, -1)
    out.append(_percentiles(dark, (5, 25, 50, 75, 95)))
    bright = high.reshape(n, blocks, 8, blocks, 8).max(axis=(2, 4)).reshape(n, -1)
    out.append(_percentiles(bright, (5, 25, 50, 75, 95)))
    tophat = np.stack(
        [g - cv2.morphologyEx(g, cv2.MORPH_OPEN, _TOPHAT_KERNEL) for g in luma]
    ).reshape(n, -1)
    out.append(_percentiles(tophat, (90, 99, 99.9)))
    out.append((tophat > 0.15).mean(axis=1, keepdims=True))
    return np.concatenate(out, axis=1).astype(np.float32)


@dataclass(frozen=True)
class VeilConfig(ConfigBase):
    """The veil model's settings (a :class:`flowdec.config.ConfigBase`).

    Attributes:
        hidden: width of the MLP's two hidden layers.
        gate_low: gate logit at and below which a frame is left exactly as it is.
        gate_high: gate logit at and above which the whole correction applies
            (``gate_high > gate_low``; linear in between).
    """

    hidden: int = 64
    gate_low: float = 0.0
    gate_high: float = 2.0

    def __post_init__(self) -> None:
        self.check_types()
        if not 1 <= self.hidden <= 4096:
            raise ConfigError(f"veil hidden width must be in 1..4096, got {self.hidden}")
        if not (np.isfinite(self.gate_low) and np.isfinite(self.gate_high)):
            raise ConfigError("veil gate logits must be finite")
        if not self.gate_high > self.gate_low:
            raise ConfigError(
                f"need gate_high > gate_low, got {self.gate_high} and {self.gate_low}"
            )


class FeatureMLP(nn.Module):
    """Features (B, F), normalised by the fitted ``feature_mean`` / ``feature_std`` buffers ->
    a two-hidden-layer SiLU MLP -> (B, outputs); the last layer starts with zero weights and a
    constant ``bias``, so every frame starts at the same output."""

    def __init__(self, num_features: int, hidden: int, outputs: int, bias: float = 0.0) -> None:
        super().__init__()
        self.register_buffer("feature_mean", torch.zeros(num_features))
        self.register_buffer("feature_std", torch.ones(num_features))
        self.mlp = nn.Sequential(
            nn.Linear(num_features, hidden),
            nn.SiLU(),
            nn.Linear(hidden, hidden),
            nn.SiLU(),
            nn.Linear(hidden, outputs),
        )
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.constant_(self.mlp[-1].bias, bias)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.mlp((features - self.feature_mean) / self.feature_std)

    @torch.no_grad()
    def fit_normalisation(self, features: torch.Tensor) -> None:
        """Set the normalisation to the mean and std (floored at 1e-6) of (N, F) features."""
        self.feature_mean.copy_(features.mean(0))
        self.feature_std.copy_(features.std(0).clamp_min(1e-6))


class VeilNet(FeatureMLP):
    """Normalised frame statistics -> (B, 13): dA (9), b (3), gate logit (1); starts at zero
    (identity map, gate logit 0)."""

    def __init__(self, hidden: int = 64) -> None:
        super().__init__(NUM_FEATURES, hidden, NUM_OUTPUTS)


def apply_affine(pixels: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
    """Pixels (B, N, 3) in [0, 1] through each row's map ``A = I + dA``, ``b`` -> (B, N, 3)."""
    a = torch.eye(3, dtype=pixels.dtype) + params[:, :9].reshape(-1, 3, 3)
    b = params[:, 9:12].reshape(-1, 1, 3)
    return (pixels @ a.transpose(1, 2) + b).clamp(0, 1)


def blend(pixels: torch.Tensor, params: torch.Tensor, gate: torch.Tensor) -> torch.Tensor:
    """Pixels (B, N, 3) moved a share ``gate`` (B, 1, 1) of the way to :func:`apply_affine`'s."""
    return pixels + gate * (apply_affine(pixels, params) - pixels)


class VeilCorrector(LearnedHead):
    """The gated veil correction of a fitted :class:`VeilNet` (see the module docstring).

    Args:
        net: the fitted network (its feature normalisation included).
        config: its :class:`VeilConfig` (the gate).
        record: how it was fitted (saved with it).
    """

    FILES = VEIL_FILES
    config_type = VeilConfig
    net_type = VeilNet

    def gates(self, params: torch.Tensor) -> torch.Tensor:
        """(B,) share of the correction applied, in [0, 1], from the MLP's outputs (B, 13)."""
        c = self.config
        return ((params[:, 12] - c.gate_low) / (c.gate_high - c.gate_low)).clamp(0, 1)

    @torch.no_grad()
    def __call__(
        self, frames: np.ndarray, features: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Correct (B, H, W, 3) uint8 frames.

        Args:
            features: their :func:`frame_features`, when the caller has them already.

        Returns:
            (frames (B, H, W, 3) uint8, gates (B,)): rows whose gate is 0 are the input's rows
            (not copies); the input is never written to.
        """
        if features is None:
            features = frame_features(frames)
        elif features.shape != (len(frames), NUM_FEATURES):
            raise FrameError(
                f"veil correction needs ({len(frames)}, {NUM_FEATURES}) features, got "
                f"{features.shape}"
            )
        params = self.net(torch.from_numpy(features))
        gates = self.gates(params)
        out = frames
        for i in torch.nonzero(gates > 0).flatten().tolist():
            if out is frames:
                out = frames.copy()
            y = torch.from_numpy(frames[i].reshape(1, -1, 3).astype(np.float32) / 255.0)
            z = blend(y, params[i : i + 1], gates[i].view(1, 1, 1))
            out[i] = (
                (z * 255.0 + 0.5).clamp(0, 255).to(torch.uint8).numpy().reshape(frames[i].shape)
            )
        return out, gates.double().numpy()
