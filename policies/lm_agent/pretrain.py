"""Pre-training of the frame encoder on landmark views: ``python -m policies.lm_agent.pretrain``.

NaVid's frame encoder comes pre-trained (EVA-CLIP); ours is trained here, on the clean frames an
imitation run collected: from one frame, a linear probe on the encoder's pooled features
predicts, for every landmark name, whether it is in view, in which third of the image and how far
(:mod:`policies.lm_agent.views`, privileged labels from the world's geometry and depth). A
behaviour-cloning loss alone grounds the encoder far more slowly: its labels are few per frame
and ambiguous. Frames are flipped left-right at random (bearing labels mirrored).

Output: ``vision.safetensors`` (the encoder's convolution weights) and ``vision.json`` (their
shape, the command, data, steps, wall time, held-out accuracy). ``python -m
policies.lm_agent.train --vision-init DIR`` starts from them.
"""

from __future__ import annotations

import argparse
import json
import platform
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn
from tqdm import tqdm

from flowdec.errors import CheckpointError, ConfigError
from policies.lm_agent.config import LMAgentConfig
from policies.lm_agent.dataset import load_shard
from policies.lm_agent.views import NUM_VIEW_CLASSES, mirror_views, object_names
from policies.lm_agent.vision import FrameEncoder, frames_to_tensor

VISION_WEIGHTS = "vision.safetensors"
VISION_INFO = "vision.json"


class ViewProbe(nn.Module):
    """Linear read-out: (N, C, g, g) pooled features -> (N, K, NUM_VIEW_CLASSES) logits, g the
    current-frame token grid (what the language model will see of the frame)."""

    def __init__(self, channels: int, num_objects: int, grid: int):
        super().__init__()
        self.num_objects = num_objects
        self.grid = grid
        self.linear = nn.Linear(channels * grid**2, num_objects * NUM_VIEW_CLASSES)

    def forward(self, pooled: torch.Tensor) -> torch.Tensor:
        return self.linear(pooled.flatten(1)).view(-1, self.num_objects, NUM_VIEW_CLASSES)


def view_batch(
    frames: np.ndarray, views: np.ndarray, rng: np.random.Generator, size: int, flip: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """``size`` random frames -> ((B, 3, S, S) float in [-1, 1], (B, K) int64 classes)."""
    idx = rng.integers(len(frames), size=size)
    f, v = frames[idx], views[idx]
    if flip:
        m = rng.random(size) < 0.5
        f = f.copy()
        f[m] = f[m][:, :, ::-1]
        v = v.copy()
        v[m] = mirror_views(v[m])
    return frames_to_tensor(f), torch.from_numpy(v.astype(np.int64))


def probe_loss(
    encoder: FrameEncoder,
    probe: ViewProbe,
    x: torch.Tensor,
    y: torch.Tensor,
    unseen_weight: float = 0.3,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Cross-entropy over every (frame, landmark), entries whose landmark is out of view
    weighted ``unseen_weight`` (they are ~90% of all), and accuracy figures."""
    pooled = nn.functional.adaptive_avg_pool2d(encoder.features(x), probe.grid)
    logits = probe(pooled)
    ce = nn.functional.cross_entropy(logits.flatten(0, 1), y.flatten(), reduction="none")
    w = torch.where(y.flatten() > 0, 1.0, unseen_weight)
    loss = (ce * w).sum() / w.sum()
    with torch.no_grad():
        pred = logits.argmax(-1)
        seen = y > 0
        stats = {
            "acc": float((pred == y).float().mean()),
            "seen_recall": float(((pred > 0) & seen).sum() / seen.sum().clamp(min=1)),
            "seen_exact": float(((pred == y) & seen).sum() / seen.sum().clamp(min=1)),
            "false_seen": float(((pred > 0) & ~seen).sum() / (~seen).sum().clamp(min=1)),
        }
    return loss, stats


def load_view_data(paths: list[Path]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frames (N, S, S, 3), views (N, K) and the episode index of each frame, from shards."""
    frames, views, episode = [], [], []
    k = 0
    for p in paths:
        for rec in load_shard(p):
            if rec.views is None:
                continue
            frames.append(rec.frames)
            views.append(rec.views)
            episode.append(np.full(len(rec.frames), k))
            k += 1
    if not frames:
        raise ConfigError(f"no records with view labels in {[str(p) for p in paths]}")
    return np.concatenate(frames), np.concatenate(views), np.concatenate(episode)


def save_vision(encoder: FrameEncoder, folder: Path, info: dict) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in encoder.net.state_dict().items()}
    save_file(tensors, str(folder / VISION_WEIGHTS))
    cfg = encoder.config
    meta = {"frame_size": cfg.frame_size, "vision_channels": list(cfg.vision_channels)}
    (folder / VISION_INFO).write_text(json.dumps(meta | info, indent=2) + "\n")


def load_vision(encoder: FrameEncoder, folder: str | Path) -> dict:
    """Load pre-trained convolution weights into ``encoder.net``; returns their info."""
    folder = Path(folder)
    try:
        info = json.loads((folder / VISION_INFO).read_text())
        tensors = load_file(str(folder / VISION_WEIGHTS))
    except (OSError, json.JSONDecodeError, ValueError, SafetensorError) as exc:
        raise CheckpointError(
            f"cannot read a pre-trained frame encoder from {folder}: {exc}"
        ) from exc
    cfg = encoder.config
    want = {"frame_size": cfg.frame_size, "vision_channels": list(cfg.vision_channels)}
    got = {k: info.get(k) for k in want}
    if got != want:
        raise ConfigError(f"pre-trained encoder {folder} has {got}, the agent config wants {want}")
    try:
        encoder.net.load_state_dict(tensors)
    except RuntimeError as exc:
        raise CheckpointError(f"encoder weights in {folder} do not fit: {exc}") from exc
    return info


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m policies.lm_agent.pretrain",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--data", nargs="+", required=True, help="npz shards (or folders of them)")
    p.add_argument("--out", required=True)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--val-episodes", type=int, default=100, help="held-out episodes")
    p.add_argument("--unseen-weight", type=float, default=0.3, help="loss weight, not in view")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--no-progress", action="store_true")
    d = LMAgentConfig()
    p.add_argument("--frame-size", type=int, default=d.frame_size)
    p.add_argument("--vision-channels", default=",".join(map(str, d.vision_channels)))
    return p


def _shards(items: list[str]) -> list[Path]:
    out: list[Path] = []
    for it in items:
        p = Path(it)
        out.extend(sorted(p.glob("*.npz")) if p.is_dir() else [p])
    return out


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    torch.set_num_threads(args.threads)
    t0 = time.time()
    try:
        channels = tuple(int(c) for c in args.vision_channels.split(","))
        cfg = LMAgentConfig(frame_size=args.frame_size, vision_channels=channels)
        frames, views, episode = load_view_data(_shards(args.data))
    except (ConfigError, CheckpointError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if frames.shape[1] != cfg.frame_size:
        print(f"error: frames are {frames.shape[1]} px, --frame-size {cfg.frame_size}")
        return 2
    rng = np.random.default_rng(args.seed)
    n_ep = int(episode.max()) + 1
    val_eps = rng.permutation(n_ep)[: min(args.val_episodes, n_ep // 5)]
    is_val = np.isin(episode, val_eps)
    tr_f, tr_v, va_f, va_v = frames[~is_val], views[~is_val], frames[is_val], views[is_val]
    torch.manual_seed(args.seed)
    encoder = FrameEncoder(cfg)
    probe = ViewProbe(channels[-1], views.shape[1], cfg.current_grid)
    params = list(encoder.net.parameters()) + list(probe.parameters())
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=0.01)
    bar = tqdm(range(args.steps), desc="pretrain vision", disable=args.no_progress)
    log = []
    for step in bar:
        lr = args.lr * min(1.0, (step + 1) / 100) * 0.5 * (1 + np.cos(np.pi * step / args.steps))
        for g in opt.param_groups:
            g["lr"] = lr
        x, y = view_batch(tr_f, tr_v, rng, args.batch_size)
        loss, stats = probe_loss(encoder, probe, x, y, args.unseen_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        log.append(float(loss.detach()))
        if step % 50 == 0:
            bar.set_postfix(loss=f"{np.mean(log[-50:]):.3f}", seen=f"{stats['seen_exact']:.2f}")
        if args.no_progress and step % 500 == 0:
            print(json.dumps({"step": step, "loss": np.mean(log[-50:])} | stats), flush=True)
    encoder.eval()
    with torch.no_grad():
        vrng = np.random.default_rng(args.seed + 1)
        agg = [
            probe_loss(encoder, probe, *view_batch(va_f, va_v, vrng, 256, False)) for _ in range(8)
        ]
    val = {k: float(np.mean([s[k] for _, s in agg])) for k in agg[0][1]}
    val["loss"] = float(np.mean([float(l_) for l_, _ in agg]))
    info = {
        "command": "python -m policies.lm_agent.pretrain "
        + " ".join(map(shlex.quote, argv or sys.argv[1:])),
        "object_names": list(object_names()),
        "train_frames": int(len(tr_f)),
        "val_frames": int(len(va_f)),
        "steps": args.steps,
        "batch_size": args.batch_size,
        "unseen_weight": args.unseen_weight,
        "final_train_loss": float(np.mean(log[-100:])),
        "val": val,
        "wall_s": time.time() - t0,
        "hardware": f"{platform.machine()} cpu, {torch.get_num_threads()} torch threads",
    }
    save_vision(encoder, Path(args.out), info)
    print(json.dumps({"val": val, "wall_s": info["wall_s"]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
