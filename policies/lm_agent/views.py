"""Landmark view classes: the privileged per-frame labels the frame encoder is pre-trained on.

For every landmark name of :data:`evaluation.world.visibility.OBJECT_NAMES`, a frame gets one
class: 0 = not in view (or not in this house), else 1 + 3 * distance bin + bearing bin with
bearing bins left (< -15 deg) / ahead / right (> 15 deg) and distance bins < 2 m / 2-4 m / >= 4 m.
Training only: the agent itself never sees these labels.
"""

from __future__ import annotations

import numpy as np

#: View classes per landmark: not visible + 3 bearings x 3 distances.
NUM_VIEW_CLASSES = 10
BEARING_EDGES_DEG = (-15.0, 15.0)
DISTANCE_EDGES_M = (2.0, 4.0)


def object_names() -> tuple[str, ...]:
    """The landmark vocabulary (imports the world lazily)."""
    from evaluation.world.visibility import OBJECT_NAMES

    return OBJECT_NAMES


def view_class(visible: bool, bearing_deg: float, distance_m: float) -> int:
    """0 when not visible, else 1..9 from the bearing and distance bins."""
    if not visible:
        return 0
    b = int(np.searchsorted(BEARING_EDGES_DEG, bearing_deg))
    d = int(np.searchsorted(DISTANCE_EDGES_M, distance_m))
    return 1 + 3 * d + b


def mirror_views(views: np.ndarray) -> np.ndarray:
    """View classes of the left-right mirrored frame: the bearing bin left <-> right."""
    v = views.astype(np.int64)
    b, d = (v - 1) % 3, (v - 1) // 3
    return np.where(v > 0, 1 + 3 * d + (2 - b), 0).astype(views.dtype)


def goal_index(instruction: str) -> int | None:
    """Index in :func:`object_names` of the instruction's goal: the landmark named last (the
    world's instructions end with it, "... stop next to the blue ball"); None if none is named."""
    text = instruction.lower()
    where = [text.rfind(name) for name in object_names()]
    best = int(np.argmax(where))
    return best if where[best] >= 0 else None


def frame_views(env, obs: dict) -> np.ndarray | None:
    """(len(object_names()),) int8 view classes of one frame, or None when ``env`` cannot tell
    (no house geometry or no depth, e.g. the toy world)."""
    if getattr(env, "scene", None) is None or obs.get("depth") is None:
        return None
    from evaluation.world.visibility import scene_views

    names = object_names()
    out = np.zeros(len(names), np.int8)
    for name, v in scene_views(env, obs).items():
        out[names.index(name)] = view_class(v.visible, v.bearing_deg, v.distance_m)
    return out
