"""Codec quality and speed: PSNR on seen and unseen frames against a constant mean frame and
bicubic thumbnails of the latent grid's size (what a codec must beat to be worth its latents), and
milliseconds per encode / decode of one frame (median of N runs) at 128x128 and 224x224.

    python benchmarks/codec_quality.py                      # the shipped default codec
    python benchmarks/codec_quality.py --codec runs/codec-v1 --runs 50 --threads 2

Seen frames come from ``--seen`` (default data/pairs-train), unseen ones from ``--unseen``
(default data/pairs-val_unseen: scenes never used in training). Where those folders do not exist,
frames are rendered from MiniWorld (training envs for seen; held-out envs and textures for unseen).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from flowdec.codec import DEFAULT_CODEC_DIR, LatentCodec, frames_to_tensor
from flowdec.training import frames as frame_sources


def psnr_per_frame(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """PSNR (dB) per image of (B, 3, H, W) tensors in [-1, 1]."""
    mse = ((a - b) ** 2).flatten(1).mean(1).clamp_min(1e-10)
    return 10 * torch.log10(4.0 / mse)


def thumbnail(frame: np.ndarray, side: int) -> np.ndarray:
    """Area-downsample an HxWx3 uint8 frame to side x side and upsample it back bicubically."""
    h, w = frame.shape[:2]
    small = cv2.resize(frame, (side, side), interpolation=cv2.INTER_AREA)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


@torch.no_grad()
def quality(
    codec: LatentCodec, frames: np.ndarray, mean_frame: torch.Tensor, thumb_sides=(16, 32)
) -> dict:
    rec, base = [], []
    thumbs: dict[int, list[torch.Tensor]] = {s: [] for s in thumb_sides}
    for i in range(0, len(frames), 32):
        chunk = frames[i : i + 32]
        x = frames_to_tensor(chunk)
        rec.append(psnr_per_frame(codec(x), x))
        base.append(psnr_per_frame(mean_frame.expand_as(x), x))
        for s in thumb_sides:
            t = frames_to_tensor(np.stack([thumbnail(f, s) for f in chunk]))
            thumbs[s].append(psnr_per_frame(t, x))
    r, b = torch.cat(rec), torch.cat(base)
    return {
        "frames": len(frames),
        "codec_psnr": round(float(r.mean()), 2),
        "codec_psnr_p10": round(float(r.quantile(0.1)), 2),
        "mean_frame_psnr": round(float(b.mean()), 2),
        **{f"thumbnail{s}_psnr": round(float(torch.cat(v).mean()), 2) for s, v in thumbs.items()},
    }


@torch.no_grad()
def timing(codec: LatentCodec, frame: np.ndarray, runs: int) -> dict:
    x = frames_to_tensor(frame)
    for _ in range(3):
        codec.decode(codec.encode(x))
    enc, dec, cpu = [], [], []
    for _ in range(runs):
        c0 = time.process_time()
        t0 = time.perf_counter()
        z = codec.encode(x)
        t1 = time.perf_counter()
        codec.decode(z)
        t2 = time.perf_counter()
        cpu.append((time.process_time() - c0) * 1e3)
        enc.append((t1 - t0) * 1e3)
        dec.append((t2 - t1) * 1e3)
    both = [a + b for a, b in zip(enc, dec, strict=True)]
    return {
        "runs": runs,
        "latent": list(z.shape[1:]),
        "encode_ms": round(statistics.median(enc), 2),
        "decode_ms": round(statistics.median(dec), 2),
        "encode_decode_ms": round(statistics.median(both), 2),
        # CPU time of this process: on a machine shared with other jobs, wall time overstates
        # the cost; with --threads 1 this is what an idle core would take
        "encode_decode_cpu_ms": round(statistics.median(cpu), 2),
    }


def _frames(folder: str, n: int, seed: int, unseen: bool) -> tuple[np.ndarray, str]:
    if folder and Path(folder, "manifest.json").is_file():
        return frame_sources.collected_frames(folder, n, seed=seed, progress=False), folder
    if unseen:
        f = frame_sources.miniworld_frames(
            n // 2,
            seed=30_000 + seed,
            envs=(),
            textures=frame_sources.HELDOUT_TEXTURES,
            progress=False,
        )
        g = frame_sources.miniworld_frames(
            n - n // 2,
            seed=40_000 + seed,
            envs=frame_sources.HELDOUT_ENVS,
            textures=(),
            progress=False,
        )
        return np.concatenate([f, g]), "miniworld held-out envs + textures"
    return frame_sources.miniworld_frames(n, seed=50_000 + seed, progress=False), "miniworld train"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--codec", default=str(DEFAULT_CODEC_DIR), help="FlowDec codec folder")
    p.add_argument("--seen", default="data/pairs-train")
    p.add_argument("--unseen", default="data/pairs-val_unseen")
    p.add_argument("--frames", type=int, default=512, help="frames per split")
    p.add_argument("--runs", type=int, default=30, help="timed runs per size")
    p.add_argument("--sizes", type=int, nargs="+", default=[128, 224])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="also write the results here")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    codec = LatentCodec.from_pretrained(args.codec).eval()
    seen, seen_src = _frames(args.seen, args.frames, args.seed, unseen=False)
    unseen, unseen_src = _frames(args.unseen, args.frames, args.seed + 1, unseen=True)
    size = codec.config.frame_size
    seen = frame_sources.resize_frames(seen, size)
    unseen = frame_sources.resize_frames(unseen, size)
    # the constant baseline: the mean colour of the seen frames, at every pixel
    mean_frame = torch.from_numpy(seen.reshape(-1, 3).mean(0) / 127.5 - 1).float().view(1, 3, 1, 1)
    result = {
        "codec": args.codec,
        "load_average": [round(v, 2) for v in os.getloadavg()],
        "num_parameters": codec.num_parameters(),
        "threads": args.threads,
        "seen": {"source": seen_src, **quality(codec, seen, mean_frame)},
        "unseen": {"source": unseen_src, **quality(codec, unseen, mean_frame)},
        "timing": {},
    }
    for s in args.sizes:
        frame = frame_sources.resize_frames(unseen[:1], s)
        result["timing"][f"{s}x{s}"] = timing(codec, frame, args.runs)
    print(json.dumps(result, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
