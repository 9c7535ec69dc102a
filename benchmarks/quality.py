"""Restoration quality (PSNR) on frames of unseen scenes: FlowDec against simple references.

For each (previous, current) clean pair of the unseen-scene collection (``data/pairs-val_unseen``,
collected with ``flowdec collect --split val_unseen``), both frames are corrupted alike (same
corruption and severity, independent seeds) and the current frame is restored by:

- ``input``: the corrupted frame itself;
- ``mean frame``: one constant frame, the mean of clean frames (training frames when
  ``--train-data`` is given, else the evaluation frames themselves: a slightly optimistic
  reference);
- ``nlm``: OpenCV non-local means (``flowdec.baselines.classical``), with ``h = h_color`` tuned
  per condition over ``--nlm-h`` on these very frames (an oracle tuning, the strongest NLM);
- ``codec``: decode(encode(frame)), the codec's own reconstruction (the ceiling of any latent
  decorruptor; on clean frames the target FlowDec must stay within 1 dB of);
- ``dec-dpm`` (with ``--dpm``): the Dec-DPM-style baseline (``flowdec.baselines.dpm``), frame by
  frame, 5 DDIM steps, same codec and U-Net size;
- ``flowdec-c1``: FlowDec with the c1 condition only;
- ``flowdec``: full FlowDec on a two-frame episode (previous frame first, then the current one
  with its action), so the centroid filter and c3 can act on the current frame.

Start noise: every pair is an episode of its own with a noise seed of its own (``pair_seeds``),
so each mean averages one draw per pair (a batch of streams sharing one FlowDec's episode seed
would draw the same noise for every pair, and a figure would rest on one draw); c1 and full
FlowDec (and Dec-DPM) use the same draw for a pair, so their difference is paired.

PSNR (dB, peak 255) and SSIM (Wang et al. 2004: 11x11 Gaussian window, sigma 1.5, per channel)
against the clean current frame, mean over pairs, each with a 95% percentile-bootstrap interval
over pairs (``--bootstrap`` resamples, seeded), and FlowDec's paired PSNR margin over the best
of input, NLM and the mean frame with its interval (the same resamples). Corruptions come from
``evaluation.corruptions`` (never used in training). Targets checked at the end: on clean frames
FlowDec within 1 dB of the codec; under every corruption FlowDec above input, NLM and mean frame.

``--size S`` evaluates frames rendered at S x S (``data/pairs-val_unseen-S`` by default, from
``flowdec collect --split val_unseen --frame-size S``). FlowDec and the codec column then go
through FlowDec's working-resolution path (:mod:`flowdec.resolution`): the codec column is the
ceiling of that path (resize, encode, decode, guided upsampling), NLM runs at S.

Example::

    .venv/bin/python benchmarks/quality.py --pairs 128 --threads 2 --png docs/benchmark/quality.png
    .venv/bin/python benchmarks/quality.py --pairs 128 --size 224 --json out/q224.json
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

from flowdec.decorruptor import independent_seeds  # noqa: E402
from flowdec.filter import DEFAULT_MODEL_DIR, FlowDec  # noqa: E402


def psnr_batch(out: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Per-frame PSNR of (N, H, W, 3) uint8 arrays, capped at 100 dB (identical frames)."""
    mse = ((out.astype(np.float64) - ref.astype(np.float64)) ** 2).mean(axis=(1, 2, 3))
    return np.minimum(10 * np.log10(255.0**2 / np.maximum(mse, 1e-12)), 100.0)


def ssim_batch(out: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Per-frame SSIM of (N, H, W, 3) uint8 arrays (Gaussian 11x11 window, sigma 1.5, per
    channel, averaged), as Wang et al. 2004 with K1 = 0.01, K2 = 0.03, L = 255."""
    import cv2

    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    scores = np.empty(len(out))
    for i, (x, y) in enumerate(zip(out, ref, strict=True)):
        x = x.astype(np.float64)
        y = y.astype(np.float64)

        def blur(a: np.ndarray) -> np.ndarray:
            return cv2.GaussianBlur(a, (11, 11), 1.5, borderType=cv2.BORDER_REFLECT)

        mx, my = blur(x), blur(y)
        vx, vy, cxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
        num = (2 * mx * my + c1) * (2 * cxy + c2)
        den = (mx * mx + my * my + c1) * (vx + vy + c2)
        scores[i] = float((num / den).mean())
    return scores


def bootstrap_interval(
    values: np.ndarray, resamples: np.ndarray, level: float = 0.95
) -> tuple[float, float]:
    """Percentile interval of the mean of ``values`` (N,) over index resamples (B, N)."""
    means = values[resamples].mean(axis=1)
    tail = (1 - level) / 2 * 100
    return float(np.percentile(means, tail)), float(np.percentile(means, 100 - tail))


def save_figure(fig, path: str) -> None:
    """Write a matplotlib figure as a PNG (creating its folder) and close it."""
    import matplotlib.pyplot as plt

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def load_pairs(directory: str, n: int, seed: int):
    from evaluation.collect import iter_pairs

    prev, cur, acts = [], [], []
    for pair in iter_pairs(directory, seed=seed):
        prev.append(pair.previous)
        cur.append(pair.current)
        acts.append(pair.action)
        if len(acts) >= n:
            break
    if not acts:
        raise SystemExit(f"no pairs in {directory}")
    return np.stack(prev), np.stack(cur), acts


def mean_frame(directory: str | None, fallback: np.ndarray, n: int = 512) -> np.ndarray:
    if directory:
        _, cur, _ = load_pairs(directory, n, seed=1)
        fallback = cur
    return np.clip(np.rint(fallback.astype(np.float64).mean(0)), 0, 255).astype(np.uint8)


def corrupt_all(frames: np.ndarray, name: str, severity: int, seed: int) -> np.ndarray:
    from evaluation.corruptions import corrupt

    if name == "clean":
        return frames.copy()
    return np.stack([corrupt(f, name, severity, seed=seed + i) for i, f in enumerate(frames)])


def pair_seeds(ids: list[int], seed: int) -> list[int]:
    """Start-noise seeds of pairs ``ids``: one draw per pair, so the figures average over as many
    draws as pairs (streams of one FlowDec would otherwise share the episode seed's draw)."""
    return independent_seeds(seed, ids)


def run_flowdec(
    fd: FlowDec, prev: np.ndarray | None, cur: np.ndarray, acts, chunk: int, temporal: bool,
    seed: int = 0,
):  # fmt: skip
    """Restore each pair's current frame as the second frame of an episode of its own (the
    previous frame first, with no action; then the current one with its action), its start noise
    from :func:`pair_seeds`. c1 (``temporal`` False) goes through the same two frames, so that c1
    and full FlowDec draw the same noise for a pair and differ only by the temporal path. With
    ``prev`` None the current frames are first frames (c1 only)."""
    outs, c3, fused, ws, wts = [], 0, 0, [], []
    fd.reset(seed=seed)
    for lo in range(0, len(cur), chunk):
        ids = list(range(lo, min(lo + chunk, len(cur))))
        fd.reset_streams(ids, seeds=pair_seeds(ids, seed))
        actions = [None] * len(ids)
        if prev is not None:
            fd.restore_batch(prev[ids], [None] * len(ids), ids)
            actions = [acts[i] for i in ids]
        r = fd.restore_batch(cur[ids], actions, ids)
        if temporal:
            c3 += sum(s.c3_ran for s in r.stats)
            fused += sum(s.fused for s in r.stats)
            ws += [s.w for s in r.stats if s.w is not None]
            wts += [s.w_tilde for s in r.stats if s.w_tilde is not None]
        outs.append(r.frames)
    w_stats = {
        "w_median": round(float(np.median(ws)), 3) if ws else None,
        "w_tilde_median": round(float(np.median(wts)), 3) if wts else None,
    }
    return np.concatenate(outs), c3, fused, w_stats


def run_dpm(dpm, frames: np.ndarray, chunk: int, seed: int = 0) -> np.ndarray:
    """Dec-DPM on each frame, its noise from :func:`pair_seeds` as FlowDec's."""
    dpm.reset(seed=seed)
    outs = []
    for lo in range(0, len(frames), chunk):
        ids = list(range(lo, min(lo + chunk, len(frames))))
        dpm.reset_streams(ids, seeds=pair_seeds(ids, seed))
        outs.append(dpm.decorrupt_batch(frames[ids], None, ids))
    return np.concatenate(outs)


def save_examples_png(
    path: str, clean: np.ndarray, examples: dict[str, dict[str, np.ndarray]], table, index: int
) -> None:
    """One row per condition: clean frame, input, NLM, codec and FlowDec, with their PSNR."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = [
        ("clean", None),
        ("input", "input"),
        ("NLM (tuned)", "nlm"),
        ("codec (ceiling)", "codec"),
        ("FlowDec", "flowdec"),
    ]
    fig, axes = plt.subplots(
        len(examples), len(cols), figsize=(2.2 * len(cols), 2.3 * len(examples)), squeeze=False
    )
    for r, (cond, frames) in enumerate(examples.items()):
        for c, (title, key) in enumerate(cols):
            ax = axes[r, c]
            img = clean if key is None else frames[key]
            ax.imshow(img)
            ax.set_xticks([])
            ax.set_yticks([])
            if key is None:
                ax.set_ylabel(cond)
            else:
                frame_db = float(psnr_batch(img[None], clean[None])[0])
                mean_db = table[cond][key]
                ax.set_xlabel(f"{frame_db:.1f} dB (mean {mean_db:.1f})", fontsize=8)
            if r == 0:
                ax.set_title(title, fontsize=9)
    fig.suptitle(f"pair {index}: this frame's PSNR, and the mean over all pairs", fontsize=9)
    fig.tight_layout()
    save_figure(fig, path)


SIX_CORRUPTIONS = ["gaussian_noise", "shot_noise", "snow", "fog", "jpeg_compression", "contrast"]
#: the references FlowDec must beat under every corruption
BASELINES = ("input", "nlm", "mean frame")


def default_data(size: int) -> str:
    return "data/pairs-val_unseen" if size == 128 else f"data/pairs-val_unseen-{size}"


def codec_through_path(fd: FlowDec, frames: np.ndarray, chunk: int) -> np.ndarray:
    """decode(encode(frames)) through FlowDec's working-resolution path (the path's ceiling)."""
    path = fd.resolution
    outs = []
    for i in range(0, len(frames), chunk):
        part = frames[i : i + chunk]
        work = path.to_working(part)
        outs.append(path.from_working(fd.decode(fd.encode(work)), part))
    return np.concatenate(outs)


def summarise(
    psnr: dict[str, np.ndarray],
    ssim: dict[str, np.ndarray],
    resamples: np.ndarray,
    baselines: tuple[str, ...] = BASELINES,
) -> tuple[dict, dict, dict]:
    """Means, intervals and FlowDec's paired margin over the best of ``baselines`` (on clean
    frames: over the codec's own reconstruction), for one condition."""
    means = {m: round(float(v.mean()), 2) for m, v in psnr.items()}
    intervals = {
        m: {
            "psnr": [round(x, 2) for x in bootstrap_interval(v, resamples)],
            "ssim": [round(x, 4) for x in bootstrap_interval(ssim[m], resamples)],
            "ssim_mean": round(float(ssim[m].mean()), 4),
        }
        for m, v in psnr.items()
    }
    margins = {}
    for name in ("flowdec", "flowdec-c1"):
        best = max(baselines, key=lambda b: psnr[b].mean())
        diff = psnr[name] - psnr[best]
        lo, hi = bootstrap_interval(diff, resamples)
        margins[name] = {
            "over": best,
            "margin_db": round(float(diff.mean()), 2),
            "interval": [round(lo, 2), round(hi, 2)],
        }
    return means, intervals, margins


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=str(DEFAULT_MODEL_DIR))
    p.add_argument("--size", type=int, default=128, help="frame side of the evaluation frames")
    p.add_argument("--data", default=None, help="clean pairs (default: data/pairs-val_unseen[-S])")
    p.add_argument("--train-data", default=None, help="clean frames for the mean frame")
    p.add_argument("--pairs", type=int, default=128)
    p.add_argument("--corruptions", nargs="+", default=SIX_CORRUPTIONS)
    p.add_argument("--severity", type=int, default=3)
    p.add_argument("--steps", type=int, default=None, help="Euler steps (default: the model's)")
    p.add_argument("--t-theta", type=float, default=None, help="eq. 14 start (default: model's)")
    p.add_argument(
        "--noise-scale", type=float, default=None, help="start-noise scale (default: model's)"
    )
    p.add_argument(
        "--w-theta", type=float, default=None, help="eq. 12 threshold (default: model's)"
    )
    p.add_argument(
        "--upsample", default=None, help="working-resolution return path: guided or bicubic"
    )
    p.add_argument(
        "--canonicalise",
        choices=["none", "contrast"],
        default=None,
        help="photometric canonicalisation before encoding (default: the model's)",
    )
    p.add_argument(
        "--veil-correction",
        choices=["on", "off"],
        default=None,
        help="the model folder's veil correction (flowdec.veil) before encoding (default: the "
        "model's)",
    )
    p.add_argument(
        "--input-blend",
        choices=["on", "off"],
        default=None,
        help="the model folder's input blend (flowdec.input_blend) after decoding (default: the "
        "model's)",
    )
    p.add_argument("--nlm-h", type=float, nargs="+", default=[3.0, 6.0, 10.0, 15.0, 25.0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--chunk", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--bootstrap", type=int, default=2000, help="bootstrap resamples of pairs")
    p.add_argument("--dpm", default=None, help="Dec-DPM model folder: adds a dec-dpm column")
    p.add_argument("--backend", choices=["torch", "onnxruntime"], default="torch")
    p.add_argument("--decoder", choices=["full", "light"], default="full", help="FlowDec's")
    p.add_argument("--json", default=None)
    p.add_argument("--png", default=None, help="write one example pair's restorations here")
    p.add_argument("--example", type=int, default=0, help="which pair the PNG shows")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    from flowdec.baselines.classical import NLMDecorruptor

    overrides = {} if args.steps is None else {"steps": args.steps}
    overrides.update(backend=args.backend, decoder=args.decoder)
    if args.t_theta is not None:
        overrides["t_theta"] = args.t_theta
    if args.noise_scale is not None:
        overrides["noise_scale"] = args.noise_scale
    if args.w_theta is not None:
        overrides["w_theta"] = args.w_theta
    if args.upsample is not None:
        overrides["upsample"] = args.upsample
    if args.canonicalise is not None:
        overrides["canonicalise"] = args.canonicalise
    if args.veil_correction is not None:
        overrides["veil_correction"] = args.veil_correction == "on"
    if args.input_blend is not None:
        overrides["input_blend"] = args.input_blend == "on"
    full = FlowDec.from_pretrained(args.model, **overrides)
    c1 = FlowDec.from_pretrained(args.model, temporal_filter=False, **overrides)
    dpm = None
    if args.dpm:
        from flowdec.baselines.dpm import load_dec_dpm

        dpm = load_dec_dpm(args.dpm, backend=args.backend)
    data = args.data or default_data(args.size)
    prev, cur, acts = load_pairs(data, args.pairs, args.seed)
    if cur.shape[1:3] != (args.size, args.size):
        raise SystemExit(
            f"{data} holds {cur.shape[1]}x{cur.shape[2]} frames, not --size {args.size}"
        )
    mean = mean_frame(args.train_data, cur)
    if mean.shape != cur.shape[1:]:
        import cv2

        mean = cv2.resize(mean, (args.size, args.size), interpolation=cv2.INTER_AREA)
    resamples = np.random.default_rng(args.seed).integers(
        0, len(cur), size=(args.bootstrap, len(cur))
    )
    t0 = time.time()
    table: dict[str, dict[str, float]] = {}
    intervals: dict[str, dict] = {}
    margins: dict[str, dict] = {}
    extra: dict[str, dict] = {}
    examples: dict[str, dict[str, np.ndarray]] = {}
    if not 0 <= args.example < len(cur):
        raise SystemExit(f"--example {args.example} is not one of the {len(cur)} pairs")
    for cond in ["clean", *args.corruptions]:
        cp = corrupt_all(prev, cond, args.severity, seed=10_000 + args.seed)
        cc = corrupt_all(cur, cond, args.severity, seed=20_000 + args.seed)
        outs = {"input": cc, "mean frame": np.broadcast_to(mean, cur.shape)}
        best_h, best, nlm_best_frames = None, -np.inf, cc
        for h in args.nlm_h:
            nlm = NLMDecorruptor(h=h, h_color=h)
            frames = np.stack([nlm.decorrupt(f) for f in cc])
            score = psnr_batch(frames, cur).mean()
            if score > best:
                best_h, best, nlm_best_frames = h, score, frames
        outs["nlm"] = nlm_best_frames
        outs["codec"] = codec_through_path(c1, cc, args.chunk)
        if dpm is not None:
            outs["dec-dpm"] = run_dpm(dpm, cc, args.chunk, args.seed)
        if full.canonicaliser is not None or full.veil is not None:
            outs["canonical"] = full.canonicalise(cc)[0]  # what canonicalising alone gives
        outs["flowdec-c1"], _, _, _ = run_flowdec(c1, cp, cc, acts, args.chunk, False, args.seed)
        out_full, n3, nf, w_stats = run_flowdec(full, cp, cc, acts, args.chunk, True, args.seed)
        outs["flowdec"] = out_full
        psnr = {m: psnr_batch(np.asarray(o), cur) for m, o in outs.items()}
        ssim = {m: ssim_batch(np.asarray(o), cur) for m, o in outs.items()}
        refs = ("codec",) if cond == "clean" else BASELINES
        table[cond], intervals[cond], margins[cond] = summarise(psnr, ssim, resamples, refs)
        k = args.example
        examples[cond] = {m: outs[m][k] for m in ("input", "nlm", "codec", "flowdec")}
        extra[cond] = {"nlm_h": best_h, "c3_ran": n3, "fused": nf, "pairs": len(cur), **w_stats}
        print(f"{cond}: {table[cond]} {extra[cond]} margin {margins[cond]}", flush=True)

    methods = list(next(iter(table.values())))
    print(
        f"\nPSNR (dB) [95% bootstrap interval] on {len(cur)} pairs of {data} ({args.size}x"
        f"{args.size}), severity {args.severity}, Euler steps {full.config.steps}, t_theta "
        f"{full.config.t_theta}, noise scale {full.config.noise_scale:g}, model {args.model} "
        f"({time.time() - t0:.0f} s)"
    )
    print(f"{'condition':<18}" + "".join(f"{m:>13}" for m in methods) + "   flowdec margin")
    for cond, row in table.items():
        m = margins[cond]["flowdec"]
        print(
            f"{cond:<18}"
            + "".join(f"{row[x]:>13.2f}" for x in methods)
            + f"   {m['margin_db']:+.2f} [{m['interval'][0]:+.2f}, {m['interval'][1]:+.2f}]"
            + f" over {m['over']}"
        )
    print(f"{'SSIM':<18}" + "".join(f"{x:>13}" for x in methods))
    for cond in table:
        print(f"{cond:<18}" + "".join(f"{intervals[cond][x]['ssim_mean']:>13.4f}" for x in methods))
    targets = {}
    clean = table["clean"]
    targets["clean: flowdec within 1 dB of codec"] = clean["flowdec"] >= clean["codec"] - 1.0
    targets["clean: flowdec-c1 within 1 dB of codec"] = clean["flowdec-c1"] >= clean["codec"] - 1.0
    for cond in args.corruptions:
        r = table[cond]
        targets[f"{cond}: flowdec > input, nlm, mean frame"] = r["flowdec"] > max(
            r[b] for b in BASELINES
        )
        targets[f"{cond}: flowdec's margin interval above 0"] = (
            margins[cond]["flowdec"]["interval"][0] > 0
        )
    print("\ntargets:")
    for k, v in targets.items():
        print(f"  {'met   ' if v else 'MISSED'} {k}")
    if args.png:
        save_examples_png(args.png, cur[args.example], examples, table, args.example)
        print(f"wrote {args.png}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(
            json.dumps(
                {
                    "table": table,
                    "intervals": intervals,
                    "margins": margins,
                    "extra": extra,
                    "targets": {k: bool(v) for k, v in targets.items()},
                    "pairs": len(cur),
                    "size": args.size,
                    "data": data,
                    "model": args.model,
                    "dpm": args.dpm,
                    "steps": full.config.steps,
                    "t_theta": full.config.t_theta,
                    "noise_scale": full.config.noise_scale,
                    "w_theta": full.config.w_theta,
                    "upsample": full.resolution.mode,
                    "canonicalise": full.config.canonicalise,
                    "veil_correction": full.config.veil_correction,
                    "input_blend": full.config.input_blend,
                    "bootstrap": args.bootstrap,
                    "seed": args.seed,
                    "severity": args.severity,
                    "command": "python benchmarks/quality.py " + " ".join(sys.argv[1:]),
                    "backend": args.backend,
                    "decoder": args.decoder,
                },
                indent=2,
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
