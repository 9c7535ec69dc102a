"""``flowdec calibrate``: set the eq. 12 threshold ``w_theta`` of a model from clean held-out pairs.

The paper's ``w_theta = 0.25`` belongs to its own latent space. Eq. 12 divides by the per-action
centroid variance, so on a clean pair whose c1 outputs move as the action predicts, ``w`` is about
1, not 0.25: with that value the c3 pass would run on every frame, clean or not, and double the
latency. Calibration makes the threshold mean the same thing in any latent space: ``w_theta`` is
the ``--quantile`` of ``w`` over clean held-out pairs (neither trained on nor used for
evaluation: the shipped model used val_seen and is evaluated on val_unseen), so the c3 pass runs on
about ``1 - quantile`` of clean frames and on every frame whose decorrupted motion is less
plausible than that.

For each clean (action, current, previous) pair FlowDec decorrupts the previous frame as a first
frame and then the current one with the action (c1 only, ``w_theta = inf``), which gives the
pair's ``w`` exactly as inference computes it. ``--write`` stores the threshold and the
calibration record in the model's ``flowdec_config.json``.

Example::

    flowdec calibrate --model runs/flow --data data/pairs-val_seen --pairs 512 --write
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterable
from pathlib import Path

import numpy as np
from tqdm import tqdm

from flowdec.data import FramePair
from flowdec.errors import ConfigError


def clean_pair_distances(
    flowdec, pairs: Iterable[FramePair], max_pairs: int, batch: int = 16, progress: bool = True
) -> np.ndarray:
    """eq. 12 distances ``w`` of ``flowdec``'s c1 outputs on up to ``max_pairs`` pairs, shape (N,).

    Pairs whose action is STOP are skipped (the frame does not change, so their centroid is
    degenerate and says nothing about the threshold). Each pair is an episode of its own with a
    start-noise seed of its own (from its index and ``flowdec``'s episode seed), so the distances
    cover one noise draw per pair.
    """
    from flowdec.actions import AtomicAction
    from flowdec.decorruptor import independent_seeds

    if not flowdec.config.temporal_filter or flowdec.centroids is None:
        raise ConfigError(
            "calibration needs the temporal filter and its action centroids "
            "(temporal_filter=True; `flowdec centroids` builds them)"
        )
    distances: list[float] = []
    buf: list[FramePair] = []
    bar = tqdm(total=max_pairs, desc="calibrate w_theta", unit="pair", disable=not progress)

    def flush() -> None:
        if not buf:
            return
        ids = [("calibrate", k) for k in range(len(buf))]
        first = len(distances)
        seeds = independent_seeds(flowdec.seed, range(first, first + len(buf)))
        flowdec.reset_streams(ids, seeds=seeds)
        flowdec.restore_batch([p.previous for p in buf], [None] * len(buf), ids)
        result = flowdec.restore_batch([p.current for p in buf], [p.action for p in buf], ids)
        for stream in ids:
            flowdec.end_stream(stream)
        for s in result.stats:
            if s.w is None:
                raise ConfigError(f"no eq. 12 distance for stream {s.stream}: is it a first frame?")
            distances.append(float(s.w))
        bar.update(len(buf))
        buf.clear()

    for pair in pairs:
        if len(distances) + len(buf) >= max_pairs:
            break
        if not isinstance(pair, FramePair):
            raise ConfigError(f"pairs must be FramePair, got {type(pair).__name__}")
        if pair.action is AtomicAction.STOP:
            continue
        buf.append(pair)
        if len(buf) >= batch:
            flush()
    flush()
    bar.close()
    if not distances:
        raise ConfigError("no non-STOP pairs were read")
    return np.asarray(distances, dtype=np.float64)


def calibration_record(distances: np.ndarray, quantile: float, source: str) -> dict:
    """The threshold and the summary of the distances it was taken from."""
    if not 0.0 < quantile < 1.0:
        raise ConfigError(f"quantile must lie in (0, 1), got {quantile}")
    qs = (0.1, 0.25, 0.5, 0.75, 0.9, 0.95, 0.99)
    return {
        "w_theta": float(np.quantile(distances, quantile)),
        "quantile": quantile,
        "pairs": int(distances.size),
        "data": source,
        "w_quantiles": {str(q): round(float(np.quantile(distances, q)), 4) for q in qs},
    }


def write_calibration(model_dir: str | Path, record: dict) -> None:
    """Store ``record["w_theta"]`` and the record itself in the model's ``flowdec_config.json``."""
    from flowdec.checkpoint import FORMAT_VERSION, read_versioned_json, write_json
    from flowdec.filter import CONFIG_FILE, MODEL_FORMAT

    path = Path(model_dir) / CONFIG_FILE
    meta = read_versioned_json(path, FORMAT_VERSION, MODEL_FORMAT, "model")
    meta["flowdec"]["w_theta"] = record["w_theta"]
    meta.setdefault("extra", {})["w_theta_calibration"] = record
    write_json(path, meta)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from flowdec.argtypes import existing_dir, positive_int, unit_interval

    p.add_argument("--model", type=existing_dir, required=True, help="FlowDec model folder")
    p.add_argument(
        "--data", action="append", type=existing_dir, required=True, help="clean held-out pairs"
    )
    p.add_argument(
        "--pairs", type=positive_int, default=512, help="pairs to measure (STOP excluded)"
    )
    p.add_argument(
        "--quantile", type=unit_interval, default=0.9, help="w_theta = this quantile of w"
    )
    p.add_argument(
        "--steps", type=positive_int, default=None, help="Euler steps (None: the model's)"
    )
    p.add_argument("--batch", type=positive_int, default=16, help="pairs per batch")
    p.add_argument("--seed", type=int, default=0, help="pair order and FlowDec noise")
    p.add_argument("--threads", type=positive_int, default=None, help="torch CPU threads")
    p.add_argument("--write", action="store_true", help="store w_theta in the model's config")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    import torch

    from flowdec.filter import FlowDec
    from flowdec.training.train_flow import _iter_all

    if args.threads:
        torch.set_num_threads(args.threads)
    overrides = {"w_theta": float("inf"), "seed": args.seed}
    if args.steps:
        overrides["steps"] = args.steps
    flowdec = FlowDec.from_pretrained(args.model, **overrides)
    distances = clean_pair_distances(
        flowdec,
        _iter_all(args.data, args.seed),
        args.pairs,
        batch=args.batch,
        progress=not args.no_progress,
    )
    record = calibration_record(distances, args.quantile, ",".join(args.data))
    record["steps"] = flowdec.config.steps
    record["noise_scale"] = flowdec.config.noise_scale
    record["seed"] = args.seed
    if args.write:
        write_calibration(args.model, record)
    print(json.dumps(record, indent=2))
    return 0
