"""Family-aware training corruptions: the project's own physical models of what cameras suffer.

The paper's protocol (*held-out*, :mod:`flowdec.augment`) never trains on any implementation of the
corruption families it is judged on. A robot owner knows their camera meets fog, snow, sensor
noise and compression, and deploys a model that has seen those *families*, simulated by
generators that are not the evaluation code. This module is that generator. It never imports
``evaluation.corruptions`` or ``imagecorruptions`` (``tests/test_augment_family.py`` enforces
it), and its models and parameters are our own:

- **haze**: the atmospheric scattering model ``I = J t + A (1 - t)`` with transmission
  ``t = exp(-beta d)`` over a random smooth depth proxy ``d`` (value noise, optionally a vertical
  ramp) and an airlight ``A`` that may vary smoothly across the frame (uneven illumination of the
  haze), with a slight forward-scattering blur;
- **snow**: one or two layers of flakes (Bernoulli impulses, disc-shaped, random size and
  brightness), motion-streaked along a falling direction, screen-composited over a whitened
  frame (a veil towards bright grey, a share of each colour replaced by its luma, and an
  exposure gain, as a camera exposing for the bright scene gives);
- **photometric**: global contrast loss towards the frame's mean colour, its luma or a random
  grey; exposure in linear light (under and over), gamma, white-balance gains, brightness shifts;
- **sensor noise**: Poisson-Gaussian (photon count at full scale and read noise, in its
  heteroscedastic Gaussian form), spatially
  correlated colour noise, salt-and-pepper;
- **compression**: JPEG through OpenCV's encoder (libjpeg; the evaluation uses PIL) at a random
  quality, optionally after a down-up resampling;
- **blur**: defocus (disc), linear motion, lens dirt (smooth blotches that veil the frame).

Per sample one branch is drawn (:class:`FamilyCorruptionConfig`); the held-out recipe
(:class:`flowdec.augment.TrainingCorruptor`) is one of the branches, and with
``p_compound`` a second stage of sensor noise or compression follows, as on real cameras. Every
random quantity is drawn once per *sample* from the caller's ``torch.Generator`` and applied
alike to its current and previous frame. Images are float (B, 3, H, W) in [0, 1]; sizes in
pixels are given at :attr:`FamilyCorruptionConfig.reference_size` and scale with the frame.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from flowdec.augment import (
    CorruptionConfig,
    PairCorruptorBase,
    TrainingCorruptor,
    _luma,
)
from flowdec.errors import ConfigError, FrameError

#: branch ids of the family-aware protocol, in the order of ``FamilyCorruptionConfig.probs``
FAMILY_BRANCHES: tuple[str, ...] = (
    "clean",
    "held_out",
    "haze",
    "snow",
    "photometric",
    "sensor_noise",
    "compression",
    "blur",
)


@dataclass(frozen=True)
class FamilyCorruptionConfig:
    """Branch probabilities and parameter ranges of the family-aware training corruptions."""

    p_clean: float = 0.10
    p_held_out: float = 0.18
    p_haze: float = 0.16
    p_snow: float = 0.15
    p_photometric: float = 0.13
    p_sensor_noise: float = 0.12
    p_compression: float = 0.09
    p_blur: float = 0.07
    #: probability of a second stage (sensor noise or compression) after a non-clean branch
    p_compound: float = 0.25
    reference_size: int = 128
    # haze
    haze_beta: tuple[float, float] = (0.4, 2.6)
    haze_airlight: tuple[float, float] = (0.25, 1.0)
    haze_airlight_variation: tuple[float, float] = (0.0, 0.9)
    # snow
    snow_density: tuple[float, float] = (0.002, 0.03)
    snow_radius: tuple[float, float] = (0.4, 3.0)
    snow_streak: tuple[float, float] = (0.0, 18.0)
    snow_veil: tuple[float, float] = (0.0, 0.45)
    #: share of each pixel's colour replaced by its luma under the veil (0: colours kept)
    snow_desaturation: tuple[float, float] = (0.4, 0.4)
    #: exposure gain on the whitened frame (the camera exposing for the bright scene; 1: none)
    snow_gain: tuple[float, float] = (1.0, 1.0)
    # photometric
    contrast_factor: tuple[float, float] = (0.04, 0.9)
    exposure_stops: tuple[float, float] = (-3.5, 1.6)
    gamma: tuple[float, float] = (0.6, 1.7)
    # sensor noise
    photons: tuple[float, float] = (4.0, 400.0)
    read_noise: tuple[float, float] = (0.0, 0.06)
    # compression
    jpeg_quality: tuple[int, int] = (4, 60)
    # blur (pixels at reference_size)
    defocus_radius: tuple[float, float] = (0.8, 3.5)
    motion_length: tuple[float, float] = (2.0, 9.0)
    held_out: CorruptionConfig = field(default_factory=CorruptionConfig)

    def __post_init__(self) -> None:
        probs = self.probs
        if any(p < 0 for p in probs) or abs(sum(probs) - 1.0) > 1e-6:
            raise ConfigError(f"family branch probabilities {probs} must be >= 0 and sum to 1")
        if not 0.0 <= self.p_compound <= 1.0:
            raise ConfigError(f"p_compound must be in [0, 1], got {self.p_compound}")
        if self.reference_size < 8:
            raise ConfigError(f"reference_size must be >= 8, got {self.reference_size}")
        for name in (
            "haze_beta",
            "haze_airlight",
            "haze_airlight_variation",
            "snow_density",
            "snow_radius",
            "snow_streak",
            "snow_veil",
            "snow_desaturation",
            "snow_gain",
            "contrast_factor",
            "gamma",
            "photons",
            "read_noise",
            "jpeg_quality",
            "defocus_radius",
            "motion_length",
        ):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ConfigError(f"{name} must be (low, high) with 0 <= low <= high")
        lo, hi = self.exposure_stops
        if lo > hi:
            raise ConfigError("exposure_stops must be (low, high) with low <= high")
        if self.snow_desaturation[1] > 1.0:
            raise ConfigError("snow_desaturation must lie in [0, 1]")
        if self.snow_gain[0] < 1.0:
            raise ConfigError("snow_gain must be >= 1 (a gain below 1 is the photometric branch)")
        if not 1 <= self.jpeg_quality[0] <= self.jpeg_quality[1] <= 100:
            raise ConfigError("jpeg_quality must lie in [1, 100]")

    @property
    def probs(self) -> tuple[float, ...]:
        return (
            self.p_clean,
            self.p_held_out,
            self.p_haze,
            self.p_snow,
            self.p_photometric,
            self.p_sensor_noise,
            self.p_compression,
            self.p_blur,
        )

    def to_dict(self) -> dict:
        return asdict(self)


class FamilyCorruptor(PairCorruptorBase):
    """Batched family-aware corruptions, one draw per sample shared by current and previous.

    Same calls as :class:`flowdec.augment.TrainingCorruptor`: ``corrupt_pair``, ``corrupt`` and
    ``corrupt_pair_with_info`` (its ``branch`` indexes :data:`FAMILY_BRANCHES`).

    Args:
        config: probabilities and ranges.
        seed: seed of the held-out branch's fractal bank; per-call randomness comes from the
            generator passed to each call.
    """

    def __init__(self, config: FamilyCorruptionConfig | None = None, seed: int = 0) -> None:
        self.config = config or FamilyCorruptionConfig()
        self.held_out = TrainingCorruptor(self.config.held_out, seed=seed)

    # ------------------------------------------------------------------ internals
    def _run(self, x: torch.Tensor, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, P, 3, H, W) in [0, 1] -> (same shape, branch (B,))."""
        b = x.shape[0]
        probs = torch.tensor(self.config.probs, dtype=torch.float64)
        branch = torch.multinomial(probs, b, replacement=True, generator=gen)
        compound = _uniform(gen, b, 0.0, 1.0) < self.config.p_compound
        compound_kind = _uniform(gen, b, 0.0, 1.0) < 0.5  # True: noise, False: compression
        out = x.clone().float()
        stages = (
            (1, self._held_out),
            (2, self._haze),
            (3, self._snow),
            (4, self._photometric),
            (5, self._sensor_noise),
            (6, self._compression),
            (7, self._blur),
        )
        for i, fn in stages:
            idx = (branch == i).nonzero().flatten()
            if len(idx):
                out[idx.to(x.device)] = fn(out[idx.to(x.device)], gen).clamp(0, 1)
        second = compound & (branch != 0)
        for kind, fn in ((True, self._sensor_noise), (False, self._compression)):
            idx = (second & (compound_kind == kind)).nonzero().flatten()
            if len(idx):
                out[idx.to(x.device)] = fn(out[idx.to(x.device)], gen).clamp(0, 1)
        return out.clamp(0.0, 1.0).to(x.dtype), branch

    def _scale(self, x: torch.Tensor) -> float:
        return min(x.shape[-2:]) / self.config.reference_size

    def _held_out(self, x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        return self.held_out._run(x, gen)[0]

    # -- haze: I = J t + A (1 - t)
    def _haze(self, x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        c = self.config
        n, p, _, h, w = x.shape
        depth = _value_noise(gen, n, h, w, x)  # (n, 1, h, w) in [0, 1]
        ramp = _uniform(gen, n, -0.6, 0.6).to(x).view(n, 1, 1, 1)
        rows = torch.linspace(0, 1, h, device=x.device, dtype=x.dtype).view(1, 1, h, 1)
        depth = (depth + ramp * (rows - 0.5)).clamp(0, None)
        depth = depth / depth.amax(dim=(2, 3), keepdim=True).clamp_min(1e-6)
        depth = 0.25 + 0.75 * depth
        beta = _uniform(gen, n, *c.haze_beta).to(x).view(n, 1, 1, 1)
        trans = torch.exp(-beta * depth)
        a0 = _uniform(gen, n, *c.haze_airlight).to(x).view(n, 1, 1, 1)
        tint = (_uniform(gen, 3 * n, -0.05, 0.05).to(x)).view(n, 3, 1, 1)
        var = _uniform(gen, n, *c.haze_airlight_variation).to(x).view(n, 1, 1, 1)
        veil = _value_noise(gen, n, h, w, x)
        airlight = (a0 + tint + var * (veil - 0.5)).clamp(0, 1)  # (n, 3, h, w)
        scatter = _uniform(gen, n, 0.0, 1.2 * self._scale(x))
        flat = x.flatten(0, 1)
        blurred = _gaussian_blur(flat, scatter.repeat_interleave(p).to(x)).view_as(x)
        t5, a5 = trans[:, None], airlight[:, None]
        return blurred * t5 + a5 * (1 - t5)

    # -- snow: flakes streaked along a falling direction, over a whitened frame
    def _snow(self, x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        c = self.config
        n, p, _, h, w = x.shape
        s = self._scale(x)
        layer = torch.zeros(n, 1, h, w, device=x.device, dtype=x.dtype)
        for depth_scale in (1.0, 0.5):
            dens = _uniform(gen, n, *c.snow_density).to(x) * (1.0 if depth_scale == 1 else 1.5)
            rad = _uniform(gen, n, *c.snow_radius) * s * depth_scale
            seeds = (torch.rand(n, 1, h, w, generator=gen).to(x) < dens.view(n, 1, 1, 1)).to(x)
            bright = 0.5 + 0.5 * torch.rand(n, 1, h, w, generator=gen).to(x)
            flakes = _disc_blur(seeds * bright, rad.to(x), normalise=False)
            layer = 1 - (1 - layer) * (1 - flakes.clamp(0, 1))
        angle = _uniform(gen, n, -150.0, -30.0)
        length = _uniform(gen, n, *c.snow_streak) * s
        layer = _motion_blur(layer, length, angle, peak_preserving=True).clamp(0, 1)
        veil = _uniform(gen, n, *c.snow_veil).to(x).view(n, 1, 1, 1, 1)
        desat = _uniform_or_constant(gen, n, c.snow_desaturation).to(x).view(n, 1, 1, 1, 1)
        gain = _uniform_or_constant(gen, n, c.snow_gain).to(x).view(n, 1, 1, 1, 1)
        g = _luma(x.flatten(0, 1)).view(n, p, 1, h, w)
        whitened = (x * (1 - desat) + desat * g) * (1 - veil) + veil * (0.55 + 0.45 * g)
        whitened = torch.where(veil > 0, (whitened * gain).clamp(0, 1), x)
        lay = layer[:, None]
        return 1 - (1 - whitened) * (1 - lay)

    # -- photometric: contrast, exposure, gamma, white balance, brightness
    def _photometric(self, x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        c = self.config
        n, p = x.shape[:2]
        op = torch.randint(4, (n,), generator=gen)  # 0 contrast, 1 exposure, 2 both, 3 gamma+wb
        lo, hi = c.contrast_factor
        a = torch.exp(_uniform(gen, n, math.log(max(lo, 1e-3)), math.log(hi))).to(x)
        target_kind = torch.randint(3, (n,), generator=gen)
        grey = _uniform(gen, n, 0.2, 0.8).to(x).view(n, 1, 1, 1, 1)
        mean_rgb = x.mean(dim=(3, 4), keepdim=True)
        mean_luma = (
            _luma(x.flatten(0, 1)).view(n, p, 1, *x.shape[-2:]).mean(dim=(3, 4), keepdim=True)
        )
        tk = target_kind.to(x.device).view(n, 1, 1, 1, 1)
        centre = torch.where(tk == 0, mean_rgb, torch.where(tk == 1, mean_luma, grey))
        contrasted = centre + a.view(n, 1, 1, 1, 1) * (x - centre)
        stops = _uniform(gen, n, *c.exposure_stops).to(x).view(n, 1, 1, 1, 1)
        exposed = ((x.clamp_min(0) ** 2.2) * (2.0**stops)).clamp(0, 1) ** (1 / 2.2)
        gam = torch.exp(_uniform(gen, n, math.log(c.gamma[0]), math.log(c.gamma[1])))
        gains = _uniform(gen, 3 * n, 0.75, 1.3).to(x).view(n, 1, 3, 1, 1)
        shift = _uniform(gen, n, -0.15, 0.2).to(x).view(n, 1, 1, 1, 1)
        toned = (x.clamp_min(1e-6) ** gam.to(x).view(n, 1, 1, 1, 1)) * gains + shift
        o = op.to(x.device).view(n, 1, 1, 1, 1)
        both = centre + a.view(n, 1, 1, 1, 1) * (exposed - centre)
        out = torch.where(o == 0, contrasted, torch.where(o == 1, exposed, toned))
        return torch.where(o == 2, both, out)

    # -- sensor noise: Poisson-Gaussian, correlated colour noise, salt and pepper
    def _sensor_noise(self, x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        c = self.config
        n, p = x.shape[:2]
        kind = torch.randint(3, (n,), generator=gen)  # 0 Poisson-Gaussian, 1 correlated, 2 s&p
        lo, hi = c.photons
        k = torch.exp(_uniform(gen, n, math.log(lo), math.log(hi))).to(x).view(n, 1, 1, 1, 1)
        read = _uniform(gen, n, *c.read_noise).to(x).view(n, 1, 1, 1, 1)
        # heteroscedastic Gaussian form of Poisson-Gaussian noise (Foi et al. 2008): variance
        # x / k + read^2, one standard-normal field shared by the sample's frames
        gauss = torch.randn(n, 1, *x.shape[2:], generator=gen).to(x)
        pg = x + torch.sqrt(x.clamp_min(0) / k + read**2) * gauss
        std = _uniform(gen, n, 0.03, 0.16).to(x).view(n, 1, 1, 1, 1)
        sig = _uniform(gen, n, 0.5, 1.6) * self._scale(x)
        corr = torch.randn(n, 3, *x.shape[-2:], generator=gen).to(x)
        corr = _gaussian_blur(corr, sig.to(x))
        corr = corr / corr.std(dim=(1, 2, 3), keepdim=True).clamp_min(1e-6)
        correlated = x + std * corr[:, None]
        amount = _uniform(gen, n, 0.005, 0.08).to(x).view(n, 1, 1, 1, 1)
        u = torch.rand(n, 1, 1, *x.shape[-2:], generator=gen).to(x)
        salt = torch.where(u < amount / 2, torch.zeros_like(x), x)
        salt = torch.where(u > 1 - amount / 2, torch.ones_like(x), salt)
        kd = kind.to(x.device).view(n, 1, 1, 1, 1)
        return torch.where(kd == 0, pg, torch.where(kd == 1, correlated, salt))

    # -- compression: OpenCV JPEG, optionally after down-up resampling
    def _compression(self, x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        import cv2

        c = self.config
        n, p, _, h, w = x.shape
        quality = torch.randint(c.jpeg_quality[0], c.jpeg_quality[1] + 1, (n,), generator=gen)
        resample = _uniform(gen, n, 0.0, 1.0) < 0.2
        factor = _uniform(gen, n, 0.35, 0.8)
        frames = (x.clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 1, 3, 4, 2).cpu()
        frames = frames.numpy()
        out = np.empty_like(frames)
        for i in range(n):
            q = int(quality[i])
            for j in range(p):
                img = frames[i, j]
                if bool(resample[i]):
                    f = float(factor[i])
                    small = cv2.resize(
                        img, (max(1, round(w * f)), max(1, round(h * f))), cv2.INTER_AREA
                    )
                    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
                ok, buf = cv2.imencode(
                    ".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, q]
                )
                if not ok:
                    raise FrameError("OpenCV could not JPEG-encode a training frame")
                out[i, j] = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        y = torch.from_numpy(out).permute(0, 1, 4, 2, 3).to(x) / 255.0
        return y

    # -- blur: defocus, motion, lens dirt
    def _blur(self, x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        c = self.config
        n, p, _, h, w = x.shape
        s = self._scale(x)
        kind = torch.randint(3, (n,), generator=gen)
        rad = _uniform(gen, n, *c.defocus_radius) * s
        length = _uniform(gen, n, *c.motion_length) * s
        angle = _uniform(gen, n, -180.0, 180.0)
        flat = x.flatten(0, 1)
        defocus = _disc_blur(flat, rad.repeat_interleave(p).to(x)).view_as(x)
        motion = _motion_blur(flat, length.repeat_interleave(p), angle.repeat_interleave(p))
        motion = motion.view_as(x)
        blotch = _value_noise(gen, n, h, w, x, octaves=(2, 4))
        thr = _uniform(gen, n, 0.5, 0.8).to(x).view(n, 1, 1, 1)
        alpha = ((blotch - thr) / (1 - thr).clamp_min(1e-3)).clamp(0, 1) * _uniform(
            gen, n, 0.3, 0.8
        ).to(x).view(n, 1, 1, 1)
        dirt_col = _uniform(gen, n, 0.1, 0.9).to(x).view(n, 1, 1, 1, 1)
        soft = _gaussian_blur(flat, (2.0 * s * torch.ones(n * p)).to(x)).view_as(x)
        a5 = alpha[:, None]
        dirt = (soft * (1 - a5) + dirt_col * a5) * a5 + x * (1 - a5)
        kd = kind.to(x.device).view(n, 1, 1, 1, 1)
        return torch.where(kd == 0, defocus, torch.where(kd == 1, motion, dirt))


# ---------------------------------------------------------------------- helpers


def _uniform(gen: torch.Generator, n: int, lo: float, hi: float) -> torch.Tensor:
    """(n,) float64 uniform draws in [lo, hi] on the CPU generator."""
    return torch.rand(n, generator=gen, dtype=torch.float64) * (hi - lo) + lo


def _uniform_or_constant(gen: torch.Generator, n: int, bounds: tuple[float, float]) -> torch.Tensor:
    """(n,) draws in ``bounds``; a degenerate range draws nothing (older configs keep their
    random stream, so their training pools are reproduced draw for draw)."""
    lo, hi = bounds
    if lo == hi:
        return torch.full((n,), float(lo), dtype=torch.float64)
    return _uniform(gen, n, lo, hi)


def _value_noise(
    gen: torch.Generator,
    n: int,
    h: int,
    w: int,
    like: torch.Tensor,
    octaves: tuple[int, ...] = (2, 4, 8, 16),
) -> torch.Tensor:
    """Smooth random fields (n, 1, h, w) in [0, 1]: bicubic-upsampled random grids, amplitudes
    halving with each octave by a random persistence in [0.35, 0.75]."""
    persistence = _uniform(gen, n, 0.35, 0.75).to(like).view(n, 1, 1, 1)
    field = torch.zeros(n, 1, h, w, device=like.device, dtype=like.dtype)
    amp = torch.ones_like(persistence)
    for cells in octaves:
        grid = torch.rand(n, 1, cells + 1, cells + 1, generator=gen).to(like)
        up = F.interpolate(grid, size=(h, w), mode="bicubic", align_corners=True)
        field = field + amp * up
        amp = amp * persistence
    lo = field.amin(dim=(2, 3), keepdim=True)
    hi = field.amax(dim=(2, 3), keepdim=True)
    return (field - lo) / (hi - lo).clamp_min(1e-6)


def _per_image_conv(x: torch.Tensor, kernels: torch.Tensor) -> torch.Tensor:
    """Convolve each image (N, C, H, W) with its own kernel (N, K, K), reflect-padded."""
    n, ch, h, w = x.shape
    k = kernels.shape[-1]
    r = k // 2
    pad_mode = "reflect" if r < min(h, w) else "replicate"
    y = F.pad(x.reshape(1, n * ch, h, w), (r, r, r, r), mode=pad_mode)
    weight = kernels.to(x).repeat_interleave(ch, dim=0).view(n * ch, 1, k, k)
    return F.conv2d(y, weight, groups=n * ch).view(n, ch, h, w)


def _disc_blur(x: torch.Tensor, radius: torch.Tensor, normalise: bool = True) -> torch.Tensor:
    """Disc (defocus) blur with a per-image radius in pixels (anti-aliased edge).

    ``normalise=False`` keeps the kernel's peak at 1 (impulses become discs of their value)."""
    rmax = max(1, math.ceil(float(radius.max()) + 1))
    t = torch.arange(-rmax, rmax + 1, dtype=torch.float64)
    dist = torch.sqrt(t[None, :, None] ** 2 + t[None, None, :] ** 2)  # (1, K, K)
    r = radius.detach().to("cpu", torch.float64).view(-1, 1, 1)
    k = (r + 0.5 - dist).clamp(0, 1)
    if normalise:
        k = k / k.sum(dim=(1, 2), keepdim=True).clamp_min(1e-12)
    return _per_image_conv(x, k.float())


def _motion_blur(
    x: torch.Tensor, length: torch.Tensor, angle_deg: torch.Tensor, peak_preserving: bool = False
) -> torch.Tensor:
    """Linear motion blur along ``angle_deg`` over ``length`` pixels, per image.

    ``peak_preserving`` scales each kernel so a point keeps a visible streak (for snow layers)
    rather than averaging it away."""
    lmax = max(1, math.ceil(float(length.max()) / 2 + 1))
    t = torch.arange(-lmax, lmax + 1, dtype=torch.float64)
    yy, xx = torch.meshgrid(t, t, indexing="ij")
    a = torch.deg2rad(angle_deg.to(torch.float64)).view(-1, 1, 1)
    half = (length.to(torch.float64) / 2).view(-1, 1, 1)
    along = xx[None] * torch.cos(a) - yy[None] * torch.sin(a)
    across = xx[None] * torch.sin(a) + yy[None] * torch.cos(a)
    k = (1 - across.abs()).clamp(0, 1) * (half + 0.5 - along.abs()).clamp(0, 1)
    k = k / k.sum(dim=(1, 2), keepdim=True).clamp_min(1e-12)
    if peak_preserving:
        k = k / k.amax(dim=(1, 2), keepdim=True).clamp_min(1e-12) * 0.85
    return _per_image_conv(x, k.float())


def _gaussian_blur(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Gaussian blur with a per-image sigma (pixels); sigma 0 leaves the image as it is."""
    from flowdec.augment import _gaussian_blur as blur

    small = sigma < 0.05
    if bool(small.all()):
        return x
    out = blur(x, sigma.clamp_min(0.05))
    return torch.where(small.view(-1, 1, 1, 1), x, out)
