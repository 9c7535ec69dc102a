"""``flowdec train-flow``: train FlowDec's velocity network, build the action centroids, export.

Algorithm 1 of the paper: encode the clean current and previous frames of every pair with the
frozen codec (cached once: the clean latents never change), build the action centroids from them
(eq. 11), then train with the CFM loss of eq. 9 on the linear path, conditions c1/c2/c3 of eq. 10
drawn per sample with the appendix schedule, and synthetic training corruptions
(:class:`flowdec.augment.TrainingCorruptor`, the same draw for the current and previous frame;
never the evaluation corruptions). c3's ``z_prev_denoised`` is the model's own no-grad c1
decorruption of the *previous* augmented latent (eq. 14 start, ``--rollout-steps`` Euler steps).

Speed on CPUs: encoding augmented frames costs far more than a U-Net step on 4x32x32 latents, so by
default ``--aug-variants K`` corrupted versions of every pair are encoded once into a latent pool
and training samples (pair, variant) from it with fresh noise, times and conditions each step.
``--aug-variants 0`` corrupts and encodes afresh every step (the faithful setting; use it on a GPU).

AdamW, warm-up then cosine decay from ``--lr`` to ``--lr-min``, optional EMA, gradient clipping.
Every random draw of step s comes from a generator seeded by (seed, s), so ``--resume`` continues
exactly. The output folder is a complete FlowDec model (``FlowDec.from_pretrained(out)``), with
``README.md`` (model card) and ``training.json``; resumable state lives in ``out/train_state``,
with the encoded pool (``latent_pool.safetensors``: 32 KB per pair plus 32 KB per variant at
4x32x32, 590 MB for 6,000 pairs x 2 variants; delete it when the run is done), so that
``--resume`` does not encode again.

Example::

    flowdec train-flow --codec flowdec/pretrained/codec-miniworld-128 --data data/pairs-train \\
        --out runs/flow --epochs 20 --batch-size 32 --seed 0
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import shlex
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from flowdec.actions import AtomicAction
from flowdec.augment import CorruptionConfig, TrainingCorruptor
from flowdec.centroids import ActionCentroids
from flowdec.checkpoint import (
    flatten_optimizer_state,
    load_module_state,
    load_tensors,
    read_json,
    save_module_state,
    save_tensors,
    sha256_file,
    unflatten_optimizer_state,
    write_json,
)
from flowdec.conditions import Condition, build_conditions, condition_weights, sample_conditions
from flowdec.data import FramePair
from flowdec.errors import CheckpointError, ConfigError
from flowdec.filter import FlowDec, FlowDecConfig, generate_latents
from flowdec.path import LOSS_WEIGHTINGS, LinearPath, cfm_loss, loss_weights
from flowdec.training import distributed
from flowdec.training.protocols import (
    PROTOCOLS,
    make_corruptor,
    parse_family_settings,
    with_canonicalisation,
)
from flowdec.velocity import PREDICTIONS, VelocityNet, VelocityNetConfig, count_parameters

STATE_DIR = "train_state"
#: training precisions (:attr:`FlowTrainConfig.precision`)
PRECISIONS: tuple[str, ...] = ("fp32", "bf16")

#: (current (B,3,H,W), previous (B,3,H,W), generator) in [0, 1] -> corrupted pair, same draw.
PairCorruptor = Callable[[torch.Tensor, torch.Tensor, torch.Generator], tuple]


@dataclass(frozen=True)
class FlowTrainConfig:
    """Training hyperparameters (appendix defaults where the paper gives them).

    Attributes:
        epochs: passes over the pairs (the schedule's E); ignored for length if ``steps`` is set.
        steps: total optimizer steps (overrides the length given by ``epochs``).
        batch_size: pairs per step.
        lr, lr_min: AdamW learning rate, cosine-decayed to ``lr_min`` (release: 5e-5 -> 1e-5).
        warmup_steps: linear warm-up steps.
        weight_decay: AdamW weight decay.
        ema_decay: EMA of the weights (0 disables); the exported model uses the EMA weights.
        grad_clip: max gradient norm (0 disables).
        seed: seeds every draw (data order, noise, times, conditions, corruptions).
        rollout_steps: Euler steps of c3's no-grad self-decorruption of the previous frame.
        t_theta: eq. 14 start of that rollout (and of the exported model's inference).
        aug_variants: corrupted variants per pair encoded once into a pool (0: fresh per step).
        val_pairs: pairs held out for the validation metric.
        checkpoint_every: steps between resumable checkpoints (and model exports).
        log_every: steps between log lines in ``training.json``.
        loss_weighting: ``"uniform"`` (eq. 9) or ``"x1"`` (``(1 - t)^2``: the error of the
            implied clean estimate; :func:`flowdec.path.loss_weights`).
        precision: ``"fp32"``, or ``"bf16"`` (autocast of the U-Net's forward passes; weights,
            optimizer, EMA and loss stay float32; for GPUs).
    """

    epochs: int = 20
    steps: int | None = None
    batch_size: int = 32
    lr: float = 5e-5
    lr_min: float = 1e-5
    warmup_steps: int = 100
    weight_decay: float = 0.0
    ema_decay: float = 0.999
    grad_clip: float = 1.0
    seed: int = 0
    rollout_steps: int = 5
    t_theta: float = 0.95
    aug_variants: int = 4
    val_pairs: int = 32
    checkpoint_every: int = 200
    log_every: int = 20
    loss_weighting: str = "uniform"
    precision: str = "fp32"

    def __post_init__(self) -> None:
        if self.epochs < 1:
            raise ConfigError(f"epochs must be >= 1, got {self.epochs}")
        if self.steps is not None and self.steps < 1:
            raise ConfigError(f"steps must be >= 1, got {self.steps}")
        if self.batch_size < 1:
            raise ConfigError(f"batch_size must be >= 1, got {self.batch_size}")
        if not (self.lr > 0 and 0 <= self.lr_min <= self.lr):
            raise ConfigError(f"need lr > 0 and 0 <= lr_min <= lr, got {self.lr}, {self.lr_min}")
        if not 0 <= self.ema_decay < 1:
            raise ConfigError(f"ema_decay must lie in [0, 1), got {self.ema_decay}")
        if self.aug_variants < 0 or self.val_pairs < 0 or self.rollout_steps < 1:
            raise ConfigError("aug_variants and val_pairs must be >= 0, rollout_steps >= 1")
        if self.checkpoint_every < 1 or self.log_every < 1:
            raise ConfigError("checkpoint_every and log_every must be >= 1")
        if self.loss_weighting not in LOSS_WEIGHTINGS:
            raise ConfigError(
                f"loss_weighting must be one of {LOSS_WEIGHTINGS}, got {self.loss_weighting!r}"
            )
        if self.precision not in PRECISIONS:
            raise ConfigError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")


@dataclass
class LatentPairs:
    """Encoded training pairs. Latents (N, C, h, w); pools (N, K, C, h, w) or None.

    ``frames_cur``/``frames_prev`` (N, H, W, 3) uint8 are kept only for fresh augmentation.
    """

    action_ids: torch.Tensor
    z_cur: torch.Tensor
    z_prev: torch.Tensor
    aug_cur: torch.Tensor | None = None
    aug_prev: torch.Tensor | None = None
    frames_cur: torch.Tensor | None = None
    frames_prev: torch.Tensor | None = None
    frame_hw: tuple[int, int] = (0, 0)

    def __len__(self) -> int:
        return int(self.action_ids.shape[0])

    def subset(self, idx: torch.Tensor) -> LatentPairs:
        def pick(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if t is None else t[idx]

        return LatentPairs(
            self.action_ids[idx],
            self.z_cur[idx],
            self.z_prev[idx],
            pick(self.aug_cur),
            pick(self.aug_prev),
            pick(self.frames_cur),
            pick(self.frames_prev),
            self.frame_hw,
        )


@dataclass(frozen=True)
class TrainResult:
    """What :func:`train` did.

    ``losses`` are global-batch losses (the mean over ranks); ``val`` is rank 0's (other ranks
    do not validate); ``stopped_early`` says the time budget ended the run before ``total``
    steps; ``net`` is the trained network (not the EMA) as this rank holds it.
    """

    out_dir: Path
    steps: int
    final_loss: float
    losses: tuple[float, ...]
    wall_s: float
    val: dict
    stopped_early: bool = False
    net: VelocityNet | None = None


def default_corruptor(seed: int = 0, config: CorruptionConfig | None = None) -> PairCorruptor:
    """D1's :class:`flowdec.augment.TrainingCorruptor` as a pair corruptor on [0, 1] tensors."""
    corruptor = TrainingCorruptor(config, seed=seed)

    def corrupt_pair(cur: torch.Tensor, prev: torch.Tensor, gen: torch.Generator):
        return corruptor.corrupt_pair(cur, prev, gen)

    corrupt_pair.runs_on_device = True  # torch ops only: encode_pairs corrupts on the GPU
    return corrupt_pair


def corrupt_on_cpu(corruptor: PairCorruptor) -> PairCorruptor:
    """``corruptor`` without its ``runs_on_device`` mark: always handed CPU tensors."""

    def corrupt_pair(cur: torch.Tensor, prev: torch.Tensor, gen: torch.Generator):
        return corruptor(cur, prev, gen)

    return corrupt_pair


def _to01(frames: torch.Tensor) -> torch.Tensor:
    """uint8 (B, H, W, 3) -> float (B, 3, H, W) in [0, 1]."""
    return frames.permute(0, 3, 1, 2).float() / 255.0


def _step_generator(seed: int, step: int, salt: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed((seed * 1_000_003 + step * 7919 + salt) % (2**63))


@torch.no_grad()
def encode_pairs(
    pairs: Iterable[FramePair],
    codec,
    corruptor: PairCorruptor | None,
    aug_variants: int,
    seed: int = 0,
    max_pairs: int | None = None,
    chunk: int = 32,
    device: str | torch.device = "cpu",
    keep_frames: bool = False,
    progress: bool = True,
    deadline: float | None = None,
) -> LatentPairs:
    """Encode clean latents (and ``aug_variants`` corrupted variants) of ``pairs``, streaming.

    A corruptor with a true ``runs_on_device`` attribute (torch ops only, as
    :func:`default_corruptor`'s) gets the frames on ``device``; others get CPU tensors.
    ``deadline`` (a :func:`time.perf_counter` value): stop reading pairs once it has passed
    (whole chunks; the number encoded is what the model card's ``pairs`` says).
    """
    device = torch.device(device)
    on_device = device.type != "cpu" and bool(getattr(corruptor, "runs_on_device", False))
    ids: list[int] = []
    zc, zp, ac, ap, fc, fp = [], [], [], [], [], []
    hw: tuple[int, int] | None = None
    buf: list[FramePair] = []
    bar = tqdm(total=max_pairs, desc="encode pairs", unit="pair", disable=not progress)

    def flush() -> None:
        nonlocal hw
        if not buf:
            return
        cur = torch.from_numpy(np.stack([p.current for p in buf]))
        prev = torch.from_numpy(np.stack([p.previous for p in buf]))
        if hw is None:
            hw = (cur.shape[1], cur.shape[2])
        elif (cur.shape[1], cur.shape[2]) != hw:
            raise ConfigError(
                f"pairs have frames of {tuple(cur.shape[1:3])} and {hw}: use one size"
            )
        c01, p01 = _to01(cur), _to01(prev)
        if on_device:
            c01, p01 = c01.to(device), p01.to(device)
        zc.append(codec.encode((c01 * 2 - 1).to(device)).float().cpu())
        zp.append(codec.encode((p01 * 2 - 1).to(device)).float().cpu())
        if aug_variants:
            vc, vp = [], []
            for k in range(aug_variants):
                gen = _step_generator(seed, len(ids), salt=1 + k)
                c_aug, p_aug = corruptor(c01, p01, gen)
                vc.append(codec.encode((c_aug.clamp(0, 1) * 2 - 1).to(device)).float().cpu())
                vp.append(codec.encode((p_aug.clamp(0, 1) * 2 - 1).to(device)).float().cpu())
            ac.append(torch.stack(vc, 1))
            ap.append(torch.stack(vp, 1))
        if keep_frames:
            fc.append(cur)
            fp.append(prev)
        ids.extend(p.action.embedding_id for p in buf)
        bar.update(len(buf))
        buf.clear()

    for pair in pairs:
        if max_pairs is not None and len(ids) + len(buf) >= max_pairs:
            break
        if not isinstance(pair, FramePair):
            raise ConfigError(f"training data must yield FramePair, got {type(pair).__name__}")
        if not buf and ids and deadline is not None and time.perf_counter() >= deadline:
            print(f"time budget: encoding stopped after {len(ids)} pairs", file=sys.stderr)
            break
        buf.append(pair)
        if len(buf) >= chunk:
            flush()
    flush()
    bar.close()
    if not ids:
        raise ConfigError("no training pairs were read")
    return LatentPairs(
        action_ids=torch.tensor(ids, dtype=torch.long),
        z_cur=torch.cat(zc),
        z_prev=torch.cat(zp),
        aug_cur=torch.cat(ac) if ac else None,
        aug_prev=torch.cat(ap) if ap else None,
        frames_cur=torch.cat(fc) if fc else None,
        frames_prev=torch.cat(fp) if fp else None,
        frame_hw=hw,
    )


POOL_FILE = "latent_pool.safetensors"


def save_latent_pool(path: str | Path, data: LatentPairs, key: dict) -> None:
    """Cache encoded pairs (all tensors, float latents) with the ``key`` that produced them."""
    tensors = {
        name: getattr(data, name)
        for name in (
            "action_ids",
            "z_cur",
            "z_prev",
            "aug_cur",
            "aug_prev",
            "frames_cur",
            "frames_prev",
        )
        if getattr(data, name) is not None
    }
    meta = {"key": json.dumps(key, sort_keys=True), "frame_hw": json.dumps(list(data.frame_hw))}
    save_tensors(path, tensors, metadata=meta)


def load_latent_pool(path: str | Path, key: dict) -> LatentPairs | None:
    """The cached pool at ``path`` if it was made with ``key`` (same codec, data, settings)."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        return None
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except Exception:  # unreadable cache: encode again
        return None
    if meta.get("key") != json.dumps(key, sort_keys=True):
        return None
    t = load_tensors(path)
    return LatentPairs(**t, frame_hw=tuple(json.loads(meta["frame_hw"])))


def centroids_from_latents(data: LatentPairs) -> ActionCentroids:
    """Eq. 11 from cached clean latents: per action, stats of z_prev - z_cur."""
    cents = ActionCentroids(shape=tuple(data.z_cur.shape[1:]))
    for action in AtomicAction:
        mask = data.action_ids == action.embedding_id
        if bool(mask.any()):
            cents.update(action, data.z_prev[mask] - data.z_cur[mask])
    return cents


def lr_at(step: int, total: int, cfg: FlowTrainConfig) -> float:
    """Linear warm-up, then cosine decay from cfg.lr to cfg.lr_min at ``total``."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    p = min(1.0, (step - cfg.warmup_steps) / max(1, total - cfg.warmup_steps))
    return cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1 + math.cos(math.pi * p))


class _Ema:
    def __init__(self, net: torch.nn.Module, decay: float):
        self.decay = decay
        self.shadow = {k: v.detach().clone() for k, v in net.state_dict().items()}

    @torch.no_grad()
    def update(self, net: torch.nn.Module, step: int) -> None:
        d = min(self.decay, (1 + step) / (10 + step))
        for k, v in net.state_dict().items():
            if v.dtype.is_floating_point:
                self.shadow[k].mul_(d).add_(v.detach(), alpha=1 - d)
            else:
                self.shadow[k].copy_(v)

    def copy_to(self, net: torch.nn.Module) -> None:
        net.load_state_dict(self.shadow)


def _augmented_latents(
    data: LatentPairs, idx: torch.Tensor, gen: torch.Generator, codec, corruptor, device
) -> tuple[torch.Tensor, torch.Tensor]:
    if data.aug_cur is not None:
        k = torch.randint(data.aug_cur.shape[1], (idx.shape[0],), generator=gen)
        return data.aug_cur[idx, k].to(device), data.aug_prev[idx, k].to(device)
    c01, p01 = _to01(data.frames_cur[idx]), _to01(data.frames_prev[idx])
    if getattr(corruptor, "runs_on_device", False):
        c01, p01 = c01.to(device), p01.to(device)
    c_aug, p_aug = corruptor(c01, p01, gen)
    with torch.no_grad():
        zc = codec.encode((c_aug.clamp(0, 1) * 2 - 1).to(device)).float()
        zp = codec.encode((p_aug.clamp(0, 1) * 2 - 1).to(device)).float()
    return zc, zp


@torch.no_grad()
def _with_fixed_variant(val: LatentPairs, codec, corruptor, seed: int, device) -> LatentPairs:
    """``val`` with one seeded corrupted variant encoded (pools (N, 1, C, h, w)).

    Fresh-augmentation runs keep no pool, so the validation metric needs a draw of its own that
    stays the same across steps and resumes.
    """
    gen = _step_generator(seed, -1, salt=99)
    c_aug, p_aug = corruptor(_to01(val.frames_cur), _to01(val.frames_prev), gen)
    zc = codec.encode((c_aug.clamp(0, 1) * 2 - 1).to(device)).float().cpu()
    zp = codec.encode((p_aug.clamp(0, 1) * 2 - 1).to(device)).float().cpu()
    return dataclasses.replace(val, aug_cur=zc.unsqueeze(1), aug_prev=zp.unsqueeze(1))


def train_step_loss(
    net: VelocityNet,
    z1: torch.Tensor,
    z_prev_gt: torch.Tensor,
    z_cur_aug: torch.Tensor,
    z_prev_aug: torch.Tensor,
    action_ids: torch.Tensor,
    progress: float,
    gen: torch.Generator,
    cfg: FlowTrainConfig,
    rollout_net: VelocityNet | None = None,
) -> tuple[torch.Tensor, dict]:
    """The eq. 9 loss of one batch under the schedule's conditions (latents (B, C, h, w)).

    ``net`` makes the trained forward pass (a ``DistributedDataParallel`` wrapper under DDP);
    ``rollout_net`` (default ``net``) the no-grad c3 rollout: the bare module, so that a rank's
    rollouts, whose number varies between ranks, call no collective.
    """
    device = z1.device
    rollout_net = net if rollout_net is None else rollout_net
    autocast = torch.autocast(device.type, torch.bfloat16, enabled=cfg.precision == "bf16")
    b = z1.shape[0]
    kinds = sample_conditions(b, progress, gen)
    z_prev_den = None
    is3 = (kinds == Condition.C3).nonzero().flatten()
    if is3.numel():
        # the model's own decorruption of the PREVIOUS augmented frame, with c1 (no grad)
        was_training = rollout_net.training
        rollout_net.eval()
        with torch.no_grad(), autocast:
            noise = torch.randn(z_prev_aug[is3].shape, generator=gen).to(device)
            zeros = torch.zeros(is3.numel(), dtype=torch.long, device=device)
            den = generate_latents(
                rollout_net,
                z_prev_aug[is3.to(device)],
                None,
                zeros,
                noise,
                cfg.t_theta,
                cfg.rollout_steps,
            )
        rollout_net.train(was_training)
        z_prev_den = z_prev_gt.clone()
        z_prev_den[is3.to(device)] = den.to(z_prev_den.dtype)
    cond = build_conditions(kinds, z_cur_aug, z_prev_aug, z_prev_gt, action_ids, z_prev_den)
    z0 = torch.randn(z1.shape, generator=gen).to(device)
    t = torch.rand(b, generator=gen).to(device)
    ps = LinearPath().sample(z0, z1, t)
    with autocast:
        v = net(ps.z_t, ps.t, cond.z_cur, cond.diff, cond.action_ids)
    loss = cfm_loss(v.float(), ps.target, loss_weights(ps.t, cfg.loss_weighting))
    counts = {f"c{k}": int((kinds == k).sum()) for k in (1, 2, 3)}
    return loss, counts


@torch.no_grad()
def validate(net: VelocityNet, val: LatentPairs, cfg: FlowTrainConfig, steps: int = 5) -> dict:
    """Latent MSE to the clean latent: corrupted input vs c1 decorruption (seeded, variant 0)."""
    if val is None or len(val) == 0 or val.aug_cur is None:
        return {}
    was = net.training
    net.eval()
    device = next(net.parameters()).device
    zc_aug = val.aug_cur[:, 0].to(device)
    gen = torch.Generator().manual_seed(12345)
    noise = torch.randn(zc_aug.shape, generator=gen).to(device)
    zeros = torch.zeros(len(val), dtype=torch.long, device=device)
    out = generate_latents(net, zc_aug, None, zeros, noise, cfg.t_theta, steps).float().cpu()
    net.train(was)
    return {
        "val_mse_input": float(((val.aug_cur[:, 0] - val.z_cur) ** 2).mean()),
        "val_mse_c1": float(((out - val.z_cur) ** 2).mean()),
        "val_pairs": len(val),
        "val_steps": steps,
    }


def _hardware(device: torch.device) -> str:
    if device.type == "cuda":
        return f"CUDA {torch.cuda.get_device_name(device)}"
    return f"CPU {platform.processor() or platform.machine()}, {torch.get_num_threads()} threads"


def _git_commit() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            cwd=Path(__file__).resolve().parent,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def _save_state(out: Path, net, ema, opt, step: int, info: dict) -> None:
    sd = out / STATE_DIR
    sd.mkdir(parents=True, exist_ok=True)
    save_module_state(net, sd / "net.safetensors")
    if ema is not None:
        save_tensors(sd / "ema.safetensors", ema.shadow)
    tensors, skeleton = flatten_optimizer_state(opt.state_dict())
    save_tensors(sd / "optimizer.safetensors", tensors)
    write_json(sd / "state.json", {"step": step, "optimizer": skeleton, **info})


def _load_state(out: Path, net, ema, opt) -> dict:
    sd = out / STATE_DIR
    meta = read_json(sd / "state.json")
    load_module_state(net, sd / "net.safetensors")
    if ema is not None:
        ema.shadow = load_tensors(
            sd / "ema.safetensors", {k: tuple(v.shape) for k, v in ema.shadow.items()}
        )
    tensors = load_tensors(sd / "optimizer.safetensors")
    try:
        opt.load_state_dict(unflatten_optimizer_state(tensors, meta["optimizer"]))
    except (ValueError, KeyError, RuntimeError) as err:
        raise CheckpointError(
            f"{sd / 'optimizer.safetensors'} does not fit the model: {err}"
        ) from None
    return meta


def export_model(
    out: Path,
    codec,
    net: VelocityNet,
    centroids: ActionCentroids,
    ema,
    card: dict,
    infer_steps: int = 20,
) -> None:
    """Write the FlowDec model folder (EMA weights if any), README.md and training.json."""
    export_net = VelocityNet(net.config)  # a CPU copy: the training net stays where it is
    if ema is not None:
        ema.copy_to(export_net)
    else:
        export_net.load_state_dict(net.state_dict())
    fd = FlowDec(
        codec,
        export_net,
        centroids,
        FlowDecConfig(
            t_theta=card["config"]["t_theta"],
            steps=infer_steps,
            canonicalise=(card.get("corruptions") or {}).get("canonicalise", "none"),
        ),
    )
    fd.save_pretrained(out, extra={"training": {k: card[k] for k in ("steps", "pairs", "wall_s")}})
    codec.to(next(net.parameters()).device)
    write_json(out / "training.json", card)
    (out / "README.md").write_text(model_card_text(card))


def model_card_text(card: dict) -> str:
    cfg = card["config"]
    val = card.get("val", {})
    lines = [
        "# FlowDec velocity network (model card)",
        "",
        "Latent conditional flow matching decorruptor (paper section 3), trained by "
        "`flowdec train-flow`.",
        "",
        f"- command: `{card['command']}`",
        f"- data: {card['pairs']} pairs from {card['data']} "
        f"(frames {card['frame_hw'][0]}x{card['frame_hw'][1]}, actions {card['action_counts']})",
        f"- validation: {card['val_pairs']} held-out pairs",
        f"- steps: {card['steps']} of {card['total_steps']} (batch {cfg['batch_size']}, "
        f"{card['epochs_done']:.2f} epochs of schedule E={card['epochs']})",
        f"- wall time: {card['wall_s']:.0f} s on {card['hardware']}",
        f"- lr {cfg['lr']} -> {cfg['lr_min']} cosine, warm-up {cfg['warmup_steps']}, EMA "
        f"{cfg['ema_decay']}, grad clip {cfg['grad_clip']}, aug variants {cfg['aug_variants']}, "
        f"rollout steps {cfg['rollout_steps']}, loss weighting "
        f"{cfg.get('loss_weighting', 'uniform')}, seed {cfg['seed']}",
        f"- velocity net: {card['net_params']} parameters, {card['net_config']}",
        f"- codec: {card['codec']}",
        f"- final loss (mean of last {card['loss_window']} steps): {card['final_loss']:.4f}",
    ]
    corruptions = card.get("corruptions")
    if corruptions and "protocol" in corruptions:
        lines.append(
            f"- protocol: **{corruptions['protocol']}** (`flowdec.training.protocols`); training "
            f"corruption branches: {', '.join(corruptions['branches'])}"
        )
        lines.append(f"- training corruption settings: {corruptions['config']}")
    elif corruptions:  # cards written before protocols existed: the held-out recipe
        lines.append(f"- training corruptions (`flowdec.augment.CorruptionConfig`): {corruptions}")
    if val:
        lines.append(
            f"- held-out latent MSE to clean: corrupted input {val.get('val_mse_input', 0):.4f}, "
            f"c1 decorruption ({val.get('val_steps')} steps) {val.get('val_mse_c1', 0):.4f}"
        )
    runs = card.get("runs", [])
    if len(runs) > 1:  # a resumed run: say how the model grew
        lines += ["", "Runs (one per invocation, resumed from the previous one's state):"]
        lines += [
            f"- steps {r['steps'][0]}-{r['steps'][1]} (schedule of {r['total_steps']}): "
            f"`{r['command']}`, {r['wall_s']:.0f} s on {r['hardware']}"
            for r in runs
        ]
    lines += ["", f"git commit {card.get('git', '')}; written {card['written']}", ""]
    return "\n".join(lines)


def train(
    codec,
    data: LatentPairs,
    out_dir: str | Path,
    cfg: FlowTrainConfig,
    net_config: VelocityNetConfig | None = None,
    corruptor: PairCorruptor | None = None,
    resume: bool = False,
    device: str | torch.device = "cpu",
    command: str = "",
    data_name: str = "",
    progress: bool = True,
    infer_steps: int = 20,
    init: str | Path | None = None,
    corruptions: dict | None = None,
    deadline: float | None = None,
) -> TrainResult:
    """Train on encoded ``data`` and write a FlowDec model folder to ``out_dir``.

    ``init``: a FlowDec model folder whose velocity weights start the run (same net config).
    ``corruptions``: the training corruptions' settings, recorded in the model card.
    ``deadline`` (a :func:`time.perf_counter` value): take no step that would end after it;
    the run then writes its checkpoint and model folder (``stopped_early``) and a later
    ``resume`` goes on from there.

    Under an initialised ``torch.distributed`` process group (``torchrun``, see
    :mod:`flowdec.training.distributed`) every rank calls this with the same arguments: each
    step's global batch is split by rank, gradients are averaged, rank 0 writes the files.
    """
    device = torch.device(device)
    ctx = distributed.current(device)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if data.aug_cur is None and (data.frames_cur is None or corruptor is None):
        raise ConfigError("fresh augmentation (aug_variants 0) needs the frames and a corruptor")
    if cfg.batch_size % ctx.world_size:
        raise ConfigError(
            f"batch_size {cfg.batch_size} must be a multiple of the {ctx.world_size} ranks "
            "(each rank trains on its share of the global batch)"
        )
    data = _same_pairs_on_every_rank(data, ctx)
    n_total = len(data)
    n_val = min(cfg.val_pairs, n_total // 5)
    perm0 = torch.randperm(n_total, generator=torch.Generator().manual_seed(cfg.seed))
    val = data.subset(perm0[:n_val]) if n_val else None
    train_data = data.subset(perm0[n_val:])
    n = len(train_data)
    if ctx.active and n < cfg.batch_size:
        raise ConfigError(f"{n} training pairs < batch_size {cfg.batch_size} under DDP")
    spe = max(1, math.ceil(n / cfg.batch_size))
    total = cfg.steps if cfg.steps is not None else cfg.epochs * spe
    epochs = cfg.epochs if cfg.steps is None else max(1, math.ceil(total / spe))

    net_config = net_config or VelocityNetConfig(latent_channels=int(data.z_cur.shape[1]))
    if net_config.latent_channels != data.z_cur.shape[1]:
        raise ConfigError(
            f"net has {net_config.latent_channels} latent channels, data {data.z_cur.shape[1]}"
        )
    net = VelocityNet(net_config, seed=cfg.seed)
    if init is not None:  # warm start (fresh optimizer and schedule), e.g. from another codec's run
        load_module_state(net, Path(init) / "velocity.safetensors")
    net.to(device).train()
    codec.to(device).eval()
    for p in codec.parameters():
        p.requires_grad_(False)
    if not ctx.is_main:
        val = None  # rank 0 validates
    if val is not None and val.aug_cur is None:  # fresh augmentation: fix one draw to judge by
        val = _with_fixed_variant(val, codec, corruptor, cfg.seed, device)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    ema = _Ema(net, cfg.ema_decay) if cfg.ema_decay > 0 else None
    centroids = centroids_from_latents(data)  # algorithm 1: centroids from all clean pairs

    step, losses, log, wall_before = 0, [], [], 0.0
    earlier_runs: list[dict] = []  # one entry per invocation: a resumed model says how it grew
    has_state = (out / STATE_DIR / "state.json").is_file()
    if distributed.all_gather_object(has_state, ctx) != [has_state] * ctx.world_size:
        raise CheckpointError(
            f"{out / STATE_DIR}: not every rank sees the same train state; --resume under "
            "torchrun needs the output folder on a filesystem all ranks share"
        )
    if resume and has_state:
        meta = _load_state(out, net, ema, opt)
        saved = meta.get("net_config")
        if saved is None or VelocityNetConfig.from_dict(saved) != net_config:
            raise CheckpointError(f"{out / STATE_DIR}: net config differs from this run's")
        step, losses, log = meta["step"], meta.get("losses", []), meta.get("log", [])
        wall_before = meta.get("wall_s", 0.0)
        earlier_runs = meta.get("runs", [])
    elif resume and ctx.is_main:
        print(f"no state in {out / STATE_DIR}; starting fresh", file=sys.stderr)
    model = distributed.wrap(net, ctx)  # DDP broadcasts rank 0's weights; `net` stays the module

    t_start = time.perf_counter()
    first_step = step

    def hardware() -> str:
        one = _hardware(device)
        return one if not ctx.active else f"{ctx.world_size} ranks ({ctx.backend}) x {one}"

    def runs_so_far() -> list[dict]:
        this = {
            "command": command,
            "steps": [first_step, step],
            "total_steps": total,
            "wall_s": round(time.perf_counter() - t_start, 1),
            "hardware": hardware(),
            "world_size": ctx.world_size,
            "git": _git_commit(),
        }
        if stopped_early:
            this["stopped_by_time_budget"] = True
        return [*earlier_runs, this]

    action_counts = {a.name: int((data.action_ids == a.embedding_id).sum()) for a in AtomicAction}
    action_counts = {k: v for k, v in action_counts.items() if v}

    def card(val_metrics: dict) -> dict:
        window = min(len(losses), 50)
        return {
            "command": command,
            "data": data_name,
            "pairs": n_total,
            "val_pairs": n_val,
            "frame_hw": list(data.frame_hw),
            "action_counts": action_counts,
            "steps": step,
            "total_steps": total,
            "epochs": epochs,
            "epochs_done": step / spe,
            "wall_s": wall_before + time.perf_counter() - t_start,
            "hardware": hardware(),
            "world_size": ctx.world_size,
            "config": dataclasses.asdict(cfg),
            "net_config": net_config.to_dict(),
            "net_params": count_parameters(net),
            "codec": getattr(codec, "config", None).to_dict()
            if hasattr(getattr(codec, "config", None), "to_dict")
            else str(type(codec)),
            "final_loss": float(np.mean(losses[-window:])) if window else float("nan"),
            "loss_window": window,
            "val": val_metrics,
            "log": log,
            "git": _git_commit(),
            "written": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
            "init": str(init) if init else None,
            "corruptions": corruptions,
            "runs": runs_so_far(),
        }

    checkpoint_s: list[float] = []  # how long each checkpoint took (the deadline keeps room)
    step_s: list[float] = []  # wall time of recent steps without a checkpoint
    last_checkpoint = -1

    def checkpoint() -> dict:
        """Validate (rank 0), save the train state and export the model; the val metrics."""
        nonlocal last_checkpoint
        t0 = time.perf_counter()
        last_checkpoint = step
        val_metrics = validate(net, val, cfg)
        if val_metrics:
            log.append({"step": step, **val_metrics})
            bar.write(f"step {step}: loss {np.mean(losses[-50:]):.4f} val {val_metrics}")
        if ctx.active:  # cheap insurance: every rank must hold the same weights
            distributed.check_in_sync(net, ctx)
        if ctx.is_main:
            info = {
                "net_config": net_config.to_dict(),
                "losses": losses[-2000:],
                "log": log,
                "wall_s": wall_before + time.perf_counter() - t_start,
                "runs": runs_so_far(),
            }
            _save_state(out, net, ema, opt, step, info)
            export_model(out, codec, net, centroids, ema, card(val_metrics), infer_steps)
        checkpoint_s.append(time.perf_counter() - t0)
        return val_metrics

    def out_of_time(checkpoint_due: bool = False) -> bool:
        """Would one more step (after the checkpoint now due, if any) plus the final
        checkpoint end after the deadline? Rank 0's clock decides, so every rank stops at the
        same step."""
        if deadline is None or not ctx.is_main:
            return False
        one_step = float(np.median(step_s[-20:])) if step_s else 0.0
        one_checkpoint = max(checkpoint_s, default=_FIRST_CHECKPOINT_RESERVE_S)
        reserve = (1 + checkpoint_due) * one_checkpoint + 2 * one_step
        return time.perf_counter() + reserve >= deadline

    stopped_early = False
    bar = tqdm(
        total=total,
        initial=step,
        desc="train-flow",
        unit="step",
        disable=not progress or not ctx.is_main,
    )
    val_metrics: dict = {}
    stop_now = out_of_time()  # rank 0's verdict travels with each step's loss reduction
    if ctx.active:
        stop_now = distributed.all_reduce_sum([float(stop_now)], ctx)[0] > 0
    while step < total:
        if stop_now:
            stopped_early = True
            break
        t_step = time.perf_counter()
        epoch = step // spe
        perm = torch.randperm(n, generator=torch.Generator().manual_seed(cfg.seed + 101 * epoch))
        pos = (step % spe) * cfg.batch_size
        idx = perm[pos : pos + cfg.batch_size]
        if idx.numel() < cfg.batch_size:  # last partial batch: top up from the epoch start
            idx = torch.cat([idx, perm[: cfg.batch_size - idx.numel()]])[: min(cfg.batch_size, n)]
        idx = distributed.shard(idx, ctx)  # this rank's share of the global batch
        gen = distributed.step_generator(cfg.seed, step, ctx.rank)
        for group in opt.param_groups:
            group["lr"] = lr_at(step, total, cfg)
        z_cur_aug, z_prev_aug = _augmented_latents(train_data, idx, gen, codec, corruptor, device)
        progress_e = min(epoch, epochs - 1) / epochs
        loss, counts = train_step_loss(
            model,
            train_data.z_cur[idx].to(device),
            train_data.z_prev[idx].to(device),
            z_cur_aug,
            z_prev_aug,
            train_data.action_ids[idx].to(device),
            progress_e,
            gen,
            cfg,
            rollout_net=net,
        )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = None
        if cfg.grad_clip > 0:
            gnorm = float(torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip))
        opt.step()
        if ema is not None:
            ema.update(net, step)
        step += 1
        loss_value = float(loss.detach())
        step_s.append(time.perf_counter() - t_step)
        stop_now = out_of_time(checkpoint_due=step % cfg.checkpoint_every == 0)
        if ctx.active:  # the global batch's loss and condition counts, and rank 0's verdict
            sums = distributed.all_reduce_sum([loss_value, float(stop_now), *counts.values()], ctx)
            loss_value, stop_now = sums[0] / ctx.world_size, sums[1] > 0
            counts = {k: int(round(v)) for k, v in zip(counts, sums[2:], strict=True)}
        losses.append(loss_value)
        bar.update(1)
        bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}", lr=f"{opt.param_groups[0]['lr']:.1e}")
        if step % cfg.log_every == 0 or step == total:
            w = condition_weights(progress_e)
            log.append(
                {
                    "step": step,
                    "loss": float(np.mean(losses[-cfg.log_every :])),
                    "lr": opt.param_groups[0]["lr"],
                    "grad_norm": gnorm,
                    "epoch": epoch,
                    "wall_s": round(wall_before + time.perf_counter() - t_start, 3),
                    "weights": [round(x, 4) for x in w],
                    **counts,
                }
            )
        if step % cfg.checkpoint_every == 0 or step == total:
            val_metrics = checkpoint()
    bar.close()
    if stopped_early and ctx.is_main:
        print(f"time budget reached: stopped at step {step} of {total}", file=sys.stderr)
    if last_checkpoint != step:  # stopped early, or resumed a finished run
        # rank 0's view of the folder decides (another rank may look before rank 0 has written)
        missing = distributed.broadcast_object(not (out / "flowdec_config.json").is_file(), ctx)
        if stopped_early or missing:
            val_metrics = checkpoint()
    if ctx.active:
        torch.distributed.barrier()  # the files exist before any rank returns
    wall = wall_before + time.perf_counter() - t_start
    return TrainResult(
        out,
        step,
        float(np.mean(losses[-50:])) if losses else float("nan"),
        tuple(losses),
        wall,
        val_metrics,
        stopped_early,
        net,
    )


#: room kept before a deadline for the final checkpoint until one has been timed (seconds)
_FIRST_CHECKPOINT_RESERVE_S = 10.0


def _same_pairs_on_every_rank(data: LatentPairs, ctx: distributed.DistContext) -> LatentPairs:
    """Under DDP every rank must hold the same pairs: cut to the shortest rank's (an encode cut
    by a deadline) and check the action sequences agree."""
    if not ctx.active:
        return data
    n = distributed.all_reduce_min(len(data), ctx)
    if n < len(data):
        data = data.subset(torch.arange(n))
    ids = data.action_ids.to(torch.int64)
    mark = int((ids * (torch.arange(len(ids)) % 9973 + 1)).sum())
    if len(set(distributed.all_gather_object((n, mark), ctx))) > 1:
        raise ConfigError("ranks read different training pairs: give every rank the same --data")
    return data


# ---- command line ------------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    from flowdec.argtypes import (
        device_or_auto,
        existing_dir,
        nonnegative_float,
        nonnegative_int,
        positive_float,
        positive_int,
        unit_interval,
    )

    def channels(text: str) -> str:
        try:
            values = [int(c) for c in text.split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a comma list of ints: {text!r}") from None
        if not values or min(values) < 1:
            raise argparse.ArgumentTypeError(f"must be positive channel counts: {text!r}")
        return text

    p.add_argument(
        "--codec", type=existing_dir, default=None, help="LatentCodec folder (None: the shipped)"
    )
    p.add_argument(
        "--data",
        action="append",
        type=existing_dir,
        required=True,
        help="collected pairs folder (evaluation.collect.iter_pairs; repeatable)",
    )
    p.add_argument("--out", required=True, help="output model folder")
    p.add_argument("--max-pairs", type=positive_int, default=None, help="cap on pairs read")
    p.add_argument("--epochs", type=positive_int, default=20, help="passes over the pairs")
    p.add_argument(
        "--steps", type=positive_int, default=None, help="total steps (overrides --epochs)"
    )
    p.add_argument("--batch-size", type=positive_int, default=32, help="pairs per step")
    p.add_argument("--lr", type=positive_float, default=5e-5, help="peak learning rate")
    p.add_argument("--lr-min", type=nonnegative_float, default=1e-5, help="final learning rate")
    p.add_argument("--warmup-steps", type=nonnegative_int, default=100, help="warm-up steps")
    p.add_argument("--weight-decay", type=nonnegative_float, default=0.0, help="AdamW decay")
    p.add_argument("--ema", type=unit_interval, default=0.999, help="EMA decay (0 disables)")
    p.add_argument("--grad-clip", type=positive_float, default=1.0, help="gradient norm cap")
    p.add_argument("--seed", type=int, default=0, help="seeds the model, data and noise")
    p.add_argument(
        "--rollout-steps", type=positive_int, default=5, help="Euler steps of the c3 rollout"
    )
    p.add_argument(
        "--t-theta", type=unit_interval, default=0.95, help="eq. 14's start point weight"
    )
    p.add_argument(
        "--aug-variants",
        type=nonnegative_int,
        default=4,
        help="corrupted variants per pair encoded once (0: fresh every step)",
    )
    p.add_argument("--val-pairs", type=nonnegative_int, default=32, help="held-out pairs")
    p.add_argument(
        "--checkpoint-every", type=positive_int, default=200, help="steps between checkpoints"
    )
    p.add_argument("--log-every", type=positive_int, default=20, help="steps between log lines")
    p.add_argument(
        "--channels",
        type=channels,
        default=",".join(str(c) for c in VelocityNetConfig().block_out_channels),
        help="U-Net block_out_channels (default: VelocityNetConfig's)",
    )
    p.add_argument(
        "--layers-per-block", type=positive_int, default=1, help="U-Net layers per block"
    )
    p.add_argument("--no-attention", action="store_true", help="a U-Net without attention")
    p.add_argument(
        "--prediction",
        choices=PREDICTIONS,
        default="velocity",
        help="what the U-Net outputs: the velocity, or a residual x1 - z_cur (VelocityNetConfig)",
    )
    p.add_argument(
        "--loss-weighting",
        choices=LOSS_WEIGHTINGS,
        default="uniform",
        help="uniform: eq. 9; x1: weight (1 - t)^2, the error of the implied clean estimate",
    )
    p.add_argument(
        "--infer-steps", type=positive_int, default=20, help="Euler steps saved in the config"
    )
    p.add_argument("--device", type=device_or_auto, default="auto", help="cpu, cuda or auto")
    p.add_argument("--threads", type=positive_int, default=None, help="torch CPU threads")
    add_scale_arguments(p)
    p.add_argument("--resume", action="store_true", help="continue from OUT/train_state")
    p.add_argument(
        "--init",
        type=existing_dir,
        default=None,
        help="FlowDec model folder to warm-start the U-Net",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--fractal-kinds",
        nargs="+",
        default=list(CorruptionConfig.fractal_kinds),
        help="families of PixMix's mixing pictures (ifs, julia)",
    )
    p.add_argument(
        "--num-fractals",
        type=positive_int,
        default=CorruptionConfig.num_fractals,
        help="PixMix pictures",
    )
    p.add_argument(
        "--protocol",
        choices=PROTOCOLS,
        default="held-out",
        help="training corruptions: held-out (the paper's: never an evaluation family) or "
        "family-aware (our own models of haze, snow, noise, compression, photometric loss, blur)",
    )
    p.add_argument(
        "--family-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="family-aware only: a FamilyCorruptionConfig field to change, e.g. p_snow=0.2 or "
        "snow_veil=0,0.8 (repeat for several); the model card records the whole config",
    )
    p.add_argument(
        "--canonicalise",
        choices=["none", "contrast"],
        default="none",
        help="photometric canonicalisation of the corrupted frames before encoding "
        "(flowdec.canonical); the exported model applies it at inference too",
    )


def add_scale_arguments(p: argparse.ArgumentParser) -> None:
    """Options for GPUs, clusters and time-limited jobs (see ``docs/training.md``)."""
    from flowdec.argtypes import positive_float

    p.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="fp32",
        help="bf16: autocast the U-Net's passes (GPUs); weights and optimizer stay float32",
    )
    p.add_argument(
        "--augment-on",
        choices=("device", "cpu"),
        default="device",
        help="where encoding corrupts frames: on --device when the protocol's corruptor is "
        "torch-only (both built-in ones are), or always on the CPU",
    )
    p.add_argument(
        "--time-budget-s",
        type=positive_float,
        default=None,
        help="seconds this invocation may take: encoding stops at half of it, training takes "
        "no step that would leave too little for the final checkpoint; --resume goes on",
    )


def _iter_all(dirs: list[str], seed: int, max_pairs: int | None = None) -> Iterable[FramePair]:
    """Pairs of every collection in ``dirs``, shuffled by ``seed``.

    With ``max_pairs`` below the collections' size, each pair is kept with probability
    ~1.1 max_pairs / total, so a subset spans every shard (scene) instead of the first few.
    """
    from evaluation.collect import iter_pairs, read_manifest

    for d in dirs:
        if not Path(d).is_dir():
            raise ConfigError(f"--data {d} is not a folder")
    total = sum(int(read_manifest(d).get("pairs", 0)) for d in dirs)
    keep = 1.0 if not max_pairs or total <= max_pairs else min(1.0, 1.1 * max_pairs / total)
    rng = np.random.default_rng(seed)
    for i, d in enumerate(dirs):
        for pair in iter_pairs(d, seed=seed + i):
            if keep >= 1.0 or rng.random() < keep:
                yield pair


resolve_device = distributed.resolve_device
#: share of ``--time-budget-s`` that encoding the pool may take (the rest is for training)
ENCODE_SHARE = 0.5


def run(args: argparse.Namespace) -> int:
    from flowdec.codec import DEFAULT_CODEC_DIR, LatentCodec

    t_run = time.perf_counter()  # --time-budget-s counts from here
    if args.threads:
        torch.set_num_threads(args.threads)
    ctx = distributed.setup(args.device)  # torchrun's process group, or one process
    device = ctx.device
    budget = getattr(args, "time_budget_s", None)
    deadline = None if budget is None else t_run + budget
    cfg = FlowTrainConfig(
        epochs=args.epochs,
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        lr_min=args.lr_min,
        warmup_steps=args.warmup_steps,
        weight_decay=args.weight_decay,
        ema_decay=args.ema,
        grad_clip=args.grad_clip,
        seed=args.seed,
        rollout_steps=args.rollout_steps,
        t_theta=args.t_theta,
        aug_variants=args.aug_variants,
        val_pairs=args.val_pairs,
        checkpoint_every=args.checkpoint_every,
        log_every=args.log_every,
        loss_weighting=args.loss_weighting,
        precision=getattr(args, "precision", "fp32"),
    )
    codec = LatentCodec.from_pretrained(args.codec or DEFAULT_CODEC_DIR, device=device)
    net_config = VelocityNetConfig(
        latent_channels=codec.latent_channels,
        block_out_channels=tuple(int(c) for c in args.channels.split(",")),
        layers_per_block=args.layers_per_block,
        attention=not args.no_attention,
        prediction=args.prediction,
    )
    corruption_config = CorruptionConfig(
        num_fractals=args.num_fractals, fractal_kinds=tuple(args.fractal_kinds)
    )
    family = parse_family_settings(getattr(args, "family_set", None))
    corruptor, corruptions = make_corruptor(
        args.protocol, args.seed, corruption_config, family=family
    )
    canonicalise = getattr(args, "canonicalise", "none")
    corruptor = with_canonicalisation(corruptor, canonicalise)
    if getattr(args, "augment_on", "device") == "cpu":
        corruptor = corrupt_on_cpu(corruptor)
    # the encoded pool is cached beside the train state, so --resume does not encode again
    pool_key = {
        "codec_sha256": sha256_file(Path(args.codec or DEFAULT_CODEC_DIR) / "codec.safetensors"),
        "data": [str(d) for d in args.data],
        "max_pairs": args.max_pairs,
        "aug_variants": cfg.aug_variants,
        "seed": args.seed,
        "corruptions": corruption_config.to_dict(),
        **({} if args.protocol == "held-out" else {"protocol": corruptions}),
        **({} if canonicalise == "none" else {"canonicalise": canonicalise}),
    }
    if canonicalise != "none":  # the model card and the exported config record it
        corruptions = {**corruptions, "canonicalise": canonicalise}
    pool_path = Path(args.out) / STATE_DIR / POOL_FILE
    data = load_latent_pool(pool_path, pool_key) if args.resume else None
    if data is None:
        data = encode_pairs(
            _iter_all(args.data, args.seed, args.max_pairs),
            codec,
            corruptor,
            cfg.aug_variants,
            seed=args.seed,
            max_pairs=args.max_pairs,
            device=device,
            keep_frames=cfg.aug_variants == 0,
            progress=not args.no_progress and ctx.is_main,
            deadline=None if budget is None else t_run + ENCODE_SHARE * budget,
        )
        if ctx.is_main:
            pool_path.parent.mkdir(parents=True, exist_ok=True)
            save_latent_pool(pool_path, data, pool_key)
    else:
        print(f"encoded pairs read from {pool_path}", file=sys.stderr)
    command = (
        "flowdec train-flow " + " ".join(shlex.quote(a) for a in sys.argv[2:])
        if len(sys.argv) > 1 and sys.argv[1] == "train-flow"
        else "flowdec train-flow (API)"
    )
    result = train(
        codec,
        data,
        args.out,
        cfg,
        net_config,
        corruptor,
        resume=args.resume,
        device=device,
        deadline=deadline,
        command=command,
        data_name=", ".join(args.data),
        progress=not args.no_progress,
        infer_steps=args.infer_steps,
        init=args.init,
        corruptions=corruptions,
    )
    distributed.cleanup(ctx)
    if not ctx.is_main:
        return 0
    print(
        json.dumps(
            {
                "out": str(result.out_dir),
                "steps": result.steps,
                "final_loss": result.final_loss,
                "wall_s": round(result.wall_s, 1),
                "val": result.val,
                "stopped_early": result.stopped_early,
                "world_size": ctx.world_size,
            }
        )
    )
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    parser = argparse.ArgumentParser(prog="flowdec train-flow")
    add_arguments(parser)
    raise SystemExit(run(parser.parse_args()))
