"""Measurements of the embedded world: ``python -m evaluation.world.measure [--quick]``.

Prints (and writes as JSON with ``--out``): episodes per split, the path-length distribution,
rooms crossed, the chance of success of an agent that stops at a uniformly random navigable point
and of VLN-CE's random agent (68% forward, 15% each turn, 2% stop), the oracle's success rate,
and env steps per second at 128x128 and 224x224.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from tqdm import tqdm

from evaluation.world import OracleFollower, VLNEnv, episodes_for_split
from evaluation.world.splits import SPLITS, navgrid_for
from flowdec.actions import AtomicAction as A


def path_stats(episodes) -> dict:
    geo = np.array([e.info["geodesic_distance"] for e in episodes])
    rooms = np.array([e.info["rooms_crossed"] for e in episodes])
    words = np.array([len(e.instruction_text.split()) for e in episodes])
    return {
        "episodes": len(episodes),
        "scenes": len({e.scene_id for e in episodes}),
        "geodesic_m": {
            "mean": round(float(geo.mean()), 2),
            "percentiles_5_25_50_75_95": [
                round(float(v), 2) for v in np.percentile(geo, [5, 25, 50, 75, 95])
            ],
        },
        "geodesic_histogram_1m": np.histogram(geo, bins=np.arange(5, 15))[0].tolist(),
        "rooms_crossed": {
            int(k): int(v) for k, v in zip(*np.unique(rooms, return_counts=True), strict=True)
        },
        "instruction_words_mean": round(float(words.mean()), 1),
    }


def random_stop_success(episodes) -> float:
    """Mean over episodes of the fraction of navigable cells within the goal radius."""
    fracs = []
    for e in episodes:
        grid = navgrid_for(e.scene_id)
        goal = np.array(e.goal_position)[[0, 2]]
        values = grid.distance_field(goal).values[grid.navigable]
        fracs.append(float(np.mean(values <= e.goal_radius)))
    return float(np.mean(fracs))


def run_agent(env, episodes, policy, rng=None) -> dict:
    success, steps, start = 0, 0, time.perf_counter()
    for e in episodes:
        env.reset(e)
        while not env.episode_over:
            env.step(policy(rng))
        steps += env.steps
        success += int(env.called_stop and env.geodesic_distance() <= e.goal_radius)
    seconds = time.perf_counter() - start
    return {
        "success": round(success / len(episodes), 4),
        "episodes": len(episodes),
        "steps": steps,
        "steps_per_s": round(steps / seconds, 1),
    }


def steps_per_second(frame_size: int, episode, n: int = 300) -> float:
    env = VLNEnv(frame_size=frame_size)
    rng = np.random.default_rng(0)
    acts = [A.FORWARD_25, A.TURN_LEFT_15, A.TURN_RIGHT_15]
    env.reset(episode)
    start = time.perf_counter()
    for _ in range(n):
        if env.episode_over:
            env.reset(episode)
        env.step(acts[int(rng.integers(3))])
    rate = n / (time.perf_counter() - start)
    env.close()
    return round(rate, 1)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer episodes")
    parser.add_argument("--out", default=None, help="write the results as JSON here")
    args = parser.parse_args(argv)
    n = 40 if args.quick else None
    out: dict = {"splits": {}}
    for split in SPLITS:
        eps = episodes_for_split(split)
        out["splits"][split] = path_stats(eps)
    unseen = episodes_for_split("val_unseen", n)
    out["random_stop_success_val_unseen"] = round(random_stop_success(unseen), 4)
    rng = np.random.default_rng(0)
    probs = np.array([0.02, 0.68, 0.15, 0.15])
    acts = [A.STOP, A.FORWARD_25, A.TURN_LEFT_15, A.TURN_RIGHT_15]
    env = VLNEnv(frame_size=32, render_depth=False)
    out["random_agent_val_unseen"] = run_agent(
        env, unseen, lambda r: acts[int(r.choice(4, p=probs))], rng
    )
    for split in ("train", "val_unseen"):
        eps = episodes_for_split(split, n or 200)
        oracle = OracleFollower(env)
        out[f"oracle_{split}"] = run_agent(
            env, tqdm(eps, desc=f"oracle {split}"), lambda _r, o=oracle: o.action()
        )
    env.close()
    for size in (128, 224):
        out[f"env_steps_per_s_{size}"] = steps_per_second(size, unseen[0])
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            f.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
