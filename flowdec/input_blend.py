"""Input blend: give back, band by band, what the codec took from a frame the flow did not need
to change.

FlowDec's output passes through the VAE codec, which loses detail (32.8 dB on clean 128x128
frames) and, under a mild corruption such as JPEG, more than the corruption did: on 128 unseen
pairs the restoration scored 29.10 dB under JPEG against its input's 28.95 and tuned NLM's
29.48, while the mean of restoration and input scored 29.63 and the best per-frame mix 30.0.
Under noise the input's coarse band is worth keeping (+0.4 dB), under snow nothing of it is.

So, after decoding and the return to the agent's size, the output becomes

    out = restored + w_low * low(d) + w_mid * mid(d) + w_high * high(d) + w_smooth * high(s)
          + w_raw * (raw - source) + w_veil * (canonical - source) + w_deblock * (j - source)

with ``d = source - restored`` (``source``: the frame as it was encoded, after canonicalisation
and the veil correction; ``canonical``: the frame after canonicalisation only; ``raw``: the frame
as the agent gave it), ``s = bilateral(source) - source`` (an edge-keeping smoothing that takes
JPEG's block edges and ringing down), ``j`` the source re-compressed as JPEG at
``deblock_quality`` on a grid shifted by every ``deblock_stride`` pixels and averaged back
(re-application of JPEG, Nosratinia 2001: each shift's quantisation error lands elsewhere, the
average keeps what they share; computed only for frames whose block grid is plain,
:func:`block_grid_features` above ``deblock_gate``, and zero for the others), and three Gaussian
bands split at ``band_sigma`` and ``band_sigma`` + ``coarse_sigma`` (working-size pixels; the
split is computed at the working size, the finest band keeps everything above it at the agent's
size). The ``raw`` term takes back a share of the canonicalisation and the veil correction,
which a JPEG frame does not need (it stretched them 0.2 dB below their input on 128 unseen
pairs); the ``veil`` term the veil correction alone, keeping the contrast stretch. ``regressors``
names the terms computed (blends fitted before ``veil`` and ``deblock`` existed computed the
first five) and ``terms`` those that may have a weight (the others' are 0). The weights lie in
[0, 1] and are predicted per frame by a small MLP (:class:`BlendNet`) from the veil's 72 frame
statistics of the canonicalised frame (:func:`flowdec.veil.frame_features`), the log energy of
each regressor, the frame's size, the contrast gain and the veil gate, and, with
``block_features``, four statistics of the agent's frame's JPEG block grid
(:func:`block_grid_features`; the veil's statistics are read at 64x64, where the grid is gone).
All weights 0 is the restoration itself; ``w_low``, ``w_mid``, ``w_high`` 1 is the encoded
frame; ``w_raw`` 1 as well is the agent's frame. A held-out blend without ``raw`` cannot learn
to undo the contrast stretch, which held-out training never shows it a reason to keep.

Fitting (:mod:`flowdec.training.fit_blend`, ``flowdec fit-blend``) uses the model folder's own
training protocol (held-out or family-aware corruptions, never the evaluation code) and that
folder's own restorations, minimising the mean over frames of the log squared error to the
clean frame (so that every frame's PSNR counts alike).

A folder holds ``blend.json`` (format, :class:`BlendConfig`, how it was fitted) and
``blend.safetensors`` (the MLP and its feature normalisation).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from flowdec.checkpoint import HeadFiles, LearnedHead
from flowdec.config import ConfigBase, added_later
from flowdec.errors import ConfigError, FrameError
from flowdec.veil import NUM_FEATURES as NUM_FRAME_FEATURES
from flowdec.veil import FeatureMLP

#: every regressor a blend can compute, in the order of its weights
BLEND_TERMS: tuple[str, ...] = ("low", "mid", "high", "smooth", "raw", "veil", "deblock")
#: the regressors of blends fitted before ``veil`` and ``deblock`` existed
FIRST_TERMS: tuple[str, ...] = BLEND_TERMS[:5]
#: MLP inputs besides one log energy per regressor: frame statistics, log(frame side / working
#: side), log contrast gain, veil gate (then :data:`NUM_BLOCK_FEATURES` more with
#: ``block_features``)
NUM_FIXED_FEATURES = NUM_FRAME_FEATURES + 3
_LATER_CHOICES = ((), ("veil",), ("deblock",), ("veil", "deblock"))
#: :func:`block_grid_features` per frame
NUM_BLOCK_FEATURES = 4
#: folder of the input blend inside a FlowDec model folder
BLEND_SUBDIR = "blend"
CONFIG_NAME = "blend.json"
WEIGHTS_NAME = "blend.safetensors"
BLEND_FILES = HeadFiles(CONFIG_NAME, WEIGHTS_NAME, "flowdec-input-blend", 1, "input blend")


@dataclass(frozen=True)
class BlendConfig(ConfigBase):
    """The input blend's settings (a :class:`flowdec.config.ConfigBase`).

    Attributes:
        hidden: width of the MLP's two hidden layers.
        band_side: the side at which the bands are split (the model's working size).
        band_sigma: Gaussian sigma (``band_side`` pixels) between the high and the mid band.
        coarse_sigma: sigma of the second blur, between the mid and the low band.
        bilateral_diameter / bilateral_sigma_color / bilateral_sigma_space: the smoothing of
            the ``smooth`` term (:func:`cv2.bilateralFilter` at the agent's size, 0-255 levels).
        block_features: the MLP also reads :func:`block_grid_features` of the agent's frame
            (blends fitted before it existed did not).
        regressors: the regressors computed and read (their log energies are features):
            :data:`FIRST_TERMS`, then any of the later ones, in the order of :data:`BLEND_TERMS`.
        terms: the regressors the blend may use, a subset of ``regressors``; the others'
            weights are 0.
        deblock_quality / deblock_stride: the ``deblock`` term's JPEG quality and the step
            between its grid shifts (``(8 / stride)^2`` encodings per frame).
        deblock_gate: the ``deblock`` term is computed where the mean of a frame's two luma
            :func:`block_grid_features` exceeds this (0 elsewhere).
    """

    hidden: int = 64
    band_side: int = 128
    band_sigma: float = 1.0
    coarse_sigma: float = 4.0
    bilateral_diameter: int = 5
    bilateral_sigma_color: float = 25.0
    bilateral_sigma_space: float = 3.0
    block_features: bool = added_later(False)
    regressors: tuple[str, ...] = added_later(FIRST_TERMS)
    terms: tuple[str, ...] = added_later(FIRST_TERMS)
    deblock_quality: int = added_later(20)
    deblock_stride: int = added_later(2)
    deblock_gate: float = added_later(0.25)

    def __post_init__(self) -> None:
        self.check_types()
        later = self.regressors[len(FIRST_TERMS) :]
        if self.regressors[: len(FIRST_TERMS)] != FIRST_TERMS or later not in _LATER_CHOICES:
            raise ConfigError(
                f"blend regressors must be {FIRST_TERMS} and then any of "
                f"{BLEND_TERMS[len(FIRST_TERMS) :]} in that order, got {self.regressors}"
            )
        outside = [t for t in self.terms if t not in self.regressors]
        if outside or not self.terms or len(set(self.terms)) != len(self.terms):
            raise ConfigError(
                f"blend terms must be distinct names from the regressors {self.regressors}, got "
                f"{self.terms}"
            )
        if not 1 <= self.deblock_quality <= 100 or self.deblock_stride not in (1, 2, 4, 8):
            raise ConfigError(
                "blend deblock_quality must lie in [1, 100] and deblock_stride be 1, 2, 4 or 8, "
                f"got {self.deblock_quality} and {self.deblock_stride}"
            )
        if not np.isfinite(self.deblock_gate):
            raise ConfigError(f"blend deblock_gate must be finite, got {self.deblock_gate}")
        if not 1 <= self.hidden <= 4096:
            raise ConfigError(f"blend hidden width must lie in [1, 4096], got {self.hidden}")
        if self.band_side < 8:
            raise ConfigError(f"blend band_side must be >= 8, got {self.band_side}")
        sigmas = ("band_sigma", "coarse_sigma", "bilateral_sigma_color", "bilateral_sigma_space")
        for name in sigmas:
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(f"blend {name} must be a finite number > 0, got {value}")
        if not 1 <= self.bilateral_diameter <= 15:
            raise ConfigError(
                f"blend bilateral_diameter must lie in [1, 15], got {self.bilateral_diameter}"
            )

    @property
    def num_regressors(self) -> int:
        """K, the number of regressors and weights."""
        return len(self.regressors)

    @property
    def num_features(self) -> int:
        """The MLP's input width."""
        block = NUM_BLOCK_FEATURES if self.block_features else 0
        return NUM_FIXED_FEATURES + self.num_regressors + block

    @property
    def term_mask(self) -> np.ndarray:
        """(K,) float32: 1 for each regressor in :attr:`terms`."""
        return np.float32([t in self.terms for t in self.regressors])

    @property
    def reads_block_grid(self) -> bool:
        """Whether the blend reads :func:`block_grid_features` (as features or as the
        ``deblock`` gate)."""
        return self.block_features or "deblock" in self.regressors


class BlendNet(FeatureMLP):
    """Normalised features (B, ``num_features``) -> (B, K) weight logits; starts near the
    restoration itself (weights sigmoid(-3) = 0.05)."""

    def __init__(self, hidden: int, num_features: int, num_regressors: int) -> None:
        super().__init__(num_features, hidden, num_regressors, bias=-3.0)


def _check_frames(**frames: np.ndarray) -> None:
    shapes = {}
    for name, x in frames.items():
        if not (
            isinstance(x, np.ndarray) and x.dtype == np.uint8 and x.ndim == 4 and x.shape[-1] == 3
        ):
            got = getattr(x, "shape", None), getattr(x, "dtype", type(x).__name__)
            raise FrameError(f"input blend needs (B, H, W, 3) uint8 {name} frames, got {got}")
        shapes[name] = x.shape
    if len(set(shapes.values())) > 1:
        listed = ", ".join(f"{name} {shape}" for name, shape in shapes.items())
        raise FrameError(f"input blend: the frames differ in shape: {listed}")


def _split(x: np.ndarray, side: int, sigmas: tuple[float, ...]) -> list[np.ndarray]:
    """(H, W, 3) float32 -> [x - L1, L1 - L2, ..., L_last] with ``L_k`` the k-th successive
    Gaussian blur, taken at ``side`` x ``side`` and brought back to (H, W) bilinearly."""
    h, w = x.shape[:2]
    resized = (h, w) != (side, side)
    small = cv2.resize(x, (side, side), interpolation=cv2.INTER_AREA) if resized else x
    lows = []
    for s in sigmas:
        small = cv2.GaussianBlur(small, (0, 0), s)
        lows.append(small)

    def up(a: np.ndarray) -> np.ndarray:
        return cv2.resize(a, (w, h), interpolation=cv2.INTER_LINEAR) if resized else a

    ups = [up(a) for a in lows]
    return [x - ups[0], *(ups[k] - ups[k + 1] for k in range(len(ups) - 1)), ups[-1]]


def reapplied_jpeg(frame: np.ndarray, quality: int, stride: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (H, W, 3) float32 RGB: the mean of ``frame`` JPEG-compressed at
    ``quality`` on its 8-pixel grid shifted by every ``stride`` pixels in each direction
    (OpenCV's encoder, which reads BGR, so that its luma is the frame's; reflected borders)."""
    h, w = frame.shape[:2]
    bgr = cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)
    padded = cv2.copyMakeBorder(bgr, 8, 8, 8, 8, cv2.BORDER_REFLECT_101)
    total = np.zeros((h, w, 3), dtype=np.float32)
    shifts = [(dy, dx) for dy in range(0, 8, stride) for dx in range(0, 8, stride)]
    for dy, dx in shifts:
        window = np.ascontiguousarray(padded[8 - dy : 16 + h - dy, 8 - dx : 16 + w - dx])
        ok, buf = cv2.imencode(".jpg", window, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise FrameError("OpenCV could not JPEG-encode a frame for the deblock term")
        total += cv2.imdecode(buf, cv2.IMREAD_COLOR)[dy : dy + h, dx : dx + w]
    return cv2.cvtColor(total / len(shifts), cv2.COLOR_BGR2RGB)


def blend_regressors(
    source: np.ndarray,
    restored: np.ndarray,
    config: BlendConfig,
    raw: np.ndarray | None = None,
    canonical: np.ndarray | None = None,
    grid: np.ndarray | None = None,
) -> np.ndarray:
    """(B, H, W, 3) uint8 encoded (``source``), ``restored``, agent's (``raw``, default
    ``source``) and canonicalised (``canonical``: before the veil correction, default
    ``source``) frames -> (B, K, H, W, 3) float32 regressors (0-255 units), in the order of
    ``config.regressors``. ``grid``: the (B, 4) :func:`block_grid_features` of ``raw``, when
    already computed."""
    raw = source if raw is None else raw
    canonical = source if canonical is None else canonical
    _check_frames(source=source, restored=restored, raw=raw, canonical=canonical)
    c = config
    names = c.regressors
    deblock = np.zeros(len(source), dtype=bool)
    if "deblock" in names:
        grid = block_grid_features(raw) if grid is None else grid
        deblock = grid[:, :2].mean(axis=1) > c.deblock_gate
    out = np.zeros((len(source), len(names), *source.shape[1:]), dtype=np.float32)
    for i, (x, y) in enumerate(zip(source, restored, strict=True)):
        xf = x.astype(np.float32)
        out[i, :3] = _split(xf - y, c.band_side, (c.band_sigma, c.coarse_sigma))
        smooth = cv2.bilateralFilter(
            x, c.bilateral_diameter, c.bilateral_sigma_color, c.bilateral_sigma_space
        ).astype(np.float32)
        out[i, 3] = _split(smooth - xf, c.band_side, (c.band_sigma,))[0]
        out[i, 4] = raw[i].astype(np.float32) - xf
        if "veil" in names:
            out[i, names.index("veil")] = canonical[i].astype(np.float32) - xf
        if deblock[i]:
            reapplied = reapplied_jpeg(x, c.deblock_quality, c.deblock_stride)
            out[i, names.index("deblock")] = reapplied - xf
    return out


def _grid_contrast(channel: np.ndarray, period: int, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """(B, H, W) float32 -> per frame (mean |step| across the ``period`` grid's lines, mean
    |step| elsewhere) along ``axis`` (1: rows, 2: columns)."""
    step = np.abs(np.diff(channel, axis=axis))
    on_grid = (np.arange(step.shape[axis]) + 1) % period == 0
    if not on_grid.any():  # a frame too small to hold a grid line
        zero = np.zeros(len(channel), dtype=np.float32)
        return zero, step.mean(axis=(1, 2))
    return (
        np.compress(on_grid, step, axis=axis).mean(axis=(1, 2)),
        np.compress(~on_grid, step, axis=axis).mean(axis=(1, 2)),
    )


def block_grid_features(frames: np.ndarray) -> np.ndarray:
    """(B, H, W, 3) uint8 agent's frames -> (B, :data:`NUM_BLOCK_FEATURES`) float32: how much
    larger the steps are across a JPEG block grid than inside its blocks (log ratio), for luma
    on the 8-pixel grid and chroma on the 16-pixel one (4:2:0), across columns and rows.

    A JPEG frame at low quality has clear ratios above 0; a camera frame, noise and weather
    have none. Read at the agent's size, where an encoder left its grid.
    """
    if not (frames.ndim == 4 and frames.shape[-1] == 3 and frames.dtype == np.uint8):
        raise FrameError(f"block grid features need (B, H, W, 3) uint8 frames, got {frames.shape}")
    x = frames.astype(np.float32)
    luma = x @ np.float32([0.299, 0.587, 0.114])
    chroma = np.abs(x[..., 2] - luma) + np.abs(x[..., 0] - luma)
    out = []
    for channel, period in ((luma, 8), (chroma, 16)):
        for axis in (2, 1):
            edge, rest = _grid_contrast(channel, period, axis)
            out.append(np.log((edge + 0.1) / (rest + 0.1)))
    return np.stack(out, axis=1).astype(np.float32)


def blend_features(
    frame_stats: np.ndarray,
    regressors: np.ndarray,
    config: BlendConfig,
    gains: np.ndarray | None = None,
    gates: np.ndarray | None = None,
    raw: np.ndarray | None = None,
    grid: np.ndarray | None = None,
) -> np.ndarray:
    """(B, 72) frame statistics, (B, K, H, W, 3) regressors, (B,) contrast gains (default 1)
    and veil gates (default 0), and with ``config.block_features`` the (B, H, W, 3) uint8
    agent's frames (or their (B, 4) :func:`block_grid_features`, ``grid``) -> (B,
    ``config.num_features``)."""
    n = len(frame_stats)
    if regressors.shape[:2] != (n, config.num_regressors):
        raise FrameError(
            f"blend features need ({n}, {config.num_regressors}, H, W, 3) regressors, got "
            f"{regressors.shape}"
        )
    gains = np.ones(n) if gains is None else np.asarray(gains, dtype=np.float64)
    gates = np.zeros(n) if gates is None else np.asarray(gates, dtype=np.float64)
    flat = regressors.reshape(n, config.num_regressors, -1)
    energy = np.log1p(np.einsum("bki,bki->bk", flat, flat).astype(np.float64) / flat.shape[2])
    side = np.full((n, 1), np.log(min(regressors.shape[2:4]) / config.band_side))
    extra = np.stack([np.log(np.maximum(gains, 1e-6)), gates], axis=1)
    parts = [frame_stats, energy, side, extra]
    if config.block_features:
        if grid is None:
            if raw is None or raw.shape[:3] != regressors.shape[:1] + regressors.shape[2:4]:
                got = None if raw is None else raw.shape
                raise FrameError(
                    f"block features need the agent's frames beside the regressors, got {got}"
                )
            grid = block_grid_features(raw)
        parts.append(grid)
    return np.concatenate(parts, axis=1).astype(np.float32)


def combine(restored: np.ndarray, regressors: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(B, H, W, 3) uint8 + sum_k weights (B, K) * regressors (B, K, H, W, 3) -> uint8."""
    out = restored.astype(np.float32) + np.einsum("bk,bkhwc->bhwc", weights, regressors)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


class InputBlend(LearnedHead):
    """A fitted :class:`BlendNet` and its :class:`BlendConfig` (see the module docstring).

    Args:
        net: the fitted network (its feature normalisation included).
        config: its settings.
        record: how it was fitted (saved with it).
    """

    FILES = BLEND_FILES
    config_type = BlendConfig
    net_type = BlendNet

    @classmethod
    def build_net(cls, config: BlendConfig) -> BlendNet:
        return BlendNet(config.hidden, config.num_features, config.num_regressors)

    @torch.no_grad()
    def weights(self, features: np.ndarray) -> np.ndarray:
        """(B, ``config.num_features``) -> (B, K) weights in [0, 1] (0 for terms the config
        leaves out)."""
        w = torch.sigmoid(self.net(torch.from_numpy(features))).double().numpy()
        return w * self.config.term_mask

    def __call__(
        self,
        source: np.ndarray,
        restored: np.ndarray,
        frame_stats: np.ndarray,
        raw: np.ndarray | None = None,
        gains: np.ndarray | None = None,
        gates: np.ndarray | None = None,
        canonical: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Blend (B, H, W, 3) uint8 encoded (``source``), agent's (``raw``) and canonicalised
        (``canonical``) frames into their ``restored`` versions.

        Args:
            frame_stats: (B, 72) :func:`flowdec.veil.frame_features` of the canonicalised
                frames (before the veil correction), as in fitting.
            gains, gates: (B,) contrast gains and veil gates of :meth:`FlowDec.prepare`.

        Returns:
            (frames (B, H, W, 3) uint8, weights (B, K) in the order of ``config.regressors``).
        """
        if frame_stats.shape != (len(source), NUM_FRAME_FEATURES):
            raise FrameError(
                f"input blend needs ({len(source)}, {NUM_FRAME_FEATURES}) frame statistics, got "
                f"{frame_stats.shape}"
            )
        raw = source if raw is None else raw
        c = self.config
        grid = None
        if c.reads_block_grid:
            _check_frames(raw=raw, source=source)
            grid = block_grid_features(raw)  # read once, by the features and the deblock gate
        regs = blend_regressors(source, restored, c, raw, canonical, grid)
        feats = blend_features(frame_stats, regs, c, gains, gates, raw, grid)
        w = self.weights(feats)
        return combine(restored, regs, w.astype(np.float32)), w
