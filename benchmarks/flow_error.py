"""Where along the flow does the velocity network go wrong? Its one-step x1 error against t.

On the linear path, a velocity ``v`` at ``(z_t, t)`` implies a clean-latent estimate
``x1_hat = z_t + (1 - t) v``. For pairs of unseen scenes, the clean current latent ``z1`` and the
corrupted one ``z_cor`` (c1 condition: no previous frame), this script draws ``z_t = t z1 +
(1 - t) z0`` on the *true* path and reports the latent MSE ``|x1_hat - z1|^2`` for each ``t`` of a
grid, beside two references: the corrupted latent's own error ``|z_cor - z1|^2`` (what copying
the input gives) and the error of a whole c1 decorruption from eq. 14's start (``--steps`` Euler
steps). Euler's last step uses the estimate at ``t = 1 - 1/steps``, so a model whose late-``t``
estimates are no better than ``z_cor`` cannot beat the input there, whatever its early ones do.

Several ``--model`` folders are measured on the same pairs, corruptions and noise draws, so they
compare side by side. Prints a table per condition, writes ``--json`` and a ``--png`` plot.

Example::

    .venv/bin/python benchmarks/flow_error.py --pairs 64 --threads 2 \\
        --model runs/flow-prev --model flowdec/pretrained/flowdec-miniworld-128 \\
        --json docs/benchmark/flow_error.json --png docs/benchmark/flow_error.png

(``runs/flow-prev``: any other FlowDec folder, here the previous default from git.)
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from quality import corrupt_all, load_pairs, save_figure  # noqa: E402

from flowdec.filter import DEFAULT_MODEL_DIR, FlowDec, generate_latents  # noqa: E402

T_GRID: tuple[float, ...] = (0.0, 0.2, 0.4, 0.6, 0.8, 0.9, 0.95)


@torch.no_grad()
def x1_errors(
    fd: FlowDec, z1: torch.Tensor, z_cor: torch.Tensor, times, seed: int, steps: int
) -> dict[str, float]:
    """Latent MSE of the one-step estimate at each t, of z_cor, and of a whole c1 decorruption.

    ``z1``, ``z_cor``: (N, C, h, w) latents in the flow's scale.
    """
    net = fd.velocity
    ids = torch.zeros(z1.shape[0], dtype=torch.long)
    gen = torch.Generator().manual_seed(seed)
    z0 = torch.randn(z1.shape, generator=gen)
    row: dict[str, float] = {}
    for t in times:
        tt = torch.full((z1.shape[0],), float(t))
        z_t = t * z1 + (1 - t) * z0
        x1_hat = z_t + (1 - t) * net(z_t, tt, z_cor, None, ids).float()
        row[f"t={t:g}"] = float(((x1_hat - z1) ** 2).mean())
    row["input z_cor"] = float(((z_cor - z1) ** 2).mean())
    out = generate_latents(net, z_cor, None, ids, z0, fd.config.t_theta, steps)
    row[f"c1, {steps} steps"] = float(((out.float() - z1) ** 2).mean())
    return row


def save_plot(path: str, results: dict, times) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conds = list(next(iter(results.values())))
    fig, axes = plt.subplots(1, len(conds), figsize=(3.6 * len(conds), 3.2), squeeze=False)
    for ax, cond in zip(axes[0], conds, strict=True):
        for model, per_cond in results.items():
            row = per_cond[cond]
            (line,) = ax.plot(times, [row[f"t={t:g}"] for t in times], marker="o", label=model)
            ax.axhline(row["input z_cor"], color=line.get_color(), ls=":", lw=1)
        ax.set_title(cond, fontsize=9)
        ax.set_xlabel("flow time t")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("latent MSE of x1 estimate (dotted: input)")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", action="append", default=None, help="FlowDec folder (repeatable)")
    p.add_argument("--data", default="data/pairs-val_unseen")
    p.add_argument("--pairs", type=int, default=64)
    p.add_argument("--corruptions", nargs="+", default=["gaussian_noise", "fog", "snow"])
    p.add_argument("--severity", type=int, default=3)
    p.add_argument("--steps", type=int, default=5, help="Euler steps of the whole decorruption")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None)
    p.add_argument("--png", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    models = args.model or [str(DEFAULT_MODEL_DIR)]
    _, cur, _ = load_pairs(args.data, args.pairs, args.seed)
    t0 = time.time()
    frames = {"clean": cur}
    for cond in args.corruptions:
        frames[cond] = corrupt_all(cur, cond, args.severity, seed=20_000 + args.seed)
    results: dict[str, dict[str, dict[str, float]]] = {}
    for model in models:
        fd = FlowDec.from_pretrained(model, temporal_filter=False)
        z1 = fd.encode(cur).float()
        results[model] = {
            cond: x1_errors(fd, z1, fd.encode(f).float(), T_GRID, args.seed, args.steps)
            for cond, f in frames.items()
        }
    for cond in frames:
        cols = list(results[models[0]][cond])
        print(f"\n{cond} (latent MSE to the clean latent, {len(cur)} pairs)")
        print(f"{'model':<44}" + "".join(f"{c:>13}" for c in cols))
        for model in models:
            row = results[model][cond]
            print(f"{model[-44:]:<44}" + "".join(f"{row[c]:>13.4f}" for c in cols))
    print(f"\n({time.time() - t0:.0f} s)")
    if args.png:
        save_plot(args.png, results, T_GRID)
        print(f"wrote {args.png}")
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "results": results,
                    "pairs": len(cur),
                    "data": args.data,
                    "severity": args.severity,
                    "steps": args.steps,
                    "seed": args.seed,
                    "command": "python benchmarks/flow_error.py " + " ".join(sys.argv[1:]),
                },
                indent=2,
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
