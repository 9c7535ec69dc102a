"""PSNR against eq. 14's start point ``t_theta`` (and Euler steps), side by side on the same frames.

Eq. 14 starts the Euler solve at ``z0' = t_theta z0 + (1 - t_theta) z_cor``, but training draws
``z0`` as pure noise, so the ``1 - t_theta`` share of the corrupted latent looks to the network
like early signal of the clean frame. That helps where the input is nearly right (clean frames,
mild noise) and hurts where it is far off (snow). This script measures the trade-off: for every
``(steps, t_theta)`` it runs full FlowDec and FlowDec c1 on the same pairs, corruption draws and
noise as ``benchmarks/quality.py`` (whose helpers it uses), next to the input, the mean frame and
the codec's own reconstruction (NLM is left to ``quality.py``: it does not depend on t_theta).

Example (the figures in ``docs/benchmark/start_point.json``)::

    .venv/bin/python benchmarks/start_point.py --pairs 32 --threads 2 \\
        --json docs/benchmark/start_point.json --png docs/benchmark/start_point.png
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

from quality import (  # noqa: E402
    corrupt_all,
    load_pairs,
    mean_frame,
    psnr_batch,
    run_flowdec,
    save_figure,
)

from flowdec.filter import DEFAULT_MODEL_DIR, FlowDec  # noqa: E402


def save_png(path: str, results: dict, references: dict, steps: list[int]) -> None:
    """One panel per condition: PSNR against t_theta, one line per method and step count."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conds = list(references)
    fig, axes = plt.subplots(1, len(conds), figsize=(3.4 * len(conds), 3.2), squeeze=False)
    for ax, cond in zip(axes[0], conds, strict=True):
        for s in steps:
            rows = results[cond][str(s)]
            tts = [float(t) for t in rows]
            for method, style in (("flowdec", "-o"), ("flowdec-c1", "--x")):
                ax.plot(tts, [rows[t][method] for t in rows], style, label=f"{method}, {s} steps")
        for ref, colour in (("input", "grey"), ("mean frame", "tab:red"), ("codec", "tab:green")):
            if cond == "clean" and ref == "input":
                continue  # 100 dB by definition
            ax.axhline(references[cond][ref], color=colour, lw=0.8, ls=":", label=ref)
        ax.set_title(cond, fontsize=9)
        ax.set_xlabel("t_theta (noise share of the start point)", fontsize=8)
        ax.set_ylabel("PSNR (dB)", fontsize=8)
    axes[0][0].legend(fontsize=6)
    fig.tight_layout()
    save_figure(fig, path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=str(DEFAULT_MODEL_DIR))
    p.add_argument("--data", default="data/pairs-val_unseen")
    p.add_argument("--pairs", type=int, default=32)
    p.add_argument("--corruptions", nargs="+", default=["gaussian_noise", "fog", "snow"])
    p.add_argument("--severity", type=int, default=3)
    p.add_argument("--t-theta", type=float, nargs="+", default=[0.8, 0.9, 0.95, 0.98, 1.0])
    p.add_argument("--steps", type=int, nargs="+", default=[5])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--chunk", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None)
    p.add_argument("--png", default=None)
    args = p.parse_args(argv)
    for tt in args.t_theta:
        if not 0.0 <= tt <= 1.0:
            raise SystemExit(f"--t-theta {tt} must lie in [0, 1]")
    torch.set_num_threads(args.threads)
    prev, cur, acts = load_pairs(args.data, args.pairs, args.seed)
    mean = mean_frame(None, cur)
    codec = FlowDec.from_pretrained(args.model)
    # one model per setting, loaded once (run_flowdec resets each to seed 0 before a run)
    methods = (("flowdec", True), ("flowdec-c1", False))
    models = {
        (steps, tt, method): FlowDec.from_pretrained(
            args.model, steps=steps, t_theta=tt, temporal_filter=temporal
        )
        for steps in args.steps
        for tt in args.t_theta
        for method, temporal in methods
    }
    t0 = time.time()
    references: dict[str, dict[str, float]] = {}
    results: dict[str, dict[str, dict[str, dict[str, float]]]] = {}
    for cond in ["clean", *args.corruptions]:
        cp = corrupt_all(prev, cond, args.severity, seed=10_000 + args.seed)
        cc = corrupt_all(cur, cond, args.severity, seed=20_000 + args.seed)
        recon = np.concatenate(
            [
                codec.decode(codec.encode(cc[i : i + args.chunk]))
                for i in range(0, len(cc), args.chunk)
            ]
        )
        references[cond] = {
            "input": round(float(psnr_batch(cc, cur).mean()), 2),
            "mean frame": round(float(psnr_batch(np.broadcast_to(mean, cur.shape), cur).mean()), 2),
            "codec": round(float(psnr_batch(recon, cur).mean()), 2),
        }
        results[cond] = {}
        for steps in args.steps:
            results[cond][str(steps)] = {}
            for tt in args.t_theta:
                row = {}
                for method, temporal in methods:
                    fd = models[(steps, tt, method)]
                    out, _, _, _ = run_flowdec(fd, cp, cc, acts, args.chunk, temporal=temporal)
                    row[method] = round(float(psnr_batch(out, cur).mean()), 2)
                results[cond][str(steps)][str(tt)] = row
                print(f"{cond} steps {steps} t_theta {tt}: {row} {references[cond]}", flush=True)

    print(f"\nPSNR (dB), full FlowDec, {len(cur)} pairs of {args.data} ({time.time() - t0:.0f} s)")
    header = "".join(f"{tt:>9}" for tt in args.t_theta)
    print(f"{'condition':<16}{'steps':>6}{header}{'input':>9}{'mean':>9}{'codec':>9}")
    for cond, by_steps in results.items():
        ref = references[cond]
        for steps, rows in by_steps.items():
            cells = "".join(f"{rows[str(tt)]['flowdec']:>9.2f}" for tt in args.t_theta)
            refs = f"{ref['input']:>9.2f}{ref['mean frame']:>9.2f}{ref['codec']:>9.2f}"
            print(f"{cond:<16}{steps:>6}{cells}{refs}")
    if args.png:
        save_png(args.png, results, references, args.steps)
        print(f"wrote {args.png}")
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "results": results,
                    "references": references,
                    "pairs": len(cur),
                    "data": args.data,
                    "model": args.model,
                    "severity": args.severity,
                    "seed": args.seed,
                    "machine": f"{os.cpu_count()} CPU cores, {args.threads} torch threads",
                    "command": "python benchmarks/start_point.py " + " ".join(argv or sys.argv[1:]),
                },
                indent=2,
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
