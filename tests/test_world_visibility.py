"""Landmark visibility labels: projection, bearing sign, occlusion by the depth buffer."""

import math

import numpy as np
import pytest

from evaluation.world.scenes import ObjectSpec
from evaluation.world.visibility import OBJECT_NAMES, object_view
from flowdec.errors import FrameError

SIZE = 64
F = SIZE / 2 / math.tan(math.radians(45))
K = np.array([[F, 0, (SIZE - 1) / 2], [0, F, (SIZE - 1) / 2], [0, 0, 1]])


def pose_facing_minus_z(x=0.0, z=0.0):
    """Camera at (x, 1.25, z), heading 0 (facing -z), OpenCV axes."""
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2] = [1, 0, 0], [0, -1, 0], [0, 0, -1]
    m[:3, 3] = [x, 1.25, z]
    return m


def box(x, z, name_color="red"):
    return ObjectSpec("box", name_color, (x, z), 0.0, 0.5, 0.35, 0)


def test_object_ahead_is_visible_with_zero_bearing_and_its_distance():
    depth = np.full((SIZE, SIZE), 20.0, np.float32)
    v = object_view(pose_facing_minus_z(), depth, K, box(0.0, -3.0))
    assert v.visible and abs(v.bearing_deg) < 1e-6 and v.distance_m == pytest.approx(3.0)


def test_bearing_is_positive_to_the_right_and_out_of_view_objects_are_not_visible():
    depth = np.full((SIZE, SIZE), 20.0, np.float32)
    right = object_view(pose_facing_minus_z(), depth, K, box(1.0, -3.0))
    assert right.visible and right.bearing_deg == pytest.approx(math.degrees(math.atan(1 / 3)))
    left = object_view(pose_facing_minus_z(), depth, K, box(-1.0, -3.0))
    assert left.visible and left.bearing_deg < 0
    wide = object_view(pose_facing_minus_z(), depth, K, box(4.0, -3.0))  # 53 deg: outside 45
    behind = object_view(pose_facing_minus_z(), depth, K, box(0.0, 3.0))
    assert not wide.visible and not behind.visible


def test_a_nearer_surface_hides_the_object():
    wall = np.full((SIZE, SIZE), 1.5, np.float32)  # a wall 1.5 m ahead, object at 3 m
    assert not object_view(pose_facing_minus_z(), wall, K, box(0.0, -3.0)).visible
    with pytest.raises(FrameError, match="depth"):
        object_view(pose_facing_minus_z(), None, K, box(0.0, -3.0))


def test_object_vocabulary_is_sorted_and_unique():
    assert list(OBJECT_NAMES) == sorted(set(OBJECT_NAMES)) and "red box" in OBJECT_NAMES
    assert len(OBJECT_NAMES) == 27
