"""Frame sources for training the codec (and anything else that needs plain clean frames).

Three sources, all giving uint8 RGB frames (H, W, 3) of one size:

- :func:`collected_frames` -- pairs collected in the benchmark world (``flowdec collect``) or by a
  user, read through ``evaluation.collect.iter_pairs``;
- :func:`folder_frames` -- any folder of images (png / jpg), centre-cropped and resized;
- :func:`miniworld_frames` -- rendered on the fly by random walks in stock MiniWorld environments
  and in :class:`RandomTextureRooms`, whose walls, floors and ceilings are drawn from a texture pool
  (a fallback that needs no collected data; ``HELDOUT_TEXTURES`` are kept out of the training pool
  so that generalisation to unseen textures can be measured).

Every source draws from a caller-given seed, never from the global random state.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from flowdec.errors import ConfigError, FrameError

#: stock MiniWorld environments used for training frames
TRAIN_ENVS: tuple[str, ...] = (
    "MiniWorld-ThreeRooms-v0",
    "MiniWorld-FourRooms-v0",
    "MiniWorld-Maze-v0",
    "MiniWorld-MazeS3-v0",
    "MiniWorld-CollectHealth-v0",
    "MiniWorld-Hallway-v0",
    "MiniWorld-OneRoom-v0",
    "MiniWorld-PickupObjects-v0",
    "MiniWorld-PutNext-v0",
    "MiniWorld-RoomObjects-v0",
    "MiniWorld-TMaze-v0",
    "MiniWorld-YMaze-v0",
)
#: stock environments never used for training: frames of "unseen scenes" before world data exists
HELDOUT_ENVS: tuple[str, ...] = (
    "MiniWorld-Sidewalk-v0",
    "MiniWorld-WallGap-v0",
    "MiniWorld-Sign-v0",
)
#: textures kept out of the random-texture training rooms
#: (none of them is used by a stock environment either)
HELDOUT_TEXTURES: tuple[str, ...] = (
    "lava",
    "marble",
    "metal_grill",
    "rock",
    "stucco",
    "wood_planks",
)
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp")


def _import_miniworld():
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import pyglet

    pyglet.options["headless"] = True
    import gymnasium
    import miniworld

    return gymnasium, miniworld


def texture_names() -> list[str]:
    """All texture base names of the installed MiniWorld (``concrete_2.png`` -> ``concrete``)."""
    _, miniworld = _import_miniworld()
    folder = Path(miniworld.__file__).parent / "textures"
    names = set()
    for p in folder.glob("*.png"):
        stem = p.stem
        base, _, tail = stem.rpartition("_")
        if tail.isdigit() and base:  # MiniWorld's Texture.get only finds numbered files
            names.add(base)
    return sorted(n for n in names if n not in {"chars", "logo_mila"})


def make_random_texture_env(textures: Sequence[str], frame_size: int, seed: int):
    """A MiniWorld env of 1-3 connected rooms with textures drawn from ``textures`` each reset."""
    _, miniworld = _import_miniworld()
    from miniworld.entity import COLOR_NAMES, Ball, Box, Key
    from miniworld.miniworld import MiniWorldEnv

    textures = list(textures)
    if not textures:
        raise ConfigError("make_random_texture_env needs at least one texture")

    class RandomTextureRooms(MiniWorldEnv):
        """Rooms whose wall/floor/ceiling textures and objects are drawn at random."""

        def __init__(self, **kwargs):
            self._tex_rng = np.random.default_rng(seed)
            super().__init__(max_episode_steps=10_000, **kwargs)

        def _gen_world(self):
            rng = self._tex_rng

            def tex():
                return textures[int(rng.integers(len(textures)))]

            n_rooms = int(rng.integers(1, 4))
            x0 = 0.0
            rooms = []
            for _ in range(n_rooms):
                w = float(rng.uniform(2.5, 7.0))
                d = float(rng.uniform(2.5, 7.0))
                room = self.add_rect_room(
                    min_x=x0,
                    max_x=x0 + w,
                    min_z=0.0,
                    max_z=d,
                    wall_tex=tex(),
                    floor_tex=tex(),
                    ceil_tex=tex(),
                    no_ceiling=bool(rng.random() < 0.1),
                )
                rooms.append((room, d))
                x0 += w + 0.3
            for (a, da), (b, db) in zip(rooms, rooms[1:], strict=False):
                depth = min(da, db)
                z = float(rng.uniform(0.3, depth - 1.5))
                self.connect_rooms(a, b, min_z=z, max_z=z + 1.2, max_y=2.2)
            for _ in range(int(rng.integers(0, 6))):
                color = COLOR_NAMES[int(rng.integers(len(COLOR_NAMES)))]
                kind = int(rng.integers(3))
                ent = (
                    Box(color=color, size=float(rng.uniform(0.3, 1.2)))
                    if kind == 0
                    else Ball(color=color, size=float(rng.uniform(0.3, 0.9)))
                    if kind == 1
                    else Key(color=color)
                )
                try:
                    self.place_entity(ent)
                except Exception:  # a room too full: skip the object
                    pass
            self.place_agent()

    return RandomTextureRooms(
        obs_width=frame_size, obs_height=frame_size, domain_rand=True, render_mode=None
    )


def miniworld_frames(
    num_frames: int,
    frame_size: int = 128,
    seed: int = 0,
    envs: Sequence[str] = TRAIN_ENVS,
    textures: Sequence[str] | None = None,
    random_texture_share: float = 0.5,
    steps_per_episode: int = 24,
    keep_every: int = 3,
    progress: bool = True,
) -> np.ndarray:
    """Render ``num_frames`` frames (N, S, S, 3) uint8 by random walks, headless.

    Args:
        num_frames: frames to return.
        frame_size: S.
        seed: seeds the walks, the domain randomisation and the texture draws.
        envs: stock MiniWorld env ids (``domain_rand=True`` for light/colour/camera variety).
        textures: texture pool of the random-texture rooms; None = all textures except
            ``HELDOUT_TEXTURES``; an empty sequence turns the random-texture rooms off.
        random_texture_share: fraction of episodes in random-texture rooms.
        steps_per_episode: random actions per episode before the next reset.
        keep_every: keep one frame every ``keep_every`` steps (consecutive frames are near copies).
    """
    if num_frames <= 0:
        raise ConfigError(f"num_frames must be > 0, got {num_frames}")
    gymnasium, _ = _import_miniworld()
    if textures is None:
        textures = [t for t in texture_names() if t not in HELDOUT_TEXTURES]
    rng = np.random.default_rng(seed)
    sources: list = [("stock", e) for e in envs]
    if textures and random_texture_share > 0:
        sources.append(("random", None))
    if not sources:
        raise ConfigError("miniworld_frames needs at least one env or texture")
    made: dict = {}
    out = np.empty((num_frames, frame_size, frame_size, 3), np.uint8)
    n = 0
    bar = tqdm(total=num_frames, desc="render frames", disable=not progress, leave=False)
    try:
        while n < num_frames:
            if textures and random_texture_share > 0 and rng.random() < random_texture_share:
                key = ("random", None)
            else:
                stock = [s for s in sources if s[0] == "stock"] or sources
                key = stock[int(rng.integers(len(stock)))]
            if key not in made:
                if key[0] == "random":
                    made[key] = make_random_texture_env(
                        textures, frame_size, int(rng.integers(2**31))
                    )
                else:
                    made[key] = _make_stock_env(gymnasium, key[1], frame_size)
            env = made[key]
            obs, _ = env.reset(seed=int(rng.integers(2**31)))
            blocked = False
            for step in range(steps_per_episode):
                if step % keep_every == 0 and n < num_frames:
                    out[n] = obs["obs"] if isinstance(obs, dict) else obs  # Sign gives a dict
                    n += 1
                    bar.update(1)
                # turn left / right / forward, biased to forward so the agent explores;
                # blocked by a wall, it turns away (frames of a wall filling the view are few)
                action = int(rng.choice(3, p=[0.25, 0.25, 0.5]))
                if blocked:
                    action = int(rng.integers(2))
                before = np.array(env.agent.pos, dtype=float)
                obs, _, terminated, truncated, _ = env.step(action)
                blocked = action == 2 and np.allclose(before, env.agent.pos)
                if terminated or truncated:
                    break
    finally:
        bar.close()
        for env in made.values():
            env.close()
    return out


def _make_stock_env(gymnasium, env_id: str, frame_size: int):
    kwargs = {"obs_width": frame_size, "obs_height": frame_size, "render_mode": None}
    try:
        return gymnasium.make(env_id, domain_rand=True, **kwargs).unwrapped
    except TypeError:  # a few envs (Sign) fix domain_rand themselves
        return gymnasium.make(env_id, **kwargs).unwrapped


def collected_frames(
    directory: str | Path, max_frames: int | None = None, seed: int = 0, progress: bool = True
) -> np.ndarray:
    """Frames (N, H, W, 3) uint8 of a collection made by ``flowdec collect``.

    Reads each shard's distinct frames (a frame is the current of one pair and the previous of the
    next), spreading ``max_frames`` evenly over the shards so that every scene contributes. A
    folder that is not in that layout is read through ``evaluation.collect.iter_pairs``.
    """
    from evaluation.collect import iter_pairs, read_manifest, read_shard

    rng = np.random.default_rng(seed)
    try:
        manifest = read_manifest(directory)
        shards = [Path(directory) / s["file"] for s in manifest["shards"]]
    except Exception:  # not the shard layout: stream the pairs
        shards = []
    frames: list[np.ndarray] = []
    if shards:
        per_shard = None if max_frames is None else max(1, -(-max_frames // len(shards)))
        for path in tqdm(shards, desc=f"read {directory}", disable=not progress, leave=False):
            f = read_shard(path)["frames"]
            if per_shard is not None and len(f) > per_shard:
                f = f[np.sort(rng.choice(len(f), per_shard, replace=False))]
            frames.append(np.ascontiguousarray(f))
        out = np.concatenate(frames) if frames else np.empty((0, 1, 1, 3), np.uint8)
        if max_frames is not None:
            out = out[:max_frames]
    else:
        bar = tqdm(desc=f"read {directory}", disable=not progress, leave=False)
        for pair in iter_pairs(directory, seed=seed):
            for f in (pair.current, pair.previous):
                if max_frames is None or len(frames) < max_frames:
                    frames.append(f)
            bar.update(1)
            if max_frames is not None and len(frames) >= max_frames:
                break
        bar.close()
        out = np.stack(frames) if frames else np.empty((0, 1, 1, 3), np.uint8)
    if not len(out):
        raise FrameError(f"no frames found in {directory}")
    return out


def iter_folder_images(folder: str | Path) -> Iterator[Path]:
    """Image files under ``folder`` (recursive, sorted)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FrameError(f"image folder {folder} does not exist")
    yield from sorted(p for p in folder.rglob("*") if p.suffix.lower() in _IMAGE_SUFFIXES)


def folder_frames(
    folder: str | Path, frame_size: int = 128, max_frames: int | None = None, seed: int = 0
) -> np.ndarray:
    """Images of a folder, centre-cropped to a square and resized: (N, S, S, 3) uint8."""
    import cv2

    paths = list(iter_folder_images(folder))
    np.random.default_rng(seed).shuffle(paths)
    if max_frames is not None:
        paths = paths[:max_frames]
    frames = []
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            continue
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        h, w = img.shape[:2]
        s = min(h, w)
        img = img[(h - s) // 2 : (h - s) // 2 + s, (w - s) // 2 : (w - s) // 2 + s]
        frames.append(cv2.resize(img, (frame_size, frame_size), interpolation=cv2.INTER_AREA))
    if not frames:
        raise FrameError(f"no readable images in {folder}")
    return np.stack(frames)


def resize_frames(frames: np.ndarray, frame_size: int) -> np.ndarray:
    """Resize (N, H, W, 3) uint8 frames to (N, S, S, 3) (area interpolation); no-op if sized."""
    import cv2

    if frames.shape[1:3] == (frame_size, frame_size):
        return frames
    return np.stack(
        [cv2.resize(f, (frame_size, frame_size), interpolation=cv2.INTER_AREA) for f in frames]
    )
