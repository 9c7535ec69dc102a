"""A tiny synthetic world with the benchmark world's interface, for tests and smoke runs.

A flat floor with two coloured boxes; the instruction names one ("walk to the red box and
stop"). Frames are drawn with numpy (a horizon and a box per object, scaled by distance), so a
few hundred episodes render in seconds. Same interface as :class:`evaluation.world.VLNEnv` /
``OracleFollower`` (``reset(episode)``, ``step(action)``, ``episode_over``, ``geodesic_distance``,
``OracleFollower(env).action()``), so training and the agent run on it unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flowdec.actions import AtomicAction, check_turn_unit
from flowdec.errors import ConfigError

COLOURS: dict[str, tuple[int, int, int]] = {
    "red": (220, 40, 40),
    "green": (40, 190, 60),
    "blue": (40, 70, 230),
    "yellow": (230, 210, 40),
}
FOV_DEG = 90.0
SUCCESS_M = 1.0


@dataclass(frozen=True)
class ToyEpisode:
    """A start heading and two objects; ``goals[0]["position"]`` is the named one."""

    episode_id: str
    start_heading: float
    objects: tuple[tuple[str, float, float], ...]  # (colour, x, z)
    instruction_text: str

    @property
    def goals(self) -> tuple[dict, ...]:
        _, x, z = self.objects[0]
        return ({"position": (x, 0.0, z), "radius": SUCCESS_M},)


def toy_episodes(n: int, seed: int = 0, max_bearing_deg: float = 60.0) -> list[ToyEpisode]:
    """``n`` episodes: the named box 1.5-3 m away within ``max_bearing_deg`` of the start view."""
    rng = np.random.default_rng(seed)
    names = list(COLOURS)
    out = []
    for i in range(n):
        heading = float(rng.uniform(-math.pi, math.pi))
        target, other = rng.choice(len(names), 2, replace=False)
        objs = []
        for j, col in enumerate((names[target], names[other])):
            dist = rng.uniform(1.5, 3.0)
            off = math.radians(rng.uniform(-max_bearing_deg, max_bearing_deg))
            if j == 1:  # the distractor on the other side of the view
                off = -off if abs(off) > 0.3 else off + math.copysign(0.8, off or 1.0)
            ang = heading + off
            objs.append((col, float(dist * math.cos(ang)), float(-dist * math.sin(ang))))
        text = f"Walk to the {names[target]} box and stop next to it."
        out.append(ToyEpisode(f"toy-{seed}-{i}", heading, tuple(objs), text))
    return out


class ToyEnv:
    """The toy world. Heading 0 looks along +x, left turns increase it; z = -y of the plane."""

    def __init__(self, frame_size: int = 64, turn_unit: int = 15, max_steps: int = 40):
        if frame_size < 8:
            raise ConfigError(f"frame_size must be >= 8, got {frame_size}")
        self.frame_size = frame_size
        self.turn_unit = check_turn_unit(turn_unit)
        self.max_steps = max_steps
        self.episode: ToyEpisode | None = None

    def reset(self, episode: ToyEpisode) -> dict:
        self.episode = episode
        self.position = np.zeros(3)
        self.heading = float(episode.start_heading)
        self.path = [self.position.copy()]
        self.steps = 0
        self.called_stop = False
        self.episode_over = False
        return self._obs()

    def step(self, action: AtomicAction) -> dict:
        if self.episode is None or self.episode_over:
            raise ConfigError("step() after the episode ended; call reset(episode)")
        if action is AtomicAction.STOP:
            self.called_stop = True
            self.episode_over = True
        elif action is AtomicAction.FORWARD_25:
            self.position = self.position + 0.25 * np.array(
                [math.cos(self.heading), 0.0, -math.sin(self.heading)]
            )
        else:
            if abs(action.turn_deg) != self.turn_unit:
                raise ConfigError(f"{action.name} does not match turn unit {self.turn_unit}")
            self.heading += math.radians(action.turn_deg)
        self.path.append(self.position.copy())
        self.steps += 1
        if self.steps >= self.max_steps:
            self.episode_over = True
        return self._obs()

    def geodesic_distance(self, position=None) -> float:
        p = self.position if position is None else np.asarray(position, dtype=float)
        g = np.asarray(self.episode.goals[0]["position"])
        return float(np.hypot(*(g - p)[[0, 2]]))

    def bearing(self, x: float, z: float) -> tuple[float, float]:
        """(distance, bearing in radians, left positive) of a point from the agent."""
        dx, dz = x - self.position[0], z - self.position[2]
        ang = math.atan2(-dz, dx) - self.heading
        return math.hypot(dx, dz), (ang + math.pi) % (2 * math.pi) - math.pi

    @property
    def success(self) -> bool:
        return self.called_stop and self.geodesic_distance() <= SUCCESS_M

    def _obs(self) -> dict:
        s = self.frame_size
        img = np.empty((s, s, 3), np.uint8)
        img[: s // 2] = (150, 170, 200)
        img[s // 2 :] = (110, 90, 70)
        objs = [(self.bearing(x, z), COLOURS[c]) for c, x, z in self.episode.objects]
        for (dist, ang), colour in sorted(objs, key=lambda o: -o[0][0]):
            half = math.radians(FOV_DEG / 2)
            if abs(ang) > half + 0.3 or dist < 0.05:
                continue
            cx = s / 2 - (math.tan(ang) / math.tan(half)) * s / 2
            w = max(1.0, 0.6 / dist * s / 2)
            h = max(1.0, 1.0 / dist * s / 2)
            x0, x1 = int(max(0, cx - w / 2)), int(min(s, cx + w / 2))
            y0, y1 = int(max(0, s / 2 - h / 3)), int(min(s, s / 2 + 2 * h / 3))
            if x1 > x0 and y1 > y0:
                img[y0:y1, x0:x1] = colour
        return {
            "rgb": img,
            "depth": np.ones((s, s), np.float32),
            "pose": np.eye(4),
            "instruction": {"text": self.episode.instruction_text},
        }

    def close(self) -> None:
        pass


class ToyOracle:
    """Shortest-path follower of the toy world: face the named box, walk, stop near it."""

    def __init__(self, env: ToyEnv):
        self.env = env

    def action(self) -> AtomicAction:
        env = self.env
        _, x, z = env.episode.objects[0]
        dist, ang = env.bearing(x, z)
        if dist <= SUCCESS_M - 0.3:
            return AtomicAction.STOP
        if abs(math.degrees(ang)) > env.turn_unit / 2 + 1e-6:
            return AtomicAction.turn("left" if ang > 0 else "right", env.turn_unit)
        return AtomicAction.FORWARD_25
