"""Tune the classical baselines (nlm, bilateral, median) by PSNR on MiniWorld frames.

Frames: random walks in stock MiniWorld envs (ThreeRooms, Maze) rendered headless at 128x128;
every 4th frame is kept. The first half of the frames (env seeds 0-1) picks the parameters by
mean PSNR under ``gaussian_noise`` severity 3, the second half (env seeds 2-3) reports them.

Run: ``nice -n 10 .venv/bin/python benchmarks/tune_classical.py`` (about 2 minutes on 2 cores);
``--report-all`` skips tuning and prints the defaults' PSNR on every corruption.

Measured (2-core CPU, 32 tuning + 32 test frames, gaussian_noise severity 3; noisy input 15.21 dB
tune / 15.10 dB test):

- nlm: h = h_color = 25 (template 7, search 21): 26.06 dB tune, 28.67 dB test (OpenCV's own
  defaults h = h_color = 10 leave the noise: 15.2 dB); 56 ms/frame at 128x128
- bilateral: diameter 15, sigma_color 200, sigma_space 3: 26.34 dB tune, 28.25 dB test; 1.4 ms
- median: kernel 7: 23.37 dB tune, 25.83 dB test; 1.6 ms

(timings on the shared, busy machine). Bilateral's optimum is close to a plain Gaussian blur.
"""

from __future__ import annotations

import argparse
import itertools
import os
import time

import numpy as np
from tqdm import tqdm

from evaluation.corruptions import corrupt
from evaluation.metrics import psnr
from flowdec.baselines import BilateralDecorruptor, MedianDecorruptor, NLMDecorruptor

ENVS = ("MiniWorld-ThreeRooms-v0", "MiniWorld-Maze-v0")


def miniworld_frames(env_seeds: list[int], per_env: int, size: int = 128) -> list[np.ndarray]:
    """RGB frames from random walks in stock MiniWorld environments (headless)."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import pyglet

    pyglet.options["headless"] = True
    import gymnasium as gym
    import miniworld  # noqa: F401 -- registers the envs

    frames = []
    for env_id in ENVS:
        env = gym.make(env_id, obs_width=size, obs_height=size)
        for seed in env_seeds:
            obs, _ = env.reset(seed=seed)
            env.action_space.seed(seed)
            rng = np.random.default_rng(seed)
            kept = 0
            for step in range(10_000):
                # mostly forward with some turns, so the walk sees rooms and not only walls
                action = 2 if rng.random() < 0.6 else int(rng.integers(0, 2))
                obs, _, terminated, truncated, _ = env.step(action)
                if terminated or truncated:
                    obs, _ = env.reset(seed=seed + 1000 + step)
                if step % 4 == 0:
                    frames.append(np.ascontiguousarray(obs))
                    kept += 1
                    if kept == per_env:
                        break
        env.close()
    return frames


def mean_psnr(decorruptor, pairs) -> float:
    return float(np.mean([psnr(decorruptor.decorrupt(noisy), clean) for clean, noisy in pairs]))


def report_all(frames: list[np.ndarray], severity: int) -> None:
    """Mean PSNR (dB) of the corrupted input and of each default baseline, per corruption."""
    from evaluation.corruptions import PAPER_CORRUPTIONS

    decs = {
        "nlm": NLMDecorruptor(),
        "bilateral": BilateralDecorruptor(),
        "median": MedianDecorruptor(),
    }
    print(f"{len(frames)} frames, severity {severity}")
    print(f"{'corruption':18s} {'input':>7s} " + " ".join(f"{n:>9s}" for n in decs))
    print(
        f"{'clean':18s} {'inf':>7s} "
        + " ".join(
            f"{np.mean([psnr(d.decorrupt(f), f) for f in frames]):9.2f}" for d in decs.values()
        )
    )
    for name in tqdm(PAPER_CORRUPTIONS, desc="corruptions", leave=False):
        pairs = [(f, corrupt(f, name, severity, seed=i)) for i, f in enumerate(frames)]
        row = [np.mean([psnr(n, c) for c, n in pairs])]
        row += [mean_psnr(d, pairs) for d in decs.values()]
        tqdm.write(f"{name:18s} {row[0]:7.2f} " + " ".join(f"{v:9.2f}" for v in row[1:]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--per-env", type=int, default=8, help="frames per env and seed")
    parser.add_argument("--corruption", default="gaussian_noise")
    parser.add_argument("--severity", type=int, default=3)
    parser.add_argument(
        "--report-all",
        action="store_true",
        help="skip tuning; PSNR of the default baselines on every corruption (test frames)",
    )
    args = parser.parse_args()
    import cv2

    cv2.setNumThreads(1)

    def noisy_pairs(frames, offset):
        return [
            (f, corrupt(f, args.corruption, args.severity, seed=offset + i))
            for i, f in enumerate(frames)
        ]

    if args.report_all:
        report_all(miniworld_frames([2, 3], args.per_env), args.severity)
        return
    tune = noisy_pairs(miniworld_frames([0, 1], args.per_env), 0)
    test = noisy_pairs(miniworld_frames([2, 3], args.per_env), 10_000)
    print(f"{len(tune)} tuning and {len(test)} test frames, {args.corruption} s{args.severity}")
    print(
        f"noisy input PSNR: tune {np.mean([psnr(n, c) for c, n in tune]):.2f} dB, "
        f"test {np.mean([psnr(n, c) for c, n in test]):.2f} dB"
    )

    grids = {
        "nlm": (
            NLMDecorruptor,
            [
                dict(h=h, h_color=hc)
                for h, hc in itertools.product(
                    (6, 12, 18, 22, 25, 28, 31, 36), (6, 12, 18, 22, 25, 28, 31, 36)
                )
            ],
        ),
        "bilateral": (
            BilateralDecorruptor,
            [
                dict(diameter=d, sigma_color=sc, sigma_space=ss)
                for d, sc, ss in itertools.product(
                    (5, 7, 9, 11, 15), (50, 100, 150, 200, 300), (3.0, 5.0, 8.0, 12.0)
                )
            ],
        ),
        "median": (MedianDecorruptor, [dict(kernel_size=k) for k in (3, 5, 7, 9)]),
    }
    for name, (cls, grid) in grids.items():
        scores = [(mean_psnr(cls(**kw), tune), kw) for kw in tqdm(grid, desc=name)]
        best_score, best = max(scores, key=lambda s: s[0])
        default_test = mean_psnr(cls(), test)
        dec = cls()
        start = time.perf_counter()
        for _, noisy in test:
            dec.decorrupt(noisy)
        ms = 1000 * (time.perf_counter() - start) / len(test)
        print(
            f"{name}: best {best} tune {best_score:.2f} dB, test {mean_psnr(cls(**best), test):.2f}"
            f" dB; defaults {dec.config.to_dict()} test {default_test:.2f} dB, {ms:.1f} ms/frame"
        )


if __name__ == "__main__":
    main()
