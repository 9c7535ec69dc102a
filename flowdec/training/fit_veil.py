"""Fit the veil correction (:mod:`flowdec.veil`) on clean training frames: ``flowdec fit-veil``.

Under the model folder's own training protocol (its ``training.json``; ``--protocol`` with
``--out``), never the evaluation code. Each clean frame is corrupted ``--variants`` times, rounded
to uint8 and passed through the contrast canonicaliser, as FlowDec sees a frame; each clean frame
is also kept once as itself. Targets: the clean frame for the protocol's veil branches
(:data:`VEIL_BRANCHES`), the corrupted frame itself for every other branch, so the correction
learns to take veils off and to leave everything else to the flow.

- *family-aware*: :class:`~flowdec.augment_family.FamilyCorruptor` (the project's own haze,
  snow, photometric, noise, compression and blur models); veil branches haze, snow, photometric.
- *held-out*: the release's recipe (:class:`~flowdec.augment.TrainingCorruptor`); veil branches
  ``pixmix`` (mixing pictures laid over the frame, added or multiplied) and ``simsiam`` (colour
  jitter, grayscale, blur, noise). With ``simsiam`` alone the map learned little (it gated 42%
  of those frames and took fog 0.1 dB below its input on 64 val_seen pairs); with ``pixmix`` it
  learns to take a bright layer off, which is what snow's whitening is.

The loss is the mean squared error of the gated map on ``--pixels`` random pixels per frame,
plus a small cross-entropy that teaches the gate which frames carry a veil. Finally
``gate_low`` is set to the ``--keep-quantile`` quantile of the gate logit over the frames
without a veil (clean ones and those of the flow's branches), so that share of them is left
exactly as it is.

Example (what the shipped folders' ``veil/`` were fitted with; each under its own protocol)::

    flowdec fit-veil --data data/pairs-train --frames 10000 --variants 2 \
        --model flowdec/pretrained/flowdec-miniworld-128-family
    flowdec fit-veil --data data/pairs-train --frames 10000 --variants 2 \
        --model flowdec/pretrained/flowdec-miniworld-128
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from flowdec.canonical import make_canonicaliser
from flowdec.errors import ConfigError
from flowdec.training.protocols import PROTOCOLS, corrupt_frames, protocol_corruptor
from flowdec.veil import (
    VEIL_SUBDIR,
    VeilConfig,
    VeilCorrector,
    VeilNet,
    blend,
    frame_features,
)

#: per protocol, the training branches whose target is the clean frame
VEIL_BRANCHES: dict[str, tuple[str, ...]] = {
    "family-aware": ("haze", "snow", "photometric"),
    "held-out": ("pixmix", "simsiam"),
}


def veil_training_set(
    frames: np.ndarray,
    variants: int = 2,
    seed: int = 0,
    pixels: int = 512,
    family: dict | None = None,
    chunk: int = 256,
    progress: bool = True,
    protocol: str = "family-aware",
    veil_branches: tuple[str, ...] | None = None,
) -> dict[str, np.ndarray]:
    """Features, sampled pixels and branches of corrupted copies of clean ``frames``.

    Args:
        frames: (N, H, W, 3) uint8 clean frames.
        variants: corrupted copies per frame (each frame is also kept once, clean).
        seed: seeds the corruptions and the pixel sampling.
        pixels: pixels sampled per frame for the loss.
        family: :class:`~flowdec.augment_family.FamilyCorruptionConfig` fields that differ
            from its defaults (family-aware only).
        protocol: one of :data:`~flowdec.training.protocols.PROTOCOLS`.
        veil_branches: the protocol's branches whose target is clean (default
            :data:`VEIL_BRANCHES`).

    Returns:
        ``features`` (M, 72) float32, ``inputs`` / ``targets`` (M, pixels, 3) uint8,
        ``branches`` (M,) int64 (indices into ``branch_names``; 0 is clean), ``veiled`` (M,)
        bool (the target is the clean frame), ``branch_names``, and the ``protocol`` and
        ``veil_branches`` used (for the record), ``M = N * (variants + 1)``.
    """
    if frames.ndim != 4 or frames.dtype != np.uint8 or frames.shape[-1] != 3 or not len(frames):
        raise ConfigError(f"need (N, H, W, 3) uint8 clean frames, got {frames.shape}")
    if variants < 1 or pixels < 1:
        raise ConfigError(f"variants and pixels must be >= 1, got {variants} and {pixels}")
    corruptor, description = protocol_corruptor(protocol, seed=seed, family=family)
    names = list(description["branches"])
    veil_branches = tuple(veil_branches or VEIL_BRANCHES[protocol])
    unknown = [b for b in veil_branches if b not in names or b == "clean"]
    if unknown:
        raise ConfigError(
            f"veil branches {unknown} are not {protocol} corruption branches {names[1:]}"
        )
    veil_ids = [names.index(b) for b in veil_branches]
    canon = make_canonicaliser("contrast")
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    n, h, w, _ = frames.shape
    feats, inputs, targets, branches = [], [], [], []
    steps = [(v, i) for v in range(variants + 1) for i in range(0, n, chunk)]
    for v, i in tqdm(steps, desc="veil training set", disable=not progress):
        clean = frames[i : i + chunk]
        if v == variants:  # the clean copy
            seen, branch = clean, np.zeros(len(clean), dtype=np.int64)
        else:
            seen, branch = corrupt_frames(corruptor, clean, gen)
        seen = canon(seen)[0]
        idx = rng.integers(0, h * w, (len(clean), pixels))[..., None]
        seen_px = np.take_along_axis(seen.reshape(len(clean), -1, 3), idx, axis=1)
        clean_px = np.take_along_axis(clean.reshape(len(clean), -1, 3), idx, axis=1)
        veiled = np.isin(branch, veil_ids)[:, None, None]
        feats.append(frame_features(seen))
        inputs.append(seen_px)
        targets.append(np.where(veiled, clean_px, seen_px))
        branches.append(branch)
    branches = np.concatenate(branches)
    return {
        "features": np.concatenate(feats),
        "inputs": np.concatenate(inputs),
        "targets": np.concatenate(targets),
        "branches": branches,
        "veiled": np.isin(branches, veil_ids),
        "branch_names": np.asarray(names),
        "protocol": protocol,
        "veil_branches": veil_branches,
    }


def fit_veil(
    data: dict[str, np.ndarray],
    hidden: int = 64,
    epochs: int = 200,
    batch_size: int = 256,
    lr: float = 1e-3,
    seed: int = 0,
    keep_quantile: float = 0.995,
    gate_span: float = 2.0,
    val_share: float = 0.1,
    progress: bool = True,
) -> VeilCorrector:
    """Fit a :class:`VeilCorrector` on :func:`veil_training_set`'s output.

    ``gate_low`` is the ``keep_quantile`` quantile of the gate logit over the rows without a
    veil (clean and the flow's branches), ``gate_high = gate_low + gate_span``. The record holds
    the held-back rows' mean squared error (fitted and identity) and the share of clean, veiled
    and other corrupted rows the gate opens for.
    """
    if not 0.0 < keep_quantile < 1.0:
        raise ConfigError(f"keep_quantile must lie in (0, 1), got {keep_quantile}")
    if gate_span <= 0 or not 0.0 <= val_share < 1.0:
        raise ConfigError(
            f"need gate_span > 0 and 0 <= val_share < 1, got {gate_span}, {val_share}"
        )
    torch.manual_seed(seed)
    feats = torch.from_numpy(data["features"]).float()
    inputs = torch.from_numpy(data["inputs"]).float() / 255.0
    targets = torch.from_numpy(data["targets"]).float() / 255.0
    branches = data["branches"]
    veil_rows = data["veiled"]
    veiled = torch.from_numpy(veil_rows).float()
    net = VeilNet(hidden)
    net.fit_normalisation(feats)
    perm = torch.randperm(len(feats), generator=torch.Generator().manual_seed(seed))
    n_val = int(len(feats) * val_share)
    val, train = perm[:n_val], perm[n_val:]
    opt = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=1e-5)
    bce = torch.nn.BCEWithLogitsLoss()
    t0 = time.perf_counter()
    for _ in tqdm(range(epochs), desc="fit veil", disable=not progress):
        order = train[torch.randperm(len(train))]
        for i in range(0, len(order), batch_size):
            j = order[i : i + batch_size]
            params = net(feats[j])
            out = blend(inputs[j], params, torch.sigmoid(params[:, 12]).view(-1, 1, 1))
            loss = ((out - targets[j]) ** 2).mean() + 0.01 * bce(params[:, 12], veiled[j])
            opt.zero_grad()
            loss.backward()
            opt.step()
    net.eval()
    with torch.no_grad():
        logits = torch.cat([net(feats[i : i + 4096])[:, 12] for i in range(0, len(feats), 4096)])
    clean = branches == 0
    low = float(np.quantile(logits.numpy()[~veil_rows], keep_quantile))
    config = VeilConfig(hidden=hidden, gate_low=low, gate_high=low + gate_span)
    corrector = VeilCorrector(net, config)
    with torch.no_grad():
        params = net(feats[val])
        out = blend(inputs[val], params, corrector.gates(params).view(-1, 1, 1))
        val_mse = float(((out - targets[val]) ** 2).mean()) if n_val else None
        identity_mse = float(((inputs[val] - targets[val]) ** 2).mean()) if n_val else None
    opened = (logits > low).numpy()
    other = ~clean & ~veil_rows
    corrector.record = {
        "protocol": data["protocol"],
        "veil_branches": list(data["veil_branches"]),
        "rows": int(len(feats)),
        "val_rows": n_val,
        "hidden": hidden,
        "epochs": epochs,
        "batch_size": batch_size,
        "lr": lr,
        "seed": seed,
        "keep_quantile": keep_quantile,
        "gate_span": gate_span,
        "val_mse": val_mse,
        "val_identity_mse": identity_mse,
        "gate_opens_on": {
            "clean": float(opened[clean].mean()),
            "veil_branches": float(opened[veil_rows].mean()),
            "other_corruptions": float(opened[other].mean()) if other.any() else None,
        },
        "fit_s": round(time.perf_counter() - t0, 1),
    }
    return corrector


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="a `flowdec collect` folder of clean pairs")
    dest = p.add_mutually_exclusive_group(required=True)
    dest.add_argument("--out", help="write the veil folder here")
    dest.add_argument(
        "--model",
        help="a FlowDec model folder: write MODEL/veil/ and switch its veil_correction on",
    )
    p.add_argument("--frames", type=int, default=10000, help="clean frames read")
    p.add_argument("--variants", type=int, default=2, help="corrupted copies per frame")
    p.add_argument("--pixels", type=int, default=512, help="pixels per frame in the loss")
    p.add_argument("--hidden", type=int, default=64)
    p.add_argument("--epochs", type=int, default=200)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument(
        "--keep-quantile",
        type=float,
        default=0.995,
        help="share of training frames without a veil that the gate leaves exactly as they are",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument(
        "--family-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a FamilyCorruptionConfig field (repeatable), as in train-flow",
    )
    p.add_argument(
        "--protocol",
        choices=PROTOCOLS,
        default=None,
        help="with --out: the training protocol (default family-aware); with --model the "
        "folder's own protocol is used, and a different one here is an error",
    )
    p.add_argument(
        "--veil-branches",
        nargs="+",
        default=None,
        help="training branches whose target is the clean frame (default: the protocol's)",
    )


def run(args: argparse.Namespace) -> int:
    from flowdec.checkpoint import read_json, write_json
    from flowdec.filter import CONFIG_FILE
    from flowdec.training.frames import collected_frames
    from flowdec.training.protocols import model_protocol, parse_family_settings

    torch.set_num_threads(args.threads)
    family = parse_family_settings(args.family_set)
    meta, protocol = None, args.protocol or "family-aware"
    if args.model:
        protocol = model_protocol(Path(args.model))
        if args.protocol not in (None, protocol):
            raise ConfigError(
                f"{args.model}'s flow was trained {protocol} (its training.json), not "
                f"{args.protocol}: its veil is fitted under its own protocol"
            )
        meta = read_json(Path(args.model) / CONFIG_FILE)
    wall0 = time.perf_counter()
    frames = collected_frames(args.data, max_frames=args.frames, seed=args.seed)
    data = veil_training_set(
        frames, args.variants, args.seed, args.pixels, family, protocol=protocol,
        veil_branches=tuple(args.veil_branches) if args.veil_branches else None,
    )  # fmt: skip
    corrector = fit_veil(
        data, args.hidden, args.epochs, lr=args.lr, seed=args.seed,
        keep_quantile=args.keep_quantile,
    )  # fmt: skip
    corrector.record.update(
        {
            "data": str(args.data),
            "frames": int(len(frames)),
            "variants": args.variants,
            "pixels": args.pixels,
            "family": family,
            "wall_s": round(time.perf_counter() - wall0, 1),
            "machine": f"{platform.machine()}, {torch.get_num_threads()} threads",
            "torch": torch.__version__,
        }
    )
    if meta is not None:
        where = corrector.save(Path(args.model) / VEIL_SUBDIR)
        meta["flowdec"]["veil_correction"] = True
        meta.setdefault("extra", {})["veil"] = corrector.record
        write_json(Path(args.model) / CONFIG_FILE, meta)
    else:
        where = corrector.save(args.out)
    opens = corrector.record["gate_opens_on"]
    print(
        f"veil correction -> {where}: held-back MSE {corrector.record['val_mse']:.5f} "
        f"(identity {corrector.record['val_identity_mse']:.5f}); gate opens on "
        f"{opens['veil_branches']:.1%} of veiled, {opens['clean']:.1%} of clean, "
        f"{opens['other_corruptions']:.1%} of other corrupted training frames"
    )
    return 0
