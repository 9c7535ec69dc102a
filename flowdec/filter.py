"""FlowDec: the temporal conditional flow decorruptor (paper section 3.3, algorithm 2).

The only module that knows the codec, the solver, the velocity network and the action centroids
together. Per frame (and per stream, in :meth:`FlowDec.decorrupt_batch`):

1. encode the corrupted frame, ``z_cor = E(x_cor)``;
2. start point ``z0' = t_theta z0 + (1 - t_theta) z_cor`` (eq. 14), z0 the frame's start noise
   (below); Euler over the whole of [0, 1] with ``steps`` steps;
3. ``z_dec`` from condition c1 = [z_cor, 0, id 0]. First frame of an episode: output it;
4. otherwise ``w = distance_a(z_prev_dec - z_dec)`` (eq. 12). ``w <= w_theta``: output z_dec;
5. else ``z~`` from condition c3 = [z_cor, z_prev_cor - z_prev_dec, a] (eq. 10's c3 at inference:
   the previous corrupted latent minus the previous decorrupted output), from the same start
   point, and ``w~ = distance_a(z_prev_dec - z~)``. If ``w~ < w`` output the eq. 13 fusion
   ``(w~/(w~+w)) z_dec + (w/(w~+w)) z~`` (weights sum to 1, the closer candidate weighs more),
   else z_dec;
6. decode. The episode state keeps ``z_prev_cor`` and ``z_prev_dec`` = the latent that was output
   (after fusion), cleared by :meth:`FlowDec.reset`.

Frames of any size are accepted: one that is not the codec's ``frame_size`` is restored at that
working size and brought back by guided upsampling (:mod:`flowdec.resolution`), so the centroids,
trained at the working size, apply at every agent's resolution. An action without centroid data
(e.g. STOP, rarely seen in training pairs) or latents of another shape than the centroids' (a
codec without a ``frame_size``) cannot be checked: the frame gets z_dec, its stats name the
reason (``FrameStats.skip``), :attr:`FlowDec.skips` counts it and the first skip of each kind
warns. Each call records a :class:`FrameStats`.

**Start noise (the reproducibility rule).** The noise z0 of a frame is drawn from a generator of
its own, seeded by :func:`frame_noise_seed` from two counters: the FlowDec's episode seed (the
config's ``seed``, or the last ``reset(seed=...)``) and the frame's index in its stream's episode
(0 for the first frame); a stream given a seed of its own (``reset_streams(ids, seeds)``) uses
that instead of the episode seed. It does not depend on the batch the frame comes in, its row, or
on any earlier call, so ``decorrupt_batch``'s row i equals ``decorrupt`` of the same frame
at the same episode index (within float kernels' batch-size differences), ``reset()`` without a
seed replays an episode's draws, and a call that fails leaves no trace (the stream's state and
index are only updated once a frame succeeds). c1 and c3 of one frame share its noise.

**Limits.** ``steps`` is at most :data:`MAX_STEPS`; frames are at most
:data:`flowdec.decorruptor.MAX_FRAME_PIXELS` pixels (a :class:`~flowdec.errors.FrameError`
otherwise: resize first). State is bounded: :attr:`FlowDec.history` keeps the last
``history_size`` stats and is cleared by ``reset()``; at most ``max_streams`` streams keep a state
(the least recently used is dropped and counted in :attr:`FlowDec.evicted_streams`), and
:meth:`FlowDec.end_stream` forgets one. Non-finite latents (a broken model) raise
:class:`~flowdec.errors.DecorruptorError` instead of reaching the agent.
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
import warnings
from collections import Counter, OrderedDict, deque
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from flowdec.actions import AtomicAction, embedding_id
from flowdec.centroids import ActionCentroids
from flowdec.config import ConfigBase, added_later, runtime
from flowdec.decorruptor import (
    DECORRUPTORS,
    MAX_SEED,
    SINGLE_STREAM,
    MultiStreamDecorruptor,
    check_action,
    check_frame,
    check_frame_size,
)
from flowdec.errors import (
    CheckpointError,
    ConfigError,
    DecorruptorError,
    FlowDecError,
    FrameError,
)
from flowdec.solver import EulerSolver, start_point

if TYPE_CHECKING:
    from flowdec.input_blend import InputBlend
    from flowdec.veil import VeilCorrector

_PRETRAINED = Path(__file__).resolve().parent / "pretrained"
#: the shipped weights by training protocol (:mod:`flowdec.training.protocols`); each folder's
#: README.md is its model card. ``FlowDec.from_pretrained("held-out")`` loads one by name.
PRETRAINED_MODELS = {
    "family-aware": _PRETRAINED / "flowdec-miniworld-128-family",
    "held-out": _PRETRAINED / "flowdec-miniworld-128",
}
#: the shipped default model folder: the family-aware weights (what a robot owner deploys)
DEFAULT_MODEL_DIR = PRETRAINED_MODELS["family-aware"]
MODEL_FORMAT = "flowdec"
CONFIG_FILE = "flowdec_config.json"
VELOCITY_FILE = "velocity.safetensors"
CODEC_SUBDIR = "codec"

#: why eq. 12 / c3 could not run on a frame that has a previous one
SKIP_REASONS = {
    "no_centroid": "the action has no centroid data",
    "shape_mismatch": "the latents' shape is not the centroids'",
}

#: the smallest frame side accepted (frames of other sizes are restored at the working size)
MIN_FRAME_SIDE = 16

_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
#: Most Euler steps a FlowDecConfig accepts (the paper uses 20; 1,000 already takes minutes).
MAX_STEPS = 1000
#: Keys of ``flowdec_config.json``; the last one is optional.
_META_REQUIRED = ("format", "format_version", "flowdec", "velocity", "codec_dir", "velocity_file")
_META_KEYS = (*_META_REQUIRED, "has_centroids", "extra")

#: (z_t, t, z_cur, diff, action_ids) -> velocity; a VelocityNet or any stand-in with that call.
VelocityModel = Callable[..., torch.Tensor]


@dataclass(frozen=True)
class FlowDecConfig(ConfigBase):
    """Inference settings (paper defaults); a :class:`flowdec.config.ConfigBase`.

    Attributes:
        t_theta: eq. 14's noise share of the start point, in [0, 1].
        steps: Euler steps over [0, 1] (20 default; 5 and 10 are the faster settings), at most
            :data:`MAX_STEPS`.
        w_theta: eq. 12 distance at or below which the c1 output is kept. 0.25 is the paper's
            value for its latent space; ``flowdec calibrate`` sets a model's own threshold from
            clean held-out pairs (eq. 12 is about 1 on a clean pair, so 0.25 runs c3 always).
            A saved model must state it (no default is assumed when loading).
        seed: episode seed of the start noise (see the module docstring), 0 <= seed < 2**63.
        temporal_filter: False runs c1 only (no centroid check, no c3): "flowdec-c1".
        device: "cpu", "cuda", "cuda:1", ... (runtime: not saved with a model).
        dtype: "float32" (default), "bfloat16" or "float16" (for GPUs) (runtime).
        history_size: how many :class:`FrameStats` records :attr:`FlowDec.history` keeps; it is
            cleared by ``reset()`` (runtime). 512 covers the embedded world's 500-step episodes.
        max_streams: most streams that keep an episode state at once; the least recently used
            one is dropped beyond that (runtime).
        frozen_graphs: on the CPU in float32, run the codec and a :class:`VelocityNet` as
            frozen TorchScript graphs (:mod:`flowdec.frozen`, same outputs to ~1e-5). Off by
            default: on the 2-core machine a whole frame took 0.85-1.0x the eager time and the
            codec alone was slower (``benchmarks/latency.py``); other devices always run eager
            (runtime).
        upsample: how a frame of another size than the codec's ``frame_size`` comes back from
            the working resolution (:mod:`flowdec.resolution`): ``"guided"`` or ``"bicubic"``
            (runtime).
        backend: ``"torch"`` (default) or ``"onnxruntime"`` (:mod:`flowdec.backends`: the same
            weights exported to ONNX per frame size, checked against eager, cached; CPU
            float32; needs ``pip install 'flowdec-vln[onnx]'``) (runtime).
        glue_threads: with ``backend="onnxruntime"``, the torch threads of the work between the
            ONNX Runtime calls of a frame (checks, scaling, Euler updates, eq. 12); the sessions
            keep torch's own count. 1 (default) keeps torch's idle OpenMP workers from spinning
            on the cores the sessions need: on the 2-core machine a full frame took 0.92-0.94x
            the time it takes with torch left at 2 threads (128x128 to 480x640,
            ``docs/benchmark/issue21/``); 0 leaves torch's count alone (runtime).
        decoder: ``"full"`` (default, the codec's decoder) or ``"light"`` (the distilled
            :class:`~flowdec.light_decoder.LightDecoder` saved in the codec folder) (runtime).
        canonicalise: ``"none"`` or ``"contrast"``: a frame whose contrast was squeezed is
            stretched back before it is encoded (:mod:`flowdec.canonical`; its gain per frame is
            in :attr:`FrameStats.contrast_gain`). A model setting, saved with it (``train-flow
            --canonicalise`` trains on such frames); folders saved before it existed read "none".
        veil_correction: after canonicalisation, take a global veil (haze, snow's whitening,
            exposure) off each frame with the model folder's fitted, gated colour map
            (:mod:`flowdec.veil`, ``flowdec fit-veil``; its gate per frame is in
            :attr:`FrameStats.veil_gate`). A model setting, saved with it; folders saved before
            it existed read False.
        input_blend: after decoding and the return to the agent's size, give back per frame a
            learned share of each band of the encoded frame that the restoration changed
            (:mod:`flowdec.input_blend`, ``flowdec fit-blend``; the weights per frame are in
            :attr:`FrameStats.blend_weights`). A model setting, saved with it; folders saved
            before it existed read False.
        noise_scale: scale of the start noise z0 in eq. 14 (a sampling temperature) in [0, 1]:
            1 draws z0 from the standard normal as the paper does; 0 starts every frame from
            the noise's mean, so the output no longer depends on the draw (one deterministic
            sample, the setting with the least spread across draws). A model setting, saved
            with it; folders saved before it existed read 1.
    """

    t_theta: float = 0.95
    steps: int = 20
    w_theta: float = 0.25
    seed: int = 0
    temporal_filter: bool = True
    device: str = runtime("cpu")
    dtype: str = runtime("float32")
    history_size: int = runtime(512)
    max_streams: int = runtime(64)
    frozen_graphs: bool = runtime(False)
    upsample: str = runtime("guided")
    backend: str = runtime("torch")
    glue_threads: int = runtime(1)
    decoder: str = runtime("full")
    canonicalise: str = added_later("none")
    noise_scale: float = added_later(1.0)
    veil_correction: bool = added_later(False)
    input_blend: bool = added_later(False)

    def __post_init__(self) -> None:
        from flowdec.backends import check_backend
        from flowdec.light_decoder import check_decoder_choice

        self.check_types()
        check_backend(self.backend)
        check_decoder_choice(self.decoder)
        if self.frozen_graphs and (self.backend != "torch" or self.decoder != "full"):
            raise ConfigError(
                "frozen_graphs is a torch-backend option for the full decoder; got backend "
                f"{self.backend!r}, decoder {self.decoder!r}"
            )
        if not 0.0 <= self.t_theta <= 1.0:
            raise ConfigError(f"t_theta must lie in [0, 1], got {self.t_theta}")
        if not 0.0 <= self.noise_scale <= 1.0:
            raise ConfigError(f"noise_scale must lie in [0, 1], got {self.noise_scale}")
        if not 1 <= self.steps <= MAX_STEPS:
            raise ConfigError(f"steps must be an integer in 1..{MAX_STEPS}, got {self.steps!r}")
        if not self.w_theta >= 0:
            raise ConfigError(f"w_theta must be >= 0, got {self.w_theta}")
        if not 0 <= self.seed <= MAX_SEED:
            raise ConfigError(f"seed must lie in 0..2**63-1, got {self.seed}")
        if self.dtype not in _DTYPES:
            raise ConfigError(f"dtype must be one of {sorted(_DTYPES)}, got {self.dtype!r}")
        if self.glue_threads < 0:
            raise ConfigError(f"glue_threads must be >= 0, got {self.glue_threads}")
        if self.history_size < 0:
            raise ConfigError(f"history_size must be >= 0, got {self.history_size}")
        if self.max_streams < 1:
            raise ConfigError(f"max_streams must be >= 1, got {self.max_streams}")
        from flowdec.resolution import UPSAMPLE_MODES

        if self.upsample not in UPSAMPLE_MODES:
            raise ConfigError(f"upsample must be one of {UPSAMPLE_MODES}, got {self.upsample!r}")
        from flowdec.canonical import CANONICALISE_MODES

        if self.canonicalise not in CANONICALISE_MODES:
            raise ConfigError(
                f"canonicalise must be one of {CANONICALISE_MODES}, got {self.canonicalise!r}"
            )
        try:
            torch.device(self.device)
        except (RuntimeError, TypeError) as err:
            raise ConfigError(f"bad device {self.device!r}: {err}") from None

    @property
    def torch_dtype(self) -> torch.dtype:
        return _DTYPES[self.dtype]


@dataclass(frozen=True)
class StageTimes:
    """Milliseconds per stage of one call (a batched call's times are for the whole batch)."""

    encode: float = 0.0
    c1: float = 0.0
    filter: float = 0.0
    c3: float = 0.0
    decode: float = 0.0

    @property
    def total(self) -> float:
        return self.encode + self.c1 + self.filter + self.c3 + self.decode


@dataclass(frozen=True)
class FrameStats:
    """What FlowDec did with one frame of one stream.

    Attributes:
        stream: stream id (``"__single__"`` for :meth:`FlowDec.decorrupt`).
        index: frame index within the stream's episode (0 = first frame).
        action: name of the atomic action that led to the frame, or None.
        first_frame: no previous frame: the c1 output was used as is.
        w: eq. 12 distance of the c1 output, None when not computed.
        w_tilde: eq. 12 distance of the c3 output, None when c3 did not run.
        c3_ran: whether the c3 pass ran.
        fused: whether the eq. 13 fusion was output.
        weight_c1, weight_c3: the fusion weights (sum to 1), None when not fused.
        evaluations: velocity-network evaluations used for this frame.
        batch_size: streams processed together in the call.
        ms: stage timings of the call.
        note: why a check was skipped ("" when nothing was).
        skip: the kind of skip, a key of :data:`SKIP_REASONS` ("" when nothing was skipped).
        contrast_gain: the canonicalisation stretch applied before encoding (1.0 = none).
        veil_gate: the share of the veil correction applied before encoding (0.0 = none).
        blend_weights: the input blend's weights, in the order of its config's
            ``regressors`` (:mod:`flowdec.input_blend`); None when it is off.
    """

    stream: Hashable
    index: int
    action: str | None
    first_frame: bool
    w: float | None
    w_tilde: float | None
    c3_ran: bool
    fused: bool
    weight_c1: float | None
    weight_c3: float | None
    evaluations: int
    batch_size: int
    ms: StageTimes
    note: str = ""
    skip: str = ""
    contrast_gain: float = 1.0
    veil_gate: float = 0.0
    blend_weights: tuple[float, ...] | None = None


@dataclass(frozen=True)
class StreamState:
    """Episode state of one stream: previous corrupted and output latents (C, h, w)."""

    z_prev_cor: torch.Tensor
    z_prev_dec: torch.Tensor
    index: int


@dataclass(frozen=True)
class LatentResult:
    """Latent-space result of one batched step (latents (B, C, h, w))."""

    z_out: torch.Tensor
    z_c1: torch.Tensor
    stats: tuple[FrameStats, ...]


@dataclass(frozen=True)
class BatchResult:
    """Result of :meth:`FlowDec.restore_batch`: frames (B, H, W, 3) uint8 at the input's size,
    latents (B, C, h, w) at the working size, stats."""

    frames: np.ndarray
    latents: torch.Tensor
    stats: tuple[FrameStats, ...]


def generate_latents(
    velocity_model: VelocityModel,
    z_cor: torch.Tensor,
    diff: torch.Tensor | None,
    action_ids: torch.Tensor,
    noise: torch.Tensor,
    t_theta: float = 0.95,
    steps: int = 20,
) -> torch.Tensor:
    """Decorrupt latents ``z_cor`` (B, C, h, w) under one condition: eq. 14 start, Euler [0, 1].

    ``diff`` None is condition c1 (zeros); ``action_ids`` (B,) long.
    """
    x0 = start_point(z_cor, noise.to(z_cor.dtype), t_theta)

    def velocity(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return velocity_model(x, t, z_cor, diff, action_ids)

    return EulerSolver(steps=steps).sample(x0, velocity)


def frame_noise_seed(seed: int, index: int) -> int:
    """Seed of the start noise of the frame at ``index`` in an episode with episode seed ``seed``.

    A counter-based derivation (a hash of the two counters), so every frame's draw is independent
    of every other call: see the module docstring.
    """
    digest = hashlib.blake2b(f"flowdec-noise:{int(seed)}:{int(index)}".encode(), digest_size=8)
    return int.from_bytes(digest.digest(), "little") & MAX_SEED


def frame_noise(
    seed: int | Sequence[int], indices: Sequence[int], shape: tuple[int, ...]
) -> torch.Tensor:
    """Standard normal start noise (B, *shape) on the CPU, row b from ``frame_noise_seed(seed,
    indices[b])`` (``seed[b]`` where ``seed`` gives one per row)."""
    seeds = [seed] * len(indices) if isinstance(seed, int) else list(seed)
    if len(seeds) != len(indices):
        raise ConfigError(f"need one seed per row: {len(indices)} rows, {len(seeds)} seeds")
    rows = [
        torch.randn(shape, generator=torch.Generator().manual_seed(frame_noise_seed(sd, i)))
        for sd, i in zip(seeds, indices, strict=True)
    ]
    return torch.stack(rows)


def fuse(
    z_dec: torch.Tensor, z_tilde: torch.Tensor, w: float, w_tilde: float
) -> tuple[torch.Tensor, float, float]:
    """Eq. 13: ``(w~/(w~+w)) z_dec + (w/(w~+w)) z~``, the closer candidate weighing more.

    Args:
        z_dec: the c1 output (C, h, w), at eq. 12 distance ``w`` from the centroid.
        z_tilde: the c3 output (C, h, w), at distance ``w_tilde``.
        w, w_tilde: the two distances, >= 0 and not both 0.

    Returns:
        (fused latent, weight of z_dec, weight of z~); the weights sum to 1.
    """
    total = w + w_tilde
    if not (w >= 0 and w_tilde >= 0 and total > 0):
        raise ConfigError(f"eq. 13 needs distances >= 0, not both 0; got w={w}, w~={w_tilde}")
    weight_dec, weight_tilde = w_tilde / total, w / total
    return weight_dec * z_dec + weight_tilde * z_tilde, weight_dec, weight_tilde


class FlowDec(MultiStreamDecorruptor):
    """The FlowDec decorruptor (see the module docstring for the algorithm).

    Args:
        codec: a :class:`flowdec.codec.LatentCodec` (``encode``/``decode`` in [-1, 1]).
        net: the velocity network (:class:`flowdec.velocity.VelocityNet`, or any callable
            ``(z_t, t, z_cur, diff, action_ids) -> velocity``, e.g. a stub in tests).
        centroids: the action centroids (needed unless ``config.temporal_filter`` is False).
        config: inference settings.

    A :class:`~flowdec.decorruptor.MultiStreamDecorruptor`: :meth:`decorrupt_batch` (or
    :meth:`restore_batch`, with the stats) cleans one frame of each of B streams in one call.
    """

    name = "flowdec"

    def __init__(
        self,
        codec,
        net: VelocityModel,
        centroids: ActionCentroids | None,
        config: FlowDecConfig | None = None,
        veil: VeilCorrector | None = None,
        blend: InputBlend | None = None,
    ) -> None:
        self.config = config or FlowDecConfig()
        if self.config.veil_correction and veil is None:
            raise ConfigError(
                "veil_correction needs a fitted VeilCorrector (a model folder's veil/, "
                "`flowdec fit-veil`), or veil_correction=False"
            )
        if self.config.input_blend and blend is None:
            raise ConfigError(
                "input_blend needs a fitted InputBlend (a model folder's blend/, "
                "`flowdec fit-blend`), or input_blend=False"
            )
        if self.config.temporal_filter and centroids is None:
            raise ConfigError(
                "the temporal filter needs action centroids (or temporal_filter=False)"
            )
        if not self.config.temporal_filter:
            self.name = "flowdec-c1"
        device = torch.device(self.config.device)
        if device.type == "cuda" and not torch.cuda.is_available():
            raise ConfigError(f"device {self.config.device!r} asked for but CUDA is not available")
        self.device = device
        self.dtype = self.config.torch_dtype
        self.codec = codec.to(device=device, dtype=self.dtype).eval()
        if isinstance(net, torch.nn.Module):
            net = net.to(device=device, dtype=self.dtype).eval()
        self.net = net
        self.centroids = centroids
        self._velocity, self._codec = self._inference_calls()
        self.seed = self.config.seed
        self._states: OrderedDict[Hashable, StreamState] = OrderedDict()
        #: how many frames skipped the temporal check, by :data:`SKIP_REASONS` key
        self.skips: Counter[str] = Counter()
        self.history: deque[FrameStats] = deque(maxlen=self.config.history_size)
        self.last_stats: FrameStats | None = None
        self.last_batch_stats: tuple[FrameStats, ...] = ()
        #: streams whose state was dropped because more than ``max_streams`` were open
        self.evicted_streams = 0
        #: files a :meth:`from_pretrained` load read: resolved path -> sha256 ({} otherwise)
        self.checkpoint_files: dict[str, str] = {}
        self._check_shapes()
        from flowdec.resolution import WorkingResolution

        working = getattr(getattr(codec, "config", None), "frame_size", None)
        #: frames of another size are restored at ``resolution.size`` (:mod:`flowdec.resolution`)
        self.resolution = (
            WorkingResolution(size=int(working), mode=self.config.upsample) if working else None
        )
        from flowdec.canonical import make_canonicaliser

        #: stretches squeezed contrast back before encoding (:mod:`flowdec.canonical`), or None
        self.canonicaliser = make_canonicaliser(self.config.canonicalise)
        #: takes a global veil off after that (:mod:`flowdec.veil`), or None
        self.veil = veil if self.config.veil_correction else None
        #: gives back bands of the encoded frame after decoding (:mod:`flowdec.input_blend`)
        self.blend = blend if self.config.input_blend else None

    def __repr__(self) -> str:
        c = self.config
        size = self.resolution.size if self.resolution else "frame"
        return (
            f"FlowDec(name={self.name!r}, steps={c.steps}, t_theta={c.t_theta}, "
            f"w_theta={c.w_theta:.4g}, temporal_filter={c.temporal_filter}, working_size={size}, "
            f"upsample={c.upsample!r}, canonicalise={c.canonicalise!r}, "
            f"noise_scale={c.noise_scale:g}, veil_correction={c.veil_correction}, "
            f"input_blend={c.input_blend}, "
            f"device={c.device!r}, "
            f"dtype={c.dtype!r}, seed={c.seed})"
        )

    def _inference_calls(self) -> tuple[VelocityModel, object]:
        """The velocity call and the object whose ``encode``/``decode`` inference uses."""
        from flowdec.codec import LatentCodec
        from flowdec.frozen import FrozenCodec, FrozenVelocity, freezable
        from flowdec.velocity import VelocityNet

        if self.config.backend != "torch" or self.config.decoder != "full":
            from flowdec.backends import inference_calls
            from flowdec.light_decoder import light_decoder_for

            light = light_decoder_for(self.codec) if self.config.decoder == "light" else None
            return inference_calls(
                self.config.backend, self.net, self.codec, self.device, self.dtype, light
            )
        if not (self.config.frozen_graphs and freezable(self.device, self.dtype)):
            return self.net, self.codec
        velocity = FrozenVelocity(self.net) if isinstance(self.net, VelocityNet) else self.net
        codec = FrozenCodec(self.codec) if isinstance(self.codec, LatentCodec) else self.codec
        return velocity, codec

    def _check_shapes(self) -> None:
        net_cfg = getattr(self.net, "config", None)
        c = getattr(net_cfg, "latent_channels", None)
        if c is not None and c != self.codec.latent_channels:
            raise ConfigError(
                f"velocity net expects {c} latent channels, the codec gives "
                f"{self.codec.latent_channels}"
            )
        if self.centroids is not None and self.centroids.shape is not None:
            if self.centroids.shape[0] != self.codec.latent_channels:
                raise ConfigError(
                    f"centroids have shape {self.centroids.shape}, the codec gives "
                    f"{self.codec.latent_channels} channels"
                )

    @property
    def velocity(self) -> VelocityModel:
        """The velocity call inference uses: the net, or its frozen graphs (``frozen_graphs``)."""
        return self._velocity

    # ---- episode state ----------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        """Start a new episode on every stream and clear :attr:`history`.

        With ``seed``, it becomes the episode seed of the start noise from now on; without,
        the current one is kept, so the next episode replays the same draws (module docstring).
        """
        if seed is not None:
            self.seed = FlowDecConfig(seed=seed).seed  # checked like the config's
        self._states.clear()
        self.forget_stream_seeds()
        self.history.clear()
        self.last_stats = None
        self.last_batch_stats = ()

    def reset_streams(
        self, stream_ids: Sequence[Hashable], seeds: Sequence[int] | None = None
    ) -> None:
        """Start a new episode on the given streams only; with ``seeds``, each stream's own
        episode seed of the start noise (:class:`~flowdec.MultiStreamDecorruptor`)."""
        super().reset_streams(stream_ids, seeds)
        for s in stream_ids:
            self._states.pop(s, None)

    def end_stream(self, stream_id: Hashable) -> bool:
        """Forget a stream for good (a multi-stream server's client left); True if it had state."""
        super().end_stream(stream_id)
        return self._states.pop(stream_id, None) is not None

    @property
    def num_streams(self) -> int:
        """Streams that currently keep an episode state (at most ``config.max_streams``)."""
        return len(self._states)

    def state(self, stream_id: Hashable = SINGLE_STREAM) -> StreamState | None:
        """The episode state of a stream (None before its first frame)."""
        return self._states.get(stream_id)

    # ---- frames -----------------------------------------------------------------------------
    @property
    def frame_multiple(self) -> int:
        """Frame sides must be multiples of this (codec factor times the U-Net's)."""
        net_cfg = getattr(self.net, "config", None)
        net_factor = getattr(net_cfg, "downsample_factor", 1)
        return int(self.codec.downsample_factor * net_factor)

    def _check_frames(self, frames: np.ndarray | Sequence[np.ndarray]) -> np.ndarray:
        if isinstance(frames, np.ndarray) and frames.ndim == 4:
            for i in range(frames.shape[0]):
                check_frame(frames[i], f"frames[{i}]")
            batch = frames
        elif isinstance(frames, (list, tuple)):
            if not frames:
                raise FrameError("frames is empty")
            for i, f in enumerate(frames):
                check_frame(f, f"frames[{i}]")
            shapes = {f.shape for f in frames}
            if len(shapes) > 1:
                raise FrameError(
                    f"all frames of a batch must share one shape, got {sorted(shapes)}"
                )
            batch = np.stack(frames)
        else:
            shape = getattr(frames, "shape", type(frames).__name__)
            raise FrameError(f"frames must be (B, H, W, 3) uint8 or a list of frames, got {shape}")
        if batch.shape[0] == 0:
            raise FrameError("frames is empty")
        m = self.frame_multiple
        h, w = batch.shape[1:3]
        check_frame_size(h, w)
        if self.resolution is not None:
            if min(h, w) < MIN_FRAME_SIDE:
                raise FrameError(
                    f"frame size {h}x{w} is too small: each side must be at least {MIN_FRAME_SIDE}"
                )
        elif h % m or w % m:
            raise FrameError(
                f"frame size {h}x{w} must be a multiple of {m} for this model (codec factor "
                f"{self.codec.downsample_factor}); resize the frames first"
            )
        return batch

    def _sync(self) -> float:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    @torch.no_grad()
    def encode(self, frames: np.ndarray) -> torch.Tensor:
        """uint8 frames (B, H, W, 3) -> latents (B, C, h, w) on the FlowDec's device and dtype."""
        from flowdec.codec import frames_to_tensor

        x = frames_to_tensor(frames).to(device=self.device, dtype=self.dtype)
        return self._codec.encode(x)

    @torch.no_grad()
    def decode(self, z: torch.Tensor) -> np.ndarray:
        """Latents (B, C, h, w) -> uint8 frames (B, H, W, 3)."""
        from flowdec.codec import tensor_to_frames

        return tensor_to_frames(self._codec.decode(z.to(device=self.device, dtype=self.dtype)))

    def draw_noise(
        self,
        indices: Sequence[int],
        shape: tuple[int, ...],
        stream_ids: Sequence[Hashable] | None = None,
    ) -> torch.Tensor:
        """Start noise (B, *shape) of frames at episode ``indices`` (module docstring's rule),
        each from its stream's own seed where :meth:`reset_streams` gave one (else the episode
        seed), drawn on the CPU and scaled by ``config.noise_scale``, on the FlowDec's device
        and dtype."""
        seeds: int | list[int] = self.seed
        if stream_ids is not None:
            seeds = [self.stream_seed(s, self.seed) for s in stream_ids]
        noise = frame_noise(seeds, indices, shape) * self.config.noise_scale
        return noise.to(device=self.device, dtype=self.dtype)

    # ---- the algorithm in latent space ------------------------------------------------------
    @torch.no_grad()
    def step_latents(
        self,
        z_cor: torch.Tensor,
        actions: Sequence[AtomicAction | None],
        stream_ids: Sequence[Hashable],
        encode_ms: float = 0.0,
    ) -> LatentResult:
        """Algorithm 2 on corrupted latents ``z_cor`` (B, C, h, w), one stream per row.

        Updates each stream's state (only once every row succeeded) and returns the output
        latents with per-frame stats (decode time not included; :meth:`restore_batch` fills it
        in).

        Raises:
            ConfigError: actions / stream ids do not match the rows, repeat, or are more than
                ``max_streams``.
            ActionError: an action is neither an AtomicAction nor None.
            DecorruptorError: the network produced non-finite latents (no state is changed).
        """
        cfg = self.config
        b = z_cor.shape[0]
        if len(actions) != b or len(stream_ids) != b:
            raise ConfigError(
                f"need one action and one stream id per frame: {b} frames, {len(actions)} "
                f"actions, {len(stream_ids)} stream ids"
            )
        if len(set(stream_ids)) != b:
            raise ConfigError(f"stream ids in one batch must be distinct, got {list(stream_ids)}")
        if b > cfg.max_streams:
            raise ConfigError(
                f"a batch of {b} streams exceeds max_streams={cfg.max_streams}; raise it in the "
                "FlowDecConfig"
            )
        for a in actions:
            check_action(a)
        z_cor = z_cor.to(device=self.device, dtype=self.dtype)

        # a frame starts a new episode without an action, a state, or at a new latent size
        prev = [self._states.get(s) for s in stream_ids]
        first = [
            a is None or p is None or p.z_prev_dec.shape != z_cor.shape[1:]
            for a, p in zip(actions, prev, strict=True)
        ]
        index = [0 if first[i] else prev[i].index + 1 for i in range(b)]

        t0 = self._sync()
        noise = self.draw_noise(index, tuple(z_cor.shape[1:]), stream_ids)
        ids_c1 = torch.zeros(b, dtype=torch.long, device=self.device)
        z_c1 = generate_latents(self._velocity, z_cor, None, ids_c1, noise, cfg.t_theta, cfg.steps)
        _check_finite(z_c1, "c1")
        t1 = self._sync()

        # eq. 12 for every stream that has a previous frame and a centroid
        w: list[float | None] = [None] * b
        notes = [""] * b
        skips = [""] * b
        if cfg.temporal_filter:
            for i in range(b):
                if first[i]:
                    continue
                if not self.centroids.has(actions[i]):
                    notes[i] = f"no centroid for {actions[i].name}: c1 output kept"
                    skips[i] = "no_centroid"
                    continue
                if self.centroids.shape != tuple(z_cor.shape[1:]):
                    notes[i] = (
                        f"centroids are for latents {self.centroids.shape}, frame gives "
                        f"{tuple(z_cor.shape[1:])}: c1 output kept"
                    )
                    skips[i] = "shape_mismatch"
                    continue
                diff = prev[i].z_prev_dec.to(torch.float32) - z_c1[i].to(torch.float32)
                w[i] = float(self.centroids.distance(actions[i], diff))
        self._count_skips(skips, notes)
        need_c3 = [i for i in range(b) if w[i] is not None and w[i] > cfg.w_theta]
        t2 = self._sync()

        z_out = z_c1.clone()
        w_tilde: list[float | None] = [None] * b
        weights: list[tuple[float, float] | None] = [None] * b
        if need_c3:
            idx = torch.tensor(need_c3, device=self.device)
            diff3 = torch.stack([prev[i].z_prev_cor - prev[i].z_prev_dec for i in need_c3])
            ids3 = torch.tensor(
                [embedding_id(actions[i]) for i in need_c3], dtype=torch.long, device=self.device
            )
            z3 = generate_latents(
                self._velocity,
                z_cor[idx],
                diff3.to(self.dtype),
                ids3,
                noise[idx],
                cfg.t_theta,
                cfg.steps,
            )
            _check_finite(z3, "c3")
            for j, i in enumerate(need_c3):
                diff = prev[i].z_prev_dec.to(torch.float32) - z3[j].to(torch.float32)
                wt = float(self.centroids.distance(actions[i], diff))
                w_tilde[i] = wt
                if wt < w[i]:
                    z_out[i], a1, a3 = fuse(z_c1[i], z3[j], w[i], wt)
                    weights[i] = (a1, a3)
        t3 = self._sync()

        times = StageTimes(
            encode=encode_ms, c1=(t1 - t0) * 1e3, filter=(t2 - t1) * 1e3, c3=(t3 - t2) * 1e3
        )
        stats = []
        for i, s in enumerate(stream_ids):
            self._states[s] = StreamState(
                z_prev_cor=z_cor[i].clone(), z_prev_dec=z_out[i].clone(), index=index[i]
            )
            self._states.move_to_end(s)
            stats.append(
                FrameStats(
                    stream=s,
                    index=index[i],
                    action=None if actions[i] is None else actions[i].name,
                    first_frame=first[i],
                    w=w[i],
                    w_tilde=w_tilde[i],
                    c3_ran=w_tilde[i] is not None,
                    fused=weights[i] is not None,
                    weight_c1=None if weights[i] is None else weights[i][0],
                    weight_c3=None if weights[i] is None else weights[i][1],
                    evaluations=cfg.steps * (2 if w_tilde[i] is not None else 1),
                    batch_size=b,
                    ms=times,
                    note=notes[i],
                    skip=skips[i],
                )
            )
        while len(self._states) > cfg.max_streams:
            self._states.popitem(last=False)
            self.evicted_streams += 1
        return LatentResult(z_out=z_out, z_c1=z_c1, stats=tuple(stats))

    def _count_skips(self, skips: Sequence[str], notes: Sequence[str]) -> None:
        """Count each skipped temporal check and warn the first time a kind occurs."""
        for kind, note in zip(skips, notes, strict=True):
            if not kind:
                continue
            if self.skips[kind] == 0:
                warnings.warn(
                    f"FlowDec temporal check skipped ({SKIP_REASONS[kind]}): {note}; counted in "
                    "FlowDec.skips and FrameStats.skip, not warned again",
                    RuntimeWarning,
                    stacklevel=4,
                )
            self.skips[kind] += 1

    # ---- public frame API -------------------------------------------------------------------
    def restore_batch(
        self,
        frames: np.ndarray | Sequence[np.ndarray],
        actions: Sequence[AtomicAction | None],
        stream_ids: Sequence[Hashable] | None = None,
    ) -> BatchResult:
        """Decorrupt B independent streams at once, one frame each (one state per stream).

        Args:
            frames: (B, H, W, 3) uint8 or a list of B HxWx3 uint8 frames of one shape.
            actions: per stream, the atomic action since its previous frame (None = first frame).
            stream_ids: hashable ids of the streams (default ``range(B)``).
        """
        from flowdec.backends import glue_scope

        with glue_scope(self.config.backend, self.config.glue_threads):
            return self._restore_batch(frames, actions, stream_ids)

    def _restore_batch(
        self,
        frames: np.ndarray | Sequence[np.ndarray],
        actions: Sequence[AtomicAction | None],
        stream_ids: Sequence[Hashable] | None,
    ) -> BatchResult:
        raw = self._check_frames(frames)
        originals, gains, gates, frame_stats, canonical = self.prepare(raw)
        b = originals.shape[0]
        if stream_ids is None:
            stream_ids = list(range(b))
        stream_ids = list(stream_ids)
        t0 = self._sync()
        path = self.resolution
        batch = path.to_working(originals) if path is not None else originals
        z_cor = self.encode(batch)
        t1 = self._sync()
        before = {s: self._states.get(s) for s in stream_ids}
        result = self.step_latents(z_cor, list(actions), stream_ids, encode_ms=(t1 - t0) * 1e3)
        t2 = self._sync()
        try:
            out = self.decode(result.z_out)
            if path is not None:
                out = path.from_working(out, originals)
            weights = None
            if self.blend is not None:
                out, weights = self.blend(originals, out, frame_stats, raw, gains, gates, canonical)
        except BaseException:  # the frames never reached anyone: forget them again
            for s, state in before.items():
                if state is None:
                    self._states.pop(s, None)
                else:
                    self._states[s] = state
            raise
        t3 = self._sync()
        decode_ms = (t3 - t2) * 1e3
        stats = tuple(
            dataclasses.replace(
                s,
                ms=dataclasses.replace(s.ms, decode=decode_ms),
                contrast_gain=float(g),
                veil_gate=float(v),
                blend_weights=None if weights is None else tuple(float(x) for x in weights[i]),
            )
            for i, (s, g, v) in enumerate(zip(result.stats, gains, gates, strict=True))
        )
        self.history.extend(stats)
        self.last_batch_stats = stats
        self.last_stats = stats[-1]
        return BatchResult(frames=out, latents=result.z_out, stats=stats)

    def canonicalise(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What a frame becomes before it is encoded: (B, H, W, 3) uint8 checked frames ->
        (frames, contrast gains (B,), veil gates (B,)), the input's rows where nothing applied."""
        return self.prepare(frames)[:3]

    def prepare(
        self, frames: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
        """:meth:`canonicalise`, plus the frame statistics (B, 72) of the canonicalised frames
        that the veil correction and the input blend read (None when neither is on), and the
        canonicalised frames themselves (B, H, W, 3) uint8, before the veil correction."""
        gains, gates = np.ones(len(frames)), np.zeros(len(frames))
        if self.canonicaliser is not None:
            frames, gains = self.canonicaliser(frames)
        canonical, stats = frames, None
        if self.veil is not None or self.blend is not None:
            from flowdec.veil import frame_features

            stats = frame_features(frames)
        if self.veil is not None:
            frames, gates = self.veil(frames, stats)
        return frames, gains, gates, stats, canonical

    def _decorrupt_batch(
        self,
        frames: np.ndarray,
        actions: list[AtomicAction | None],
        stream_ids: list[Hashable],
    ) -> np.ndarray:
        """:meth:`decorrupt_batch` (checked by :class:`MultiStreamDecorruptor`): the frames
        (B, H, W, 3) uint8 of :meth:`restore_batch`."""
        return self.restore_batch(frames, actions, stream_ids).frames

    def pop_history(self) -> list[FrameStats]:
        """Return and clear the recorded per-frame stats."""
        out = list(self.history)
        self.history.clear()
        return out

    # ---- checkpoints ------------------------------------------------------------------------
    def save_pretrained(self, folder: str | Path, extra: dict | None = None) -> Path:
        """Write the model folder: JSON config, codec (D1's format), U-Net and centroids.

        The config holds the model's settings only; runtime ones (device, dtype, buffer sizes,
        frozen graphs) are the loading process's choice (:class:`FlowDecConfig`).
        """
        from flowdec.checkpoint import FORMAT_VERSION, save_module_state, write_json
        from flowdec.velocity import VelocityNet

        if not isinstance(self.net, VelocityNet):
            raise ConfigError("only a VelocityNet can be saved")
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        self.codec.save_pretrained(folder / CODEC_SUBDIR)
        save_module_state(self.net, folder / VELOCITY_FILE)
        if self.centroids is not None:
            self.centroids.save(folder)
        if self.veil is not None:
            from flowdec.veil import VEIL_SUBDIR

            self.veil.save(folder / VEIL_SUBDIR)
        if self.blend is not None:
            from flowdec.input_blend import BLEND_SUBDIR

            self.blend.save(folder / BLEND_SUBDIR)
        write_json(
            folder / CONFIG_FILE,
            {
                "format": MODEL_FORMAT,
                "format_version": FORMAT_VERSION,
                "flowdec": self.config.to_dict(saved=True),
                "velocity": self.net.config.to_dict(saved=True),
                "codec_dir": CODEC_SUBDIR,
                "velocity_file": VELOCITY_FILE,
                "has_centroids": self.centroids is not None,
                "extra": extra or {},
            },
        )
        return folder

    @classmethod
    def from_pretrained(cls, folder: str | Path | None = None, **overrides) -> FlowDec:
        """Load a folder written by :meth:`save_pretrained` (default: the shipped model).

        ``folder`` may also name shipped weights: ``"family-aware"`` (the default) or
        ``"held-out"`` (the paper's protocol), see :data:`PRETRAINED_MODELS`.
        ``overrides`` replace :class:`FlowDecConfig` fields (e.g. ``steps=5``, ``device="cuda"``).
        Everything is checked before a network is built: the JSON (types, ranges, every model
        setting present, ``w_theta`` included), that every file lies inside the folder, and
        that the weight files' tensor names and shapes fit the configs; then that every weight
        is finite. :attr:`checkpoint_files` records the sha256 of each file read.

        Raises:
            CheckpointError: a file is missing, truncated, mismatched, non-finite or outside
                the folder, or the config is incomplete or invalid (the message names it).
            ConfigError: a bad override.
        """
        from flowdec.checkpoint import (
            FORMAT_VERSION,
            check_tensors,
            load_module_state,
            member,
            meta_shapes,
            read_versioned_json,
            sha256_file,
            tensor_shapes,
        )
        from flowdec.codec import CONFIG_NAME, WEIGHTS_NAME, LatentCodec
        from flowdec.velocity import VelocityNet, VelocityNetConfig

        if folder is None:
            folder = DEFAULT_MODEL_DIR
        elif isinstance(folder, str) and folder in PRETRAINED_MODELS:
            folder = PRETRAINED_MODELS[folder]
        folder = Path(folder)
        if not folder.is_dir():
            raise CheckpointError(
                f"FlowDec model folder {folder} does not exist; train one with "
                "`flowdec train-flow --data data/pairs-train --out DIR`"
            )
        config_path = member(folder, CONFIG_FILE, "config")
        meta = read_versioned_json(config_path, FORMAT_VERSION, MODEL_FORMAT, "model")
        missing = [k for k in _META_REQUIRED if k not in meta]
        unknown = sorted(set(meta) - set(_META_KEYS))
        if missing or unknown:
            raise CheckpointError(
                f"{config_path}: missing keys {missing}, unknown keys {unknown} "
                f"(known: {list(_META_KEYS)})"
            )
        try:
            saved = FlowDecConfig.from_dict(meta["flowdec"], saved=True)
            net_config = VelocityNetConfig.from_dict(meta["velocity"], saved=True)
        except ConfigError as err:
            raise CheckpointError(f"{config_path} is incomplete or invalid: {err}") from None
        has_centroids = meta.get("has_centroids", True)
        if not isinstance(has_centroids, bool):
            raise CheckpointError(f"{config_path}: has_centroids must be true or false")
        config = saved.replace(**overrides)  # ConfigError if bad
        codec_dir = member(folder, meta["codec_dir"], "codec_dir")
        velocity_file = member(folder, meta["velocity_file"], "velocity_file")
        check_tensors(
            velocity_file,
            tensor_shapes(velocity_file),
            meta_shapes(lambda: VelocityNet(net_config)),
        )
        try:
            codec = LatentCodec.from_pretrained(codec_dir, root=folder)
        except CheckpointError:
            raise
        except FlowDecError as err:
            raise CheckpointError(f"{codec_dir}: {err}") from None
        if codec.latent_channels != net_config.latent_channels:
            raise CheckpointError(
                f"{config_path}: velocity net has {net_config.latent_channels} latent "
                f"channels, the codec in {codec_dir} gives {codec.latent_channels}"
            )
        net = VelocityNet(net_config)
        load_module_state(net, velocity_file)
        read = [config_path, velocity_file, codec_dir / CONFIG_NAME, codec_dir / WEIGHTS_NAME]
        centroids = None
        if has_centroids:
            centroids = ActionCentroids.load(folder)
            read += [folder.resolve() / name for name in ActionCentroids.FILES]
            if centroids.shape is not None and centroids.shape[0] != codec.latent_channels:
                raise CheckpointError(
                    f"{folder}: centroids have shape {centroids.shape}, the codec gives "
                    f"{codec.latent_channels} channels"
                )
        veil = None
        if config.veil_correction:
            from flowdec.veil import CONFIG_NAME as VEIL_CONFIG
            from flowdec.veil import VEIL_SUBDIR, VeilCorrector
            from flowdec.veil import WEIGHTS_NAME as VEIL_WEIGHTS

            veil = VeilCorrector.load(folder / VEIL_SUBDIR, root=folder)
            read += [folder.resolve() / VEIL_SUBDIR / n for n in (VEIL_CONFIG, VEIL_WEIGHTS)]
        blend = None
        if config.input_blend:
            from flowdec.input_blend import BLEND_FILES, BLEND_SUBDIR, InputBlend

            if not (folder / BLEND_SUBDIR).is_dir():
                raise CheckpointError(
                    f"input_blend is on but {folder} has no {BLEND_SUBDIR}/ folder (fit one with "
                    "`flowdec fit-blend --model FOLDER`, or pass input_blend=False)"
                )
            blend = InputBlend.load(folder / BLEND_SUBDIR, root=folder)
            names = (BLEND_FILES.config_name, BLEND_FILES.weights_name)
            read += [folder.resolve() / BLEND_SUBDIR / n for n in names]
        out = cls(codec, net, centroids, config, veil, blend)
        if config.decoder == "light":  # read by the constructor, from the codec folder
            from flowdec.light_decoder import LIGHT_CONFIG_NAME, LIGHT_WEIGHTS_NAME

            read += [codec_dir / LIGHT_CONFIG_NAME, codec_dir / LIGHT_WEIGHTS_NAME]
        out.checkpoint_files = {str(p): sha256_file(p) for p in read}
        return out


def _check_finite(z: torch.Tensor, what: str) -> None:
    if not bool(torch.isfinite(z).all()):
        raise DecorruptorError(
            f"the velocity network produced non-finite latents in the {what} pass "
            "(broken weights, or float16 overflow): no frame is output"
        )


def _make_flowdec(path: str | Path | None = None, **overrides) -> FlowDec:
    """Registry factory: the full FlowDec (shipped default folder when ``path`` is None)."""
    return FlowDec.from_pretrained(path, **overrides)


def _make_flowdec_c1(path: str | Path | None = None, **overrides) -> FlowDec:
    """Registry factory: c1 only, no temporal filter."""
    overrides["temporal_filter"] = False
    return FlowDec.from_pretrained(path, **overrides)


if "flowdec" not in DECORRUPTORS:
    DECORRUPTORS.register("flowdec", _make_flowdec)
if "flowdec-c1" not in DECORRUPTORS:
    DECORRUPTORS.register("flowdec-c1", _make_flowdec_c1)
