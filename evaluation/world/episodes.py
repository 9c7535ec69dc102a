"""VLN-CE episodes: the :class:`Episode` record, VLN-CE JSON(.gz) files, and the world's splits.

The file format is VLN-CE's (``R2R_VLNCE_v1-3``): ``{"episodes": [...]}`` where each episode has
``episode_id``, ``trajectory_id``, ``scene_id``, ``start_position`` [x, y, z],
``start_rotation`` [x, y, z, w] (a quaternion about +y), ``info`` {"geodesic_distance": ...},
``goals`` [{"position": [x, y, z], "radius": r}], ``instruction`` {"instruction_text": ...} and
``reference_path`` [[x, y, z], ...]. The loader reads real VLN-CE and RxR-CE files too (extra keys
such as ``instruction_tokens`` or ``instruction_vocab`` are ignored).
"""

from __future__ import annotations

import gzip
import json
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from flowdec.errors import ConfigError

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Episode:
    """One navigation episode, with VLN-CE's fields.

    Attributes:
        episode_id: unique id (VLN-CE's integer ids are read as strings).
        scene_id: the scene's name ("house-00042" here; "mp3d/<scan>/<scan>.glb" in VLN-CE).
        start_position: (x, y, z) on the floor, y up.
        start_rotation: quaternion (x, y, z, w) about the y axis (VLN-CE order).
        goals: ({"position": (x, y, z), "radius": r}, ...); success is stopping within radius.
        instruction_text: the natural-language instruction.
        reference_path: ((x, y, z), ...) from start to goal.
        trajectory_id: VLN-CE's trajectory id (0 when absent).
        info: extra data, e.g. {"geodesic_distance": d, "rooms_crossed": n} for generated ones.
    """

    episode_id: str
    scene_id: str
    start_position: Vec3
    start_rotation: tuple[float, float, float, float]
    goals: tuple[dict, ...]
    instruction_text: str
    reference_path: tuple[Vec3, ...]
    trajectory_id: int | str = 0
    info: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if len(self.start_position) != 3:
            raise ConfigError(f"start_position must be (x, y, z), got {self.start_position!r}")
        if len(self.start_rotation) != 4:
            raise ConfigError(f"start_rotation must be (x, y, z, w), got {self.start_rotation!r}")
        if not self.goals:
            raise ConfigError(f"episode {self.episode_id!r} has no goals")
        for g in self.goals:
            if "position" not in g or len(g["position"]) != 3:
                raise ConfigError(f"goal {g!r} of episode {self.episode_id!r} needs a position")

    @property
    def goal_position(self) -> Vec3:
        """Position of the first goal."""
        return tuple(self.goals[0]["position"])

    @property
    def goal_radius(self) -> float:
        """Radius of the first goal (VLN-CE: 3.0 m)."""
        return float(self.goals[0].get("radius", 3.0))

    @property
    def start_heading(self) -> float:
        """Yaw of ``start_rotation`` in radians: 0 faces -z, positive turns left (habitat)."""
        return heading_from_quaternion(self.start_rotation)

    def to_dict(self) -> dict:
        """The VLN-CE JSON dict of this episode."""
        return {
            "episode_id": self.episode_id,
            "trajectory_id": self.trajectory_id,
            "scene_id": self.scene_id,
            "start_position": [float(v) for v in self.start_position],
            "start_rotation": [float(v) for v in self.start_rotation],
            "info": dict(self.info),
            "goals": [
                {
                    "position": [float(v) for v in g["position"]],
                    "radius": float(g.get("radius", 3.0)),
                }
                for g in self.goals
            ],
            "instruction": {"instruction_text": self.instruction_text},
            "reference_path": [[float(v) for v in p] for p in self.reference_path],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Episode:
        """Read a VLN-CE (or RxR-CE) episode dict, or one written by :meth:`to_dict`."""
        try:
            instruction = d.get("instruction", {})
            if isinstance(instruction, Mapping):
                text = instruction.get("instruction_text", "")
            else:
                text = str(instruction)
            goals = tuple(
                {
                    "position": tuple(float(v) for v in g["position"]),
                    "radius": float(g.get("radius", 3.0) if g.get("radius") is not None else 3.0),
                }
                for g in d["goals"]
            )
            return cls(
                episode_id=str(d["episode_id"]),
                scene_id=str(d["scene_id"]),
                start_position=tuple(float(v) for v in d["start_position"]),
                start_rotation=tuple(float(v) for v in d["start_rotation"]),
                goals=goals,
                instruction_text=str(text),
                reference_path=tuple(
                    tuple(float(v) for v in p) for p in d.get("reference_path", []) or []
                ),
                trajectory_id=d.get("trajectory_id", 0),
                info=dict(d.get("info", {}) or {}),
            )
        except (KeyError, TypeError, ValueError) as err:
            raise ConfigError(f"not a VLN-CE episode dict ({err!r}): keys {sorted(d)}") from err


def quaternion_from_heading(heading: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``heading`` radians about +y."""
    return (0.0, math.sin(heading / 2), 0.0, math.cos(heading / 2))


def heading_from_quaternion(q: Iterable[float]) -> float:
    """Yaw in radians (0 faces -z, left positive) of a quaternion (x, y, z, w): the direction the
    rotated -z axis points to on the floor."""
    x, y, z, w = (float(v) for v in q)
    # third column of the rotation matrix, negated: R @ (0, 0, -1)
    fx = -(2 * (x * z + w * y))
    fz = -(1 - 2 * (x * x + y * y))
    return math.atan2(-fx, -fz)


def load_episodes(path: str | os.PathLike) -> list[Episode]:
    """Episodes of a VLN-CE ``{"episodes": [...]}`` file (.json or .json.gz)."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise ConfigError(f"episode file {path!r} does not exist")
    opener = gzip.open if path.endswith(".gz") else open
    try:
        with opener(path, "rt", encoding="utf-8") as f:
            data = json.load(f)
    except (OSError, json.JSONDecodeError) as err:
        raise ConfigError(f"cannot read episode file {path!r}: {err}") from err
    if not isinstance(data, Mapping) or "episodes" not in data:
        raise ConfigError(f"{path!r} is not a VLN-CE episode file (no 'episodes' key)")
    return [Episode.from_dict(d) for d in data["episodes"]]


def save_episodes(path: str | os.PathLike, episodes: Iterable[Episode]) -> None:
    """Write episodes as VLN-CE ``{"episodes": [...]}`` (.json, or gzip when ending in .gz)."""
    path = os.fspath(path)
    data = {"episodes": [e.to_dict() for e in episodes]}
    folder = os.path.dirname(path)
    if folder:
        os.makedirs(folder, exist_ok=True)
    if path.endswith(".gz"):
        with gzip.GzipFile(path, "wb", mtime=0) as f:  # mtime 0: byte-identical reruns
            f.write(json.dumps(data).encode("utf-8"))
    else:
        with open(path, "w", encoding="utf-8") as f:
            json.dump(data, f)
