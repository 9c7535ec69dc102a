"""How FlowDec should meet frames larger than its working size: measured side by side.

For clean pairs rendered at the agent's size (``data/pairs-val_unseen-S``, from ``flowdec collect
--split val_unseen --frame-size S``; ``--crop-height`` cuts the centre rows, e.g. 640 -> 480x640, a
4:3 camera with a narrower vertical field of view), every condition's current frame is restored
by FlowDec c1 three ways, on the same pairs, corruption draws and start noise:

- ``guided``: restore at the working size, guided upsampling back (:mod:`flowdec.resolution`);
- ``bicubic``: restore at the working size, bicubic resize back;
- ``native``: the networks run fully convolutionally at the agent's size (latents 4 x S/4 x S/4),
  no resizing (the centroids cannot apply there: c1 only).

It prints PSNR against the clean frame and milliseconds per frame for each, then, for the
working-resolution path, the share of frames on which full FlowDec's eq. 12 check sends the frame
to the c3 pass (two-frame episodes: previous frame, then the current one with its action) beside
the same share at the working size itself (``--reference`` pairs). Example::

    .venv/bin/python benchmarks/resolution.py --data data/pairs-val_unseen-224 --pairs 64 \\
        --reference data/pairs-val_unseen --json docs/benchmark/resolution_224.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from quality import corrupt_all, load_pairs, psnr_batch  # noqa: E402

from flowdec.decorruptor import independent_seeds  # noqa: E402
from flowdec.filter import DEFAULT_MODEL_DIR, FlowDec  # noqa: E402

CONDITIONS = [
    "clean",
    "gaussian_noise",
    "shot_noise",
    "snow",
    "fog",
    "jpeg_compression",
    "contrast",
]


def crop_rows(frames: np.ndarray, height: int | None) -> np.ndarray:
    """Keep the centre ``height`` rows of (N, S, S, 3) frames (None: as they are)."""
    if height is None or height >= frames.shape[1]:
        return frames
    top = (frames.shape[1] - height) // 2
    return np.ascontiguousarray(frames[:, top : top + height])


def restore_c1(fd: FlowDec, frames: np.ndarray, native: bool) -> tuple[np.ndarray, float]:
    """c1 restorations of (N, H, W, 3) frames, one at a time; (frames, ms per frame)."""
    saved = fd.resolution
    if native:
        fd.resolution = None  # the networks see the frame at its own size
    outs, t0 = [], time.perf_counter()
    try:
        fd.reset(seed=0)
        for f in frames:
            outs.append(fd.restore_batch(f[None], [None]).frames[0])
    finally:
        fd.resolution = saved
    return np.stack(outs), (time.perf_counter() - t0) * 1e3 / len(frames)


def c3_share(fd: FlowDec, prev: np.ndarray, cur: np.ndarray, acts) -> float:
    """Share of two-frame episodes whose second frame goes to the c3 pass; each pair is a stream
    with a start-noise seed of its own (one draw per pair, as ``benchmarks/quality.py``)."""
    fd.reset(seed=0)
    sent = 0
    for i in range(len(cur)):
        fd.reset_streams([i], seeds=independent_seeds(0, [i]))
        fd.restore_batch(prev[i : i + 1], [None], [i])
        r = fd.restore_batch(cur[i : i + 1], [acts[i]], [i])
        fd.end_stream(i)
        sent += int(r.stats[0].c3_ran)
    return sent / len(cur)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=str(DEFAULT_MODEL_DIR))
    p.add_argument("--data", default="data/pairs-val_unseen-224")
    p.add_argument("--reference", default="data/pairs-val_unseen", help="working-size pairs")
    p.add_argument("--crop-height", type=int, default=None)
    p.add_argument("--pairs", type=int, default=64)
    p.add_argument("--conditions", nargs="+", default=CONDITIONS)
    p.add_argument("--severity", type=int, default=3)
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--no-native", action="store_true", help="skip the (slow) native arm")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    c1 = {
        mode: FlowDec.from_pretrained(
            args.model, temporal_filter=False, steps=args.steps, upsample=mode
        )
        for mode in ("guided", "bicubic")
    }
    full = FlowDec.from_pretrained(args.model, steps=args.steps)
    prev, cur, acts = load_pairs(args.data, args.pairs, args.seed)
    prev, cur = crop_rows(prev, args.crop_height), crop_rows(cur, args.crop_height)
    size = f"{cur.shape[1]}x{cur.shape[2]}"
    rows: dict[str, dict] = {}
    shares: dict[str, float] = {}
    for cond in args.conditions:
        cp = corrupt_all(prev, cond, args.severity, seed=10_000 + args.seed)
        cc = corrupt_all(cur, cond, args.severity, seed=20_000 + args.seed)
        row = {"input": round(float(psnr_batch(cc, cur).mean()), 2)}
        arms = [("guided", c1["guided"], False), ("bicubic", c1["bicubic"], False)]
        if not args.no_native:
            arms.append(("native", c1["guided"], True))
        for name, fd, native in arms:
            out, ms = restore_c1(fd, cc, native)
            row[name] = round(float(psnr_batch(out, cur).mean()), 2)
            row[f"{name} ms"] = round(ms, 1)
        shares[cond] = round(c3_share(full, cp, cc, acts), 3)
        row["c3 share"] = shares[cond]
        rows[cond] = row
        print(f"{size} {cond}: {row}", flush=True)
    reference = {}
    if args.reference:
        rp, rc, ra = load_pairs(args.reference, args.pairs, args.seed)
        for cond in args.conditions:
            rcp = corrupt_all(rp, cond, args.severity, seed=10_000 + args.seed)
            rcc = corrupt_all(rc, cond, args.severity, seed=20_000 + args.seed)
            reference[cond] = round(c3_share(full, rcp, rcc, ra), 3)
        print(f"c3 share at the working size ({args.reference}): {reference}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(
            json.dumps(
                {
                    "size": size,
                    "rows": rows,
                    "c3_share_working_size": reference,
                    "pairs": len(cur),
                    "data": args.data,
                    "crop_height": args.crop_height,
                    "model": args.model,
                    "steps": args.steps,
                    "threads": args.threads,
                    "command": "python benchmarks/resolution.py " + " ".join(sys.argv[1:]),
                },
                indent=2,
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
