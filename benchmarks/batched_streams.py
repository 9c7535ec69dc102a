"""The habitat observation transformer on a batch of B streams: one batched call vs row by row.

Two :class:`~adapters.obs_transformer.FlowDecObservationTransformer` built from the same factory
(the shipped weights, ``--steps`` Euler steps, the calibrated ``w_theta``): ``batched`` shares
one FlowDec over the B envs and makes one ``decorrupt_batch`` call per batch; ``per-row`` gives
each env its own FlowDec and cleans the rows one by one (``batch=False``, what the transformer did
before). Each round: every env starts an episode on the previous frames of B real pairs
(untimed), then the batch of their current frames, reached by each pair's action, is timed, so
the temporal filter (and c3 where it fires) runs as in an episode. The two are timed in the same
round, in alternating order, after one untimed round; the table gives the median and the spread
over ``--runs`` rounds, with the machine's load average before and after. The two outputs are
checked to agree within one uint8 level. Example::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/batched_streams.py \\
        --data data/pairs-val_unseen --threads 1 --runs 10
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from latency import load_frames  # noqa: E402

from adapters.obs_transformer import FlowDecObservationTransformer  # noqa: E402
from flowdec.filter import DEFAULT_MODEL_DIR, FlowDec  # noqa: E402


def one_batch(transformer, prev, cur, acts) -> tuple[float, np.ndarray]:
    """Start every env on ``prev`` (untimed), then time the batch of ``cur``: (ms, frames)."""
    transformer.record_reset(None)
    transformer({"rgb": torch.from_numpy(prev)})
    transformer.record_step(list(acts))
    batch = {"rgb": torch.from_numpy(cur)}
    t0 = time.perf_counter()
    out = transformer(batch)["rgb"].numpy()
    return (time.perf_counter() - t0) * 1e3, out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=str(DEFAULT_MODEL_DIR))
    p.add_argument("--data", default="data/pairs-val_unseen", help="frames (random if missing)")
    p.add_argument("--corruption", default="gaussian_noise")
    p.add_argument("--severity", type=int, default=3)
    p.add_argument("--streams", type=int, default=4, help="envs (rows) per batch")
    p.add_argument("--steps", type=int, default=3, help="Euler steps")
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    b = args.streams
    prev, cur, acts, source = load_frames(args.data, b * (args.runs + 1), args.corruption,
                                         args.severity)  # fmt: skip

    def factory() -> FlowDec:
        return FlowDec.from_pretrained(args.model, steps=args.steps)

    arms = {
        "batched": FlowDecObservationTransformer(factory, turn_unit=15),
        "per-row": FlowDecObservationTransformer(factory, turn_unit=15, batch=False),
    }
    load0 = os.getloadavg()
    times: dict[str, list[float]] = {k: [] for k in arms}
    worst = 0
    c3 = 0
    for r in range(args.runs + 1):  # round 0 is the untimed warm-up
        rows = slice(r * b, (r + 1) * b)
        order = list(arms) if r % 2 == 0 else list(arms)[::-1]
        outs = {}
        for name in order:
            ms, outs[name] = one_batch(arms[name], prev[rows], cur[rows], acts[rows])
            if r:
                times[name].append(ms)
        worst = max(worst, int(np.abs(outs["batched"].astype(int) - outs["per-row"]).max()))
        shared = arms["batched"].envs[0].decorruptor
        c3 += sum(s.c3_ran for s in shared.last_batch_stats) if r else 0
    load1 = os.getloadavg()
    assert arms["batched"].cleaner.batched and not arms["per-row"].cleaner.batched
    summary = {
        name: {
            "ms_per_batch": statistics.median(t),
            "ms_per_frame": statistics.median(t) / b,
            "min_ms_per_frame": min(t) / b,
            "max_ms_per_frame": max(t) / b,
        }
        for name, t in times.items()
    }
    ratio = summary["per-row"]["ms_per_batch"] / summary["batched"]["ms_per_batch"]
    print(f"frames: {source}, {args.corruption} {args.severity}, {cur.shape[1]}x{cur.shape[2]}")
    print(f"{b} streams, {args.steps} Euler steps, {args.threads} thread(s), {args.runs} rounds")
    print(f"c3 ran on {c3} of {b * args.runs} timed frames (batched arm)")
    print(f"{'arm':10s} {'ms/frame':>9s} {'min':>7s} {'max':>7s} {'ms/batch':>9s}")
    for name, s in summary.items():
        print(
            f"{name:10s} {s['ms_per_frame']:9.1f} {s['min_ms_per_frame']:7.1f} "
            f"{s['max_ms_per_frame']:7.1f} {s['ms_per_batch']:9.1f}"
        )
    print(f"per-row / batched: {ratio:.2f}x; outputs agree within {worst} uint8 level(s)")
    print(f"load average before {load0[0]:.2f} {load0[1]:.2f}, after {load1[0]:.2f} {load1[1]:.2f}")
    if args.json:
        record = {
            "source": source, "streams": b, "steps": args.steps, "threads": args.threads,
            "runs": args.runs, "corruption": args.corruption, "severity": args.severity,
            "summary": summary, "ratio": ratio, "max_level_diff": worst, "c3_frames": c3,
            "load_before": load0, "load_after": load1,
        }  # fmt: skip
        Path(args.json).write_text(json.dumps(record, indent=2))
    return 0 if worst <= 1 else 1


if __name__ == "__main__":
    raise SystemExit(main())
