"""Fit a model folder's input blend (:mod:`flowdec.input_blend`): ``flowdec fit-blend``.

The blend is fitted on the folder's own restorations under the folder's own training protocol
(its ``training.json``: family-aware corruptions from
:class:`~flowdec.augment_family.FamilyCorruptor`, or the held-out recipe of
:class:`~flowdec.augment.TrainingCorruptor` for a held-out folder or one whose card predates
protocols), never the evaluation code. Each clean frame of each ``--data`` collection is
corrupted ``--variants`` times and also kept once as itself; the model (input blend off, its
other settings as shipped) restores each as the first frame of an episode of its own, with its
own start-noise seed; the regressors are computed from the encoded, the restored, the
canonicalised and the agent's frame, and ``--pixels`` random pixels per frame of them and of the
clean frame are kept. The MLP then minimises the mean log squared error of the blended pixels to
the clean ones. A collection at another frame size (``flowdec collect --frame-size 224``)
teaches the size term. ``--no-block-features`` and ``--terms`` set
:class:`~flowdec.input_blend.BlendConfig`'s ``block_features`` and ``terms`` (the first five
regressors are always computed, ``veil`` and ``deblock`` only when named); a ``--set-cache`` file
holds the features of the config it was built with.

Examples (what the shipped folders' ``blend/`` were fitted with; see their model cards; the
held-out one without ``raw``, which under that recipe learned to undo the contrast stretch)::

    flowdec fit-blend --model flowdec/pretrained/flowdec-miniworld-128-family \\
        --data data/pairs-train data/pairs-train-224 --frames 3000 2000 --variants 2
    flowdec fit-blend --model flowdec/pretrained/flowdec-miniworld-128 \\
        --data data/pairs-train data/pairs-train-224 --frames 3000 1000 --variants 2 \\
        --terms low mid high smooth
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from flowdec.decorruptor import independent_seeds
from flowdec.errors import ConfigError
from flowdec.input_blend import (
    BLEND_SUBDIR,
    BLEND_TERMS,
    FIRST_TERMS,
    BlendConfig,
    InputBlend,
    blend_features,
    blend_regressors,
    block_grid_features,
)
from flowdec.training.protocols import corrupt_frames, model_protocol, protocol_corruptor
from flowdec.veil import frame_features


def blend_training_set(
    fd,
    frames: np.ndarray,
    protocol: str,
    variants: int = 2,
    seed: int = 0,
    pixels: int = 1024,
    config: BlendConfig | None = None,
    family: dict | None = None,
    chunk: int = 16,
    progress: bool = True,
) -> dict[str, np.ndarray]:
    """Features, sampled regressors and errors of ``fd``'s restorations of corrupted copies of
    clean ``frames``.

    Args:
        fd: a :class:`~flowdec.filter.FlowDec` with its input blend off.
        frames: (N, H, W, 3) uint8 clean frames.
        protocol: ``"held-out"`` or ``"family-aware"`` (:mod:`flowdec.training.protocols`).
        variants: corrupted copies per frame (each frame is also kept once, clean).
        seed: seeds the corruptions, the start noise and the pixel sampling.
        pixels: pixels sampled per frame for the loss.

    Returns:
        ``features`` (M, F) float32, ``regressors`` (M, pixels, K, 3) float16, ``errors``
        (M, pixels, 3) float16 (clean minus restored, 0-255 units), ``branches`` (M,) int64
        (indices into ``branch_names``; 0 is clean) and ``branch_names``, ``M = N (variants+1)``.
    """
    if frames.ndim != 4 or frames.dtype != np.uint8 or frames.shape[-1] != 3 or not len(frames):
        raise ConfigError(f"need (N, H, W, 3) uint8 clean frames, got {frames.shape}")
    if variants < 1 or pixels < 1:
        raise ConfigError(f"variants and pixels must be >= 1, got {variants} and {pixels}")
    if fd.blend is not None:
        raise ConfigError("fit the blend on a FlowDec whose input blend is off")
    config = config or BlendConfig()
    corruptor, description = protocol_corruptor(protocol, seed=seed, family=family)
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    n, h, w, _ = frames.shape
    feats, regs, errs, branches = [], [], [], []
    steps = [(v, i) for v in range(variants + 1) for i in range(0, n, chunk)]
    fd.reset(seed=seed)
    for k, (v, i) in enumerate(tqdm(steps, desc="blend training set", disable=not progress)):
        clean = frames[i : i + chunk]
        if v == variants:  # the clean copy
            seen, branch = clean, np.zeros(len(clean), dtype=np.int64)
        else:
            seen, branch = corrupt_frames(corruptor, clean, gen)
        ids = list(range(len(clean)))
        fd.reset_streams(ids, seeds=independent_seeds(seed, [k * chunk + j for j in ids]))
        restored = fd.restore_batch(seen, [None] * len(ids), ids).frames
        source, gains, gates, stats, canonical = fd.prepare(seen)
        if stats is None:  # neither veil nor blend on: the statistics the blend will read
            stats = frame_features(source)
        grid = block_grid_features(seen) if config.reads_block_grid else None
        r = blend_regressors(source, restored, config, seen, canonical, grid)
        feats.append(blend_features(stats, r, config, gains, gates, seen, grid))
        idx = rng.integers(0, h * w, (len(clean), pixels))
        flat = r.reshape(len(clean), config.num_regressors, h * w, 3)
        regs.append(
            np.take_along_axis(flat, idx[:, None, :, None], axis=2)
            .transpose(0, 2, 1, 3)
            .astype(np.float16)
        )
        err = clean.astype(np.float32) - restored.astype(np.float32)
        errs.append(
            np.take_along_axis(err.reshape(len(clean), -1, 3), idx[..., None], axis=1).astype(
                np.float16
            )
        )
        branches.append(branch)
    return {
        "features": np.concatenate(feats),
        "regressors": np.concatenate(regs),
        "errors": np.concatenate(errs),
        "branches": np.concatenate(branches),
        "branch_names": np.asarray(description["branches"]),
    }


def _blended_error(weights: torch.Tensor, regs: torch.Tensor, errs: torch.Tensor) -> torch.Tensor:
    """Per-row mean squared error (0-255 units) of ``sum_k w_k R_k`` against ``errs``."""
    pred = torch.einsum("bk,bpkc->bpc", weights, regs)
    return ((pred - errs) ** 2).mean(dim=(1, 2))


def _psnr(mse: np.ndarray) -> float:
    """Mean per-row PSNR (dB, capped at 100 as in ``benchmarks/quality.py``) of row MSEs."""
    return float(np.mean(np.minimum(10 * np.log10(255.0**2 / np.maximum(mse, 1e-10)), 100.0)))


def fit_blend(
    data: dict[str, np.ndarray],
    config: BlendConfig | None = None,
    epochs: int = 150,
    batch_size: int = 256,
    lr: float = 2e-3,
    seed: int = 0,
    val_share: float = 0.1,
    progress: bool = True,
) -> InputBlend:
    """Fit an :class:`InputBlend` on :func:`blend_training_set`'s output.

    The loss is the mean over frames of ``log(1 + MSE)`` (0-255 units), so that every frame's
    PSNR counts alike. The record holds, on the held-back rows and per branch, the mean PSNR of
    the sampled pixels for the restoration itself (``psnr_restored``), the agent's frame
    (``psnr_input``) and the fitted blend, and the median weights.
    """
    if not 0.0 <= val_share < 1.0 or epochs < 1:
        raise ConfigError(f"need 0 <= val_share < 1 and epochs >= 1, got {val_share}, {epochs}")
    config = config or BlendConfig()
    torch.manual_seed(seed)
    feats = torch.from_numpy(data["features"]).float()
    regs = torch.from_numpy(data["regressors"])
    errs = torch.from_numpy(data["errors"])
    if feats.shape[1] != config.num_features or regs.shape[2] != config.num_regressors:
        raise ConfigError(
            f"the training set has {feats.shape[1]} features and {regs.shape[2]} regressors per "
            f"frame, the blend config {config.num_features} and {config.num_regressors} "
            f"(block_features={config.block_features}, regressors={config.regressors}): build "
            "the set with the same config"
        )
    mask = torch.from_numpy(config.term_mask)
    net = InputBlend.build_net(config)
    net.fit_normalisation(feats)
    perm = torch.randperm(len(feats), generator=torch.Generator().manual_seed(seed))
    n_val = int(len(feats) * val_share)
    val, train = perm[:n_val], perm[n_val:]
    opt = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=1e-5)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs)
    t0 = time.perf_counter()
    for _ in tqdm(range(epochs), desc="fit blend", disable=not progress):
        order = train[torch.randperm(len(train))]
        for i in range(0, len(order), batch_size):
            j = order[i : i + batch_size]
            w = torch.sigmoid(net(feats[j])) * mask
            # the mean log error is the mean PSNR (up to sign and scale): a clean frame's small
            # error counts as much as a snowed one's large error
            loss = torch.log1p(_blended_error(w, regs[j].float(), errs[j].float())).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        sched.step()
    blend = InputBlend(net, config)
    rows = val if n_val else train
    with torch.no_grad():
        w = torch.sigmoid(net(feats[rows])) * mask
        r, e = regs[rows].float(), errs[rows].float()
        fitted = _blended_error(w, r, e).numpy()
        # the agent's frame: all of the encoded frame's bands and the raw term
        agent = torch.tensor([[t in ("low", "mid", "high", "raw") for t in config.regressors]])
        agent = agent.float().expand(len(rows), -1)
        as_input = _blended_error(agent, r, e).numpy()
        as_restored = (e**2).mean(dim=(1, 2)).numpy()
    names = [str(x) for x in data["branch_names"]]
    branch = data["branches"][rows.numpy()]
    per_branch = {}
    for b in np.unique(branch):
        m = branch == b
        per_branch[names[b]] = {
            "rows": int(m.sum()),
            "psnr_restored": round(_psnr(as_restored[m]), 2),
            "psnr_input": round(_psnr(as_input[m]), 2),
            "psnr_blend": round(_psnr(fitted[m]), 2),
            "median_weights": dict(
                zip(
                    config.regressors,
                    np.round(np.median(w.numpy()[m], axis=0), 3).tolist(),
                    strict=True,
                )
            ),
        }
    blend.record = {
        "rows": int(len(feats)),
        "val_rows": n_val,
        "epochs": epochs,
        "batch_size": batch_size,
        "lr": lr,
        "seed": seed,
        "pixels": int(regs.shape[1]),
        "held_back": per_branch,
        "fit_s": round(time.perf_counter() - t0, 1),
    }
    return blend


def _read_set(path: Path) -> dict[str, np.ndarray]:
    """A training set written by ``--set-cache`` (plain arrays, never pickles)."""
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except (OSError, ValueError) as err:
        raise ConfigError(f"cannot read the blend training set {path}: {err}") from None
    want = {"features", "regressors", "errors", "branches", "branch_names"}
    if set(data) != want:
        raise ConfigError(f"{path} holds {sorted(data)}, not a blend training set {sorted(want)}")
    return data


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, help="a FlowDec model folder: writes MODEL/blend/")
    p.add_argument(
        "--data", nargs="+", required=True, help="`flowdec collect` folders of clean pairs"
    )
    p.add_argument(
        "--frames", type=int, nargs="+", default=[3000], help="clean frames read per --data"
    )
    p.add_argument("--variants", type=int, default=2, help="corrupted copies per frame")
    p.add_argument("--pixels", type=int, default=1024, help="pixels per frame in the loss")
    p.add_argument("--hidden", type=int, default=64)
    p.add_argument(
        "--block-features",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="the MLP also reads the agent's frame's JPEG block grid (input_blend."
        "block_grid_features)",
    )
    p.add_argument(
        "--terms",
        nargs="+",
        choices=BLEND_TERMS,
        default=list(BLEND_TERMS),
        help="the regressors the blend may use (the others' weights are 0; the first five are "
        "always computed, veil and deblock only when named)",
    )
    p.add_argument("--epochs", type=int, default=150)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument(
        "--backend", choices=["torch", "onnxruntime"], default="onnxruntime",
        help="how the model restores the training frames (the same figures either way)",
    )  # fmt: skip
    p.add_argument(
        "--family-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a FamilyCorruptionConfig field (repeatable; family-aware folders only)",
    )
    p.add_argument(
        "--set-cache",
        default=None,
        help="an .npz file: the training set is read from it when it exists, else built and "
        "written there (refits with other MLP settings then skip the restorations)",
    )
    p.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    from flowdec.checkpoint import read_json, write_json
    from flowdec.filter import CONFIG_FILE, FlowDec
    from flowdec.training.frames import collected_frames
    from flowdec.training.protocols import parse_family_settings

    torch.set_num_threads(args.threads)
    model = Path(args.model)
    protocol = model_protocol(model)
    family = parse_family_settings(args.family_set)
    if family and protocol != "family-aware":
        raise ConfigError(f"{model} was trained {protocol}: --family-set does not apply")
    frames_per = list(args.frames)
    if len(frames_per) == 1:
        frames_per *= len(args.data)
    if len(frames_per) != len(args.data):
        raise ConfigError(f"--frames gives {len(frames_per)} counts for {len(args.data)} --data")
    later = tuple(t for t in BLEND_TERMS[len(FIRST_TERMS) :] if t in args.terms)
    config = BlendConfig(
        hidden=args.hidden,
        block_features=args.block_features,
        regressors=FIRST_TERMS + later,
        terms=tuple(args.terms),
    )
    wall0 = time.perf_counter()
    cache = Path(args.set_cache) if args.set_cache else None
    if cache is not None and cache.is_file():
        data = _read_set(cache)
    else:
        fd = FlowDec.from_pretrained(model, input_blend=False, backend=args.backend)
        parts = []
        for k, (folder, count) in enumerate(zip(args.data, frames_per, strict=True)):
            frames = collected_frames(folder, max_frames=count, seed=args.seed + k)
            parts.append(
                blend_training_set(
                    fd,
                    frames,
                    protocol,
                    args.variants,
                    args.seed + 1000 * k,
                    args.pixels,
                    config,
                    family,
                    progress=not args.no_progress,
                )  # fmt: skip
            )
        data = {k: np.concatenate([p[k] for p in parts]) for k in parts[0] if k != "branch_names"}
        data["branch_names"] = parts[0]["branch_names"]
        if cache is not None:
            np.savez(cache, **data)
    blend = fit_blend(
        data, config, args.epochs, lr=args.lr, seed=args.seed, progress=not args.no_progress
    )
    blend.record.update(
        {
            "protocol": protocol,
            "data": [str(d) for d in args.data],
            "frames": frames_per,
            "variants": args.variants,
            "family": family,
            "backend": args.backend,
            "set_cache": str(cache) if cache is not None else None,
            "wall_s": round(time.perf_counter() - wall0, 1),
            "machine": f"{platform.machine()}, {torch.get_num_threads()} threads",
            "torch": torch.__version__,
        }
    )
    where = blend.save(model / BLEND_SUBDIR)
    meta = read_json(model / CONFIG_FILE)
    meta["flowdec"]["input_blend"] = True
    meta.setdefault("extra", {})["input_blend"] = blend.record
    write_json(model / CONFIG_FILE, meta)
    print(f"input blend ({protocol}) -> {where}; held-back PSNR of the sampled pixels:")
    for name, row in blend.record["held_back"].items():
        print(
            f"  {name:>14}: restored {row['psnr_restored']:.2f}, input "
            f"{row['psnr_input']:.2f}, blend {row['psnr_blend']:.2f} dB; weights "
            f"{row['median_weights']}"
        )
    return 0
