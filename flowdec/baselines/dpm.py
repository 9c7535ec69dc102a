"""A Dec-DPM-style baseline: a conditional latent diffusion decorruptor, frame by frame.

The paper's main competitor class (Decorruptor-DPM): the same latent space (FlowDec's codec) and
the same U-Net (:class:`flowdec.velocity.VelocityNet`, whose ``[z_t, z_cur, diff]`` input takes the
noisy latent and the corrupted latent, with ``diff`` zero and the action id 0 -- no temporal
context), trained as a diffusion model with diffusers' ``DDPMScheduler`` on the same synthetic
corruptions as FlowDec, and sampled with ``DDIMScheduler`` (eta 0) in 5 steps from seeded Gaussian
noise.

The network predicts ``v`` (``prediction_type="v_prediction"``, Salimans & Ho 2022) by default,
not epsilon. Measured on a model trained 4,000 steps with epsilon prediction: its one-step clean
estimate from a truly noised latent was fine (31 dB at k = 199, 26 dB at k = 799), yet 5-step DDIM
from noise gave 9 dB, and 16 dB at best when the first step was moved down to k = 900. The cosine
schedule's last steps have ``alpha_bar`` near 0 (2e-9 at k = 999), where an epsilon model's clean
estimate ``(z - sqrt(1 - a) eps) / sqrt(a)`` multiplies its error by ``1 / sqrt(a)``; with few
steps nothing corrects it. A v model's estimate at pure noise is its conditional mean of the clean
latent, which is what a restoration model needs there.

Start noise (the reproducibility rule): every frame's initial noise is drawn from its own
generator seeded with the episode seed (the config's ``seed``, or the last ``reset(seed=...)``),
so a frame's output depends on its content and that seed only, never on its batch, its row in the
batch, or earlier calls; ``reset()`` without a seed keeps the current one. Dec-DPM has no temporal
state, so unlike FlowDec its noise does not change with the frame index.

Limits: ``num_inference_steps`` <= ``num_train_timesteps`` <= :data:`MAX_TRAIN_TIMESTEPS`;
frames of at most :data:`flowdec.decorruptor.MAX_FRAME_PIXELS` pixels; non-finite latents raise
:class:`~flowdec.errors.DecorruptorError`.

Checkpoint folder: ``dpm_config.json`` (a :class:`DPMConfig`), ``unet.safetensors`` and the codec in
``codec/``; nothing is unpickled. Loading checks the config (types, bounds, every field), that the
files lie inside the folder and that the weights fit the config before the U-Net is built, then
that every weight is finite.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from flowdec.actions import AtomicAction
from flowdec.checkpoint import (
    check_tensors,
    load_module_state,
    member,
    meta_shapes,
    read_versioned_json,
    save_module_state,
    sha256_file,
    tensor_shapes,
    write_json,
)
from flowdec.codec import LatentCodec, frames_to_tensor, tensor_to_frames
from flowdec.config import ConfigBase
from flowdec.decorruptor import MultiStreamDecorruptor, check_frame_size
from flowdec.errors import CheckpointError, ConfigError, DecorruptorError
from flowdec.frozen import FrozenCodec, FrozenVelocity, freezable
from flowdec.velocity import VelocityNet, VelocityNetConfig

DPM_FORMAT = "flowdec-dec-dpm"
DPM_FORMAT_VERSION = 1
CONFIG_NAME = "dpm_config.json"
WEIGHTS_NAME = "unet.safetensors"
CODEC_SUBDIR = "codec"
#: Most diffusion steps of a training schedule (and so of DDIM sampling) a DPMConfig accepts.
MAX_TRAIN_TIMESTEPS = 10_000
_MAX_SEED = 2**63 - 1


@dataclass(frozen=True)
class DPMConfig(ConfigBase):
    """Diffusion settings and the U-Net of :class:`DPMModel` (a :class:`flowdec.config.ConfigBase`).

    Attributes:
        unet: the U-Net (FlowDec's velocity-net config, so both have the same size).
        num_train_timesteps: diffusion steps of the DDPM training schedule.
        beta_schedule: diffusers beta schedule name.
        num_inference_steps: DDIM steps at inference (5, as the paper's comparison).
        seed: episode seed of the initial noise of every frame (module docstring).
        prediction_type: ``"v_prediction"`` (default; see the module doc) or ``"epsilon"``.
    """

    unet: VelocityNetConfig = field(default_factory=VelocityNetConfig)
    num_train_timesteps: int = 1000
    beta_schedule: str = "squaredcos_cap_v2"
    num_inference_steps: int = 5
    seed: int = 0
    prediction_type: str = "v_prediction"

    def __post_init__(self) -> None:
        self.check_types()
        if not 2 <= self.num_train_timesteps <= MAX_TRAIN_TIMESTEPS:
            raise ConfigError(
                f"num_train_timesteps must be in 2..{MAX_TRAIN_TIMESTEPS}, "
                f"got {self.num_train_timesteps}"
            )
        if not 0 <= self.seed <= _MAX_SEED:
            raise ConfigError(f"seed must lie in 0..2**63-1, got {self.seed}")
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ConfigError(
                f"num_inference_steps must be in 1..{self.num_train_timesteps}, "
                f"got {self.num_inference_steps}"
            )
        if self.beta_schedule not in ("linear", "scaled_linear", "squaredcos_cap_v2"):
            raise ConfigError(f"unknown beta_schedule {self.beta_schedule!r}")
        if self.prediction_type not in ("v_prediction", "epsilon"):
            raise ConfigError(
                f'prediction_type must be "v_prediction" or "epsilon", got {self.prediction_type!r}'
            )
        if self.unet.prediction != "velocity":
            raise ConfigError(
                "the Dec-DPM U-Net predicts noise from its raw output: its config needs "
                f'prediction="velocity", got {self.unet.prediction!r}'
            )


class DPMModel(nn.Module):
    """v (or epsilon) prediction from (z_k, k, z_cor) with FlowDec's U-Net; latents (B, C, h, w)."""

    def __init__(self, config: DPMConfig | None = None, seed: int | None = 0) -> None:
        super().__init__()
        self.config = config or DPMConfig()
        self.net = VelocityNet(self.config.unet, seed=seed)

    def forward(
        self,
        z_k: torch.Tensor,
        timesteps: torch.Tensor,
        z_cor: torch.Tensor,
        net: Callable[..., torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Predicted v or noise (B, C, h, w) at integer diffusion ``timesteps`` (B,) or scalar.

        ``net`` replaces ``self.net``'s call (e.g. a :class:`flowdec.frozen.FrozenVelocity`).
        """
        b = z_k.shape[0]
        t = torch.as_tensor(timesteps, device=z_k.device).float().reshape(-1).expand(b)
        # VelocityNet multiplies t by time_scale: feed k / time_scale so the embedding sees k
        t = t / self.config.unet.time_scale
        ids = torch.zeros(b, dtype=torch.long, device=z_k.device)
        return (net or self.net)(z_k, t, z_cor, None, ids)

    def train_scheduler(self):
        from diffusers import DDPMScheduler

        c = self.config
        return DDPMScheduler(
            num_train_timesteps=c.num_train_timesteps,
            beta_schedule=c.beta_schedule,
            prediction_type=c.prediction_type,
            clip_sample=False,
        )

    def sample_scheduler(self):
        from diffusers import DDIMScheduler

        c = self.config
        s = DDIMScheduler(
            num_train_timesteps=c.num_train_timesteps,
            beta_schedule=c.beta_schedule,
            prediction_type=c.prediction_type,
            clip_sample=False,
            set_alpha_to_one=True,
            timestep_spacing="trailing",  # the first step starts at the last (pure noise) step
        )
        s.set_timesteps(c.num_inference_steps)
        return s

    def loss(
        self, z_clean: torch.Tensor, z_cor: torch.Tensor, generator: torch.Generator, scheduler=None
    ) -> torch.Tensor:
        """MSE of the DDPM objective (v or epsilon target) on clean / corrupted latent batches."""
        scheduler = scheduler or self.train_scheduler()
        b = z_clean.shape[0]
        noise = torch.randn(z_clean.shape, generator=generator).to(z_clean)
        k = torch.randint(0, self.config.num_train_timesteps, (b,), generator=generator)
        k = k.to(z_clean.device)
        z_k = scheduler.add_noise(z_clean, noise, k)
        if self.config.prediction_type == "v_prediction":
            target = scheduler.get_velocity(z_clean, noise, k)
        else:
            target = noise
        return torch.mean((self(z_k, k, z_cor) - target) ** 2)

    @torch.no_grad()
    def sample(
        self,
        z_cor: torch.Tensor,
        seed: int | Sequence[int] | None = None,
        net: Callable[..., torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """DDIM (eta 0) from seeded noise, conditioned on z_cor (B, C, h, w); returns (B, C, h, w).

        Each sample's noise is drawn from its own generator seeded with ``seed`` (default the
        config's; a sequence gives one seed per row), so a frame's result does not depend on its
        batch neighbours or its row (the module docstring's rule). ``net`` as in :meth:`forward`.
        """
        seed = self.config.seed if seed is None else seed
        seeds = [seed] * len(z_cor) if isinstance(seed, int) else list(seed)
        if len(seeds) != len(z_cor):
            raise ConfigError(f"need one seed per row: {len(z_cor)} rows, {len(seeds)} seeds")
        shape = z_cor.shape[1:]
        z = torch.stack(
            [torch.randn(shape, generator=torch.Generator().manual_seed(sd)) for sd in seeds]
        ).to(z_cor)
        sched = self.sample_scheduler()
        z = z * sched.init_noise_sigma
        for k in sched.timesteps:
            pred = self(z, k.to(z.device), z_cor, net)
            z = sched.step(pred, k, z, eta=0.0).prev_sample
        return z


class DecDPM(MultiStreamDecorruptor):
    """Decorruptor: encode the corrupted frame, sample the clean latent with DDIM, decode.

    No temporal state: every frame is restored on its own (the action and stream id are
    ignored; a :class:`~flowdec.decorruptor.MultiStreamDecorruptor` whose
    :meth:`decorrupt_batch` takes any batch of streams); ``reset(seed)`` sets the episode seed of
    the noise. ``frozen_graphs`` runs the codec and
    U-Net as frozen TorchScript graphs on the CPU in
    float32, as :attr:`~flowdec.filter.FlowDecConfig.frozen_graphs` does for FlowDec (off by
    default for both, so their latencies compare). ``backend="onnxruntime"`` runs the codec
    and U-Net in ONNX Runtime (:mod:`flowdec.backends`; CPU float32, the ``onnx`` extra), with
    the torch work between its calls on ``glue_threads`` threads (as
    :attr:`~flowdec.filter.FlowDecConfig.glue_threads`; 0 leaves torch's count alone).
    """

    name = "dec-dpm"

    def __init__(
        self,
        model: DPMModel,
        codec: LatentCodec,
        device: str | torch.device = "cpu",
        frozen_graphs: bool = False,
        backend: str = "torch",
        glue_threads: int = 1,
    ) -> None:
        from flowdec.backends import check_backend, inference_calls

        check_backend(backend)
        if not (isinstance(glue_threads, int) and glue_threads >= 0):
            raise ConfigError(f"glue_threads must be an integer >= 0, got {glue_threads!r}")
        self.backend, self.glue_threads = backend, glue_threads
        if frozen_graphs and backend != "torch":
            raise ConfigError(f"frozen_graphs is a torch-backend option, got backend {backend!r}")
        if model.config.unet.latent_channels != codec.latent_channels:
            raise ConfigError(
                f"DPM U-Net expects {model.config.unet.latent_channels} latent channels, the "
                f"codec gives {codec.latent_channels}"
            )
        self.model = model.to(device).eval()
        self.codec = codec.to(device).eval()
        self.device = torch.device(device)
        self._velocity, self._codec = self.model.net, self.codec
        if frozen_graphs and freezable(self.device, self.codec.dtype):
            self._velocity, self._codec = FrozenVelocity(self.model.net), FrozenCodec(self.codec)
        if backend != "torch":
            self._velocity, self._codec = inference_calls(
                backend, self.model.net, self.codec, self.device, self.codec.dtype
            )
        self.seed = self.model.config.seed
        #: files a :meth:`from_pretrained` load read: resolved path -> sha256 ({} otherwise)
        self.checkpoint_files: dict[str, str] = {}

    def reset(self, seed: int | None = None) -> None:
        """New episode; with ``seed``, the episode seed of the noise from now on."""
        if seed is not None:
            self.seed = self.model.config.replace(seed=seed).seed  # checked like the config's
        self.forget_stream_seeds()

    @torch.no_grad()
    def _decorrupt_batch(
        self,
        frames: np.ndarray,
        actions: list[AtomicAction | None],
        stream_ids: list[Hashable],
    ) -> np.ndarray:
        """Checked uint8 frames (B, H, W, 3) -> restored uint8 frames (B, H, W, 3); see
        :meth:`decorrupt_batch` (the actions do not matter; a stream id matters only where
        :meth:`reset_streams` gave that stream a seed of its own).

        Raises:
            FrameError: more than ``MAX_FRAME_PIXELS`` per frame.
            DecorruptorError: the U-Net produced non-finite latents.
        """
        from flowdec.backends import glue_scope

        check_frame_size(frames.shape[1], frames.shape[2])
        with glue_scope(self.backend, self.glue_threads):
            x = frames_to_tensor(frames).to(self.device)
            seeds = [self.stream_seed(s, self.seed) for s in stream_ids]
            z = self.model.sample(self._codec.encode(x), seed=seeds, net=self._velocity)
            if not bool(torch.isfinite(z).all()):
                raise DecorruptorError("the Dec-DPM U-Net produced non-finite latents")
            return tensor_to_frames(self._codec.decode(z))

    # -- checkpoints
    def save_pretrained(self, folder: str | Path) -> Path:
        """Write ``dpm_config.json``, ``unet.safetensors`` and ``codec/``."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        save_module_state(self.model.net, folder / WEIGHTS_NAME)
        self.codec.save_pretrained(folder / CODEC_SUBDIR)
        write_json(
            folder / CONFIG_NAME,
            {
                "format": DPM_FORMAT,
                "format_version": DPM_FORMAT_VERSION,
                "config": self.model.config.to_dict(saved=True),
            },
        )
        return folder

    @classmethod
    def from_pretrained(
        cls,
        folder: str | Path,
        device: str | torch.device = "cpu",
        frozen_graphs: bool = False,
        backend: str = "torch",
        glue_threads: int = 1,
    ) -> DecDPM:
        """Load a folder written by :meth:`save_pretrained`; bad files raise CheckpointError.

        Checked before the U-Net is built: the config, that every file lies inside ``folder``,
        and the weights' tensor names and shapes; then that every weight is finite.
        :attr:`checkpoint_files` records the sha256 of each file read.
        """
        from flowdec.codec import CONFIG_NAME as CODEC_CONFIG
        from flowdec.codec import WEIGHTS_NAME as CODEC_WEIGHTS

        folder = Path(folder)
        config_path = member(folder, CONFIG_NAME, "config")
        meta = read_versioned_json(config_path, DPM_FORMAT_VERSION, DPM_FORMAT, "Dec-DPM")
        if "config" not in meta:
            raise CheckpointError(f"{config_path} has no 'config' entry")
        try:
            config = DPMConfig.from_dict(meta["config"], saved=True)
        except ConfigError as exc:
            raise CheckpointError(f"{config_path} is invalid: {exc}") from exc
        weights = member(folder, WEIGHTS_NAME, "U-Net weights")
        if weights.is_file():
            check_tensors(
                weights, tensor_shapes(weights), meta_shapes(lambda: VelocityNet(config.unet))
            )
        codec_dir = member(folder, CODEC_SUBDIR, "codec folder")
        codec = LatentCodec.from_pretrained(codec_dir, root=folder)
        model = DPMModel(config, seed=None)
        load_module_state(model.net, weights)
        out = cls(
            model, codec, device, frozen_graphs=frozen_graphs, backend=backend,
            glue_threads=glue_threads,
        )  # fmt: skip
        read = [config_path, weights, codec_dir / CODEC_CONFIG, codec_dir / CODEC_WEIGHTS]
        out.checkpoint_files = {str(p): sha256_file(p) for p in read}
        return out


#: where a trained default Dec-DPM-style baseline ships (if one was trained)
DEFAULT_DPM_DIR = Path(__file__).resolve().parent.parent / "pretrained" / "dec-dpm-128"


def load_dec_dpm(
    path: str | Path | None = None,
    device: str | torch.device = "cpu",
    frozen_graphs: bool = False,
    backend: str = "torch",
    glue_threads: int = 1,
) -> DecDPM:
    """Registry factory: the Dec-DPM-style baseline from ``path`` (default: the shipped one)."""
    folder = Path(path) if path is not None else DEFAULT_DPM_DIR
    if not folder.is_dir():
        raise CheckpointError(
            f"no Dec-DPM checkpoint at {folder}; train one with "
            "`python -m flowdec.training.train_dpm --data data/pairs-train --out DIR`"
        )
    return DecDPM.from_pretrained(
        folder, device=device, frozen_graphs=frozen_graphs, backend=backend,
        glue_threads=glue_threads,
    )  # fmt: skip
