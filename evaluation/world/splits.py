"""Episode generation on the houses' navigation grids, and the splits train / val_seen /
val_unseen.

An episode: a landmark is the goal ("... stop next to the blue ball"), the goal position is the
navigable cell nearest to it, the start is a navigable cell in another room at a geodesic distance
in ``EpisodeConfig.geodesic_range`` crossing a number of rooms in ``rooms_crossed``, with a random
heading; the reference path is the shortest path pulled taut, resampled every 0.25 m (one forward
step, like VLN-CE's dense ground-truth locations used for nDTW); the instruction describes it.

Splits, like R2R's: ``train`` and ``val_seen`` episodes share the training houses (house-00000 to
house-00199, drawn from different random streams), ``val_unseen`` uses houses never used in
training (house-10000 to house-10019): new layouts, object placements and texture combinations
from the same texture and object library. Files of all three ship in
``evaluation/world/data/<split>.json.gz`` (regenerate with ``python -m evaluation.world.splits``).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import os
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from evaluation.world.episodes import Episode, load_episodes, quaternion_from_heading, save_episodes
from evaluation.world.instructions import describe_path, room_sequence, rooms_crossed
from evaluation.world.navgrid import DistanceField, NavGrid
from evaluation.world.scenes import HouseConfig, generate_scene, scene_id_for_seed
from flowdec.errors import ConfigError

DATA_DIR = os.path.join(os.path.dirname(__file__), "data")


@dataclass(frozen=True)
class EpisodeConfig:
    """Episode difficulty. Lengths in metres.

    The goal radius is VLN-CE's success distance (3.0 m). Starts lie 5-14 m (geodesic) from the
    goal, one to three rooms away, so stopping anywhere at random rarely succeeds (measured by
    ``python -m evaluation.world.measure``) while the paths stay as long as R2R's (~10 m).
    """

    goal_radius: float = 3.0
    geodesic_range: tuple[float, float] = (5.0, 14.0)
    rooms_crossed: tuple[int, int] = (1, 3)
    reference_spacing: float = 0.25
    tries: int = 40

    @property
    def same_room_starts(self) -> bool:
        """Starts may lie in the goal's own room (only when ``rooms_crossed`` allows 0)."""
        return self.rooms_crossed[0] == 0

    def __post_init__(self) -> None:
        lo, hi = self.geodesic_range
        if not 0 < lo <= hi:
            raise ConfigError(f"geodesic_range must be 0 < low <= high, got {self.geodesic_range}")
        if self.rooms_crossed[0] > self.rooms_crossed[1] or self.rooms_crossed[0] < 0:
            raise ConfigError(f"rooms_crossed must be (low, high), got {self.rooms_crossed}")
        if self.goal_radius <= 0 or self.reference_spacing <= 0:
            raise ConfigError("goal_radius and reference_spacing must be positive")


@dataclass(frozen=True)
class SplitSpec:
    """Houses house-<first> .. house-<first + count - 1>, ``per_scene`` episodes each, drawn
    from random stream ``stream`` (different streams give different episodes in one house)."""

    first_scene: int
    num_scenes: int
    per_scene: int
    stream: int

    @property
    def scene_seeds(self) -> range:
        return range(self.first_scene, self.first_scene + self.num_scenes)


SPLITS: dict[str, SplitSpec] = {
    "train": SplitSpec(first_scene=0, num_scenes=200, per_scene=10, stream=1),
    "val_seen": SplitSpec(first_scene=0, num_scenes=200, per_scene=1, stream=2),
    "val_unseen": SplitSpec(first_scene=10000, num_scenes=20, per_scene=10, stream=3),
}


#: Named episode difficulties. ``"vlnce"`` (the default) is R2R-CE-like; ``"near"`` is the
#: calibrated curriculum on which the CPU-trained LM agent is trained and measured: 4-8 m from
#: the goal (beyond the 3 m radius, so stopping at the start fails), in the goal's room or one
#: room off. A split name with a suffix selects one: ``"val_unseen-near"``.
DIFFICULTIES: dict[str, EpisodeConfig] = {
    "vlnce": EpisodeConfig(),
    "near": EpisodeConfig(geodesic_range=(4.0, 8.0), rooms_crossed=(0, 1)),
}


#: Episodes per house where a difficulty differs from the split's default: the near curriculum's
#: train split holds 40 per house (8,000), enough oracle data for hundreds of thousands of frames.
PER_SCENE: dict[tuple[str, str], int] = {("train", "near"): 40}


def split_names() -> list[str]:
    """Every split name :func:`episodes_for_split` accepts ("val_unseen", "val_unseen-near"...)."""
    return [s if d == "vlnce" else f"{s}-{d}" for d in DIFFICULTIES for s in sorted(SPLITS)]


def parse_split(split: str) -> tuple[SplitSpec, str]:
    """``"val_unseen"`` -> (its houses, "vlnce"); ``"val_unseen-near"`` -> (..., "near")."""
    base, _, difficulty = split.partition("-")
    difficulty = difficulty or "vlnce"
    if base not in SPLITS or difficulty not in DIFFICULTIES or split.endswith("-vlnce"):
        raise ConfigError(f"unknown split {split!r}; known: {split_names()}")
    spec = SPLITS[base]
    if (base, difficulty) in PER_SCENE:
        spec = dataclasses.replace(spec, per_scene=PER_SCENE[base, difficulty])
    return spec, difficulty


def check_split(split: str) -> SplitSpec:
    return parse_split(split)[0]


@functools.lru_cache(maxsize=64)
def navgrid_for(scene_id: str, house_config: HouseConfig | None = None) -> NavGrid:
    """The (cached) navigation grid of a generated house."""
    return NavGrid(generate_scene(scene_id, house_config))


def resample(points: np.ndarray, spacing: float) -> np.ndarray:
    """(M, 2) the polyline through ``points`` sampled every ``spacing`` metres, ends included."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(1, int(math.ceil(s[-1] / spacing)))
    t = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])], axis=1)


def _r(v: float) -> float:
    return round(float(v), 4)


def generate_episodes(
    scene_id: str,
    num: int,
    stream: int,
    prefix: str,
    config: EpisodeConfig | None = None,
    house_config: HouseConfig | None = None,
) -> list[Episode]:
    """``num`` episodes in one house, deterministic in (scene_id, stream, config)."""
    config = config or EpisodeConfig()
    scene = generate_scene(scene_id, house_config)
    grid = navgrid_for(scene.scene_id, house_config)
    rng = np.random.default_rng(np.random.SeedSequence([scene.seed, stream, 0xE915]))
    centres = grid.navigable_centres()
    flat = np.flatnonzero(grid.navigable.ravel())
    cell_room = grid.room_index.ravel()[flat]
    fields: dict[int, tuple[np.ndarray, DistanceField]] = {}
    episodes: list[Episode] = []
    lo, hi = config.geodesic_range
    for k in range(num):
        for _try in range(config.tries):
            oi = int(rng.integers(len(scene.objects)))
            obj = scene.objects[oi]
            if oi not in fields:
                goal = grid.goal_cell_for(obj)
                fields[oi] = (goal, grid.distance_field(goal))
            goal, field = fields[oi]
            d = field.values.ravel()[flat]
            ok = (d >= lo) & (d <= hi)
            if not config.same_room_starts:
                ok &= cell_room != obj.room
            ok &= np.array([not scene.rooms[r].is_corridor for r in cell_room])
            candidates = np.flatnonzero(ok)
            if not len(candidates):
                continue
            start = centres[candidates[int(rng.integers(len(candidates)))]]
            dense = field.path_from(start)
            seq = room_sequence(grid, dense)
            crossed = rooms_crossed(scene, seq)
            if not config.rooms_crossed[0] <= crossed <= config.rooms_crossed[1]:
                continue
            heading = float(rng.uniform(-math.pi, math.pi))
            taut = field.smoothed_path_from(start)
            ref = resample(taut, config.reference_spacing)
            text = describe_path(scene, grid, dense, taut, heading, obj, rng)
            geo = float(field(start[None])[0])
            episodes.append(
                Episode(
                    episode_id=f"{prefix}-{scene.scene_id}-{k:03d}",
                    scene_id=scene.scene_id,
                    start_position=(_r(start[0]), 0.0, _r(start[1])),
                    start_rotation=tuple(_r(v) for v in quaternion_from_heading(heading)),
                    goals=(
                        {
                            "position": (_r(goal[0]), 0.0, _r(goal[1])),
                            "radius": float(config.goal_radius),
                        },
                    ),
                    instruction_text=text,
                    reference_path=tuple((_r(x), 0.0, _r(z)) for x, z in ref),
                    trajectory_id=k,
                    info={
                        "geodesic_distance": _r(geo),
                        "rooms_crossed": crossed,
                        "goal_object": obj.name,
                        "path_length": _r(np.sum(np.linalg.norm(np.diff(taut, axis=0), axis=1))),
                    },
                )
            )
            break
        else:
            raise ConfigError(f"no episode satisfying {config} found in {scene.scene_id}")
    return episodes


def generate_split(
    split: str,
    config: EpisodeConfig | None = None,
    house_config: HouseConfig | None = None,
    num_scenes: int | None = None,
    progress: bool = False,
) -> list[Episode]:
    """All episodes of a split, ordered round-robin over its houses (the first N episodes cover
    min(N, houses) houses)."""
    spec, difficulty = parse_split(split)
    config = config or DIFFICULTIES[difficulty]
    seeds = list(spec.scene_seeds)[:num_scenes]
    per_scene = []
    for seed in tqdm(seeds, desc=f"episodes {split}", disable=not progress):
        per_scene.append(
            generate_episodes(
                scene_id_for_seed(seed), spec.per_scene, spec.stream, split, config, house_config
            )
        )
    return [eps[k] for k in range(spec.per_scene) for eps in per_scene]


def split_path(split: str) -> str:
    return os.path.join(DATA_DIR, f"{split}.json.gz")


@functools.lru_cache(maxsize=8)
def _split_cached(split: str) -> tuple[Episode, ...]:
    path = split_path(split)
    if os.path.exists(path):
        return tuple(load_episodes(path))
    return tuple(generate_split(split, progress=True))


def episodes_for_split(split: str, num_episodes: int | None = None) -> list[Episode]:
    """The episodes of ``split`` ("train", "val_seen", "val_unseen", optionally with a
    :data:`DIFFICULTIES` suffix such as "val_unseen-near"), deterministic; the first
    ``num_episodes`` of them (spread over the houses) when given."""
    check_split(split)
    episodes = list(_split_cached(split))
    if num_episodes is None:
        return episodes
    if not isinstance(num_episodes, int) or not 0 < num_episodes <= len(episodes):
        raise ConfigError(
            f"num_episodes must be an int in 1..{len(episodes)} for {split!r}, got {num_episodes!r}"
        )
    return episodes[:num_episodes]


def split_scene_ids(split: str) -> list[str]:
    """Scene ids of a split's houses."""
    return [scene_id_for_seed(s) for s in check_split(split).scene_seeds]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="generate the world's episode files")
    parser.add_argument("--splits", nargs="+", default=split_names())
    parser.add_argument("--out", default=DATA_DIR)
    args = parser.parse_args(argv)
    for split in args.splits:
        episodes = generate_split(split, progress=True)
        path = os.path.join(args.out, f"{split}.json.gz")
        save_episodes(path, episodes)
        print(f"{split}: {len(episodes)} episodes -> {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
