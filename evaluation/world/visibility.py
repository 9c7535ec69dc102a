"""Which landmarks a frame shows, where and how far: privileged labels for training only.

A landmark is *visible* when its centre projects inside the image and the depth buffer there is
not nearer than the landmark's front (nothing in between). ``object_view`` answers for one
landmark from a frame's pose and depth; ``scene_views`` for every landmark of the env's house,
keyed by the name instructions use ("red box", "office chair"). Agents never see these: the LM
agent's frame encoder is pre-trained on them, as NaVid's encoder is pre-trained elsewhere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from evaluation.world.scenes import COLORS, MESHES, ObjectSpec
from flowdec.errors import FrameError

#: Every landmark name the houses can hold, sorted (a fixed vocabulary for labels).
OBJECT_NAMES: tuple[str, ...] = tuple(
    sorted(
        [f"{c} {k}" for c in COLORS for k in ("box", "ball", "key")]
        + [m[0] for m in MESHES.values()]
    )
)


@dataclass(frozen=True)
class ObjectView:
    """One landmark seen from one pose.

    Attributes:
        visible: in the image and not hidden behind a wall or another object.
        bearing_deg: horizontal angle from the optical axis, positive to the right.
        distance_m: horizontal distance from the camera to the landmark's centre.
    """

    visible: bool
    bearing_deg: float
    distance_m: float


def object_view(
    pose: np.ndarray,
    depth: np.ndarray,
    intrinsics: np.ndarray,
    obj: ObjectSpec,
    tolerance_m: float = 0.3,
) -> ObjectView:
    """Where ``obj`` is in a frame.

    Args:
        pose: (4, 4) camera-to-world, OpenCV axes (x right, y down, z forward).
        depth: (H, W) float z-depth in metres of the same frame.
        intrinsics: (3, 3) pinhole matrix of the frame.
        obj: the landmark (``position`` is its (x, z) on the floor).
        tolerance_m: depth slack for the occlusion test.
    """
    if depth is None or np.ndim(depth) != 2:
        raise FrameError(f"object_view needs an (H, W) depth map, got {np.shape(depth)}")
    height = min(obj.size, 1.2) / 2  # centre of the object above the floor
    world = np.array([obj.position[0], height, obj.position[1], 1.0])
    cam = np.linalg.inv(pose) @ world
    x, y, z = cam[:3]
    bearing = math.degrees(math.atan2(x, z))
    distance = math.hypot(x, z)
    h, w = depth.shape
    if z <= 0.05:
        return ObjectView(False, bearing, distance)
    u = intrinsics[0, 0] * x / z + intrinsics[0, 2]
    v = intrinsics[1, 1] * y / z + intrinsics[1, 2]
    if not (-0.5 <= u < w - 0.5 and -0.5 <= v < h - 0.5):
        return ObjectView(False, bearing, distance)
    ui, vi = int(round(u)), int(round(v))
    window = depth[max(0, vi - 1) : vi + 2, max(0, ui - 1) : ui + 2]
    front = z - obj.radius - tolerance_m
    return ObjectView(bool(np.max(window) >= front), bearing, distance)


def scene_views(env, obs: dict) -> dict[str, ObjectView]:
    """Every landmark of ``env``'s house seen in ``obs`` (needs ``obs["depth"]``)."""
    if env.scene is None:
        raise FrameError("scene_views needs an env with a house loaded (call reset first)")
    return {
        o.name: object_view(obs["pose"], obs["depth"], env.intrinsics, o) for o in env.scene.objects
    }
