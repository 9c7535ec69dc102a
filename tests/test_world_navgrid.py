"""Navigation grid: distance fields against hand-computed distances in small constructed houses."""

import math

import numpy as np
import pytest

from evaluation.world.navgrid import NavGrid, collides
from evaluation.world.scenes import EAST, WEST, HouseConfig, Lighting, Portal, RoomSpec, Scene
from flowdec.errors import ConfigError


def _room(i, x0, x1, z0, z1, portals=()):
    return RoomSpec(i, x0, x1, z0, z1, 2.7, "brick_wall_1", "wood_1", "white_1", tuple(portals))


def _scene(rooms, circles=()):
    return Scene(
        "house-99999",
        99999,
        tuple(rooms),
        (),
        (),
        Lighting((0, 3, 0), (1, 1, 1), (0.4, 0.4, 0.4)),
        HouseConfig(),
    )


def test_open_room_distance_is_euclidean_within_three_percent():
    grid = NavGrid(_scene([_room(0, 0, 6, 0, 6)]))
    field = grid.distance_field(np.array([1.05, 1.05]))
    for p in ([5.0, 5.0], [5.05, 1.05], [2.5, 4.9]):
        d = float(field(np.array([p]))[0])
        e = math.dist(p, (1.05, 1.05))
        assert e <= d + 1e-9 <= e * 1.03 + 0.05


def test_distance_goes_through_the_door():
    # two 4 m rooms side by side, a 1 m door at z in [3, 4] of the shared wall x = 4
    a = _room(0, 0, 4, 0, 4, [Portal(EAST, 3.0, 4.0, 2.2)])
    b = _room(1, 4, 8, 0, 4, [Portal(WEST, 3.0, 4.0, 2.2)])
    grid = NavGrid(_scene([a, b]))
    assert grid.is_connected()
    field = grid.distance_field(np.array([6.0, 0.6]))
    start = np.array([2.0, 0.6])
    door = np.array([4.0, 3.5])
    # shortest path bends at the door's near corner region: at least start->door->goal minus slack
    lower = np.linalg.norm(door - start) + np.linalg.norm(door - [6.0, 0.6]) - 0.8
    d = float(field(start[None])[0])
    assert d > lower and d > 4.0 + 1.0  # far longer than the straight 4 m through the wall
    path = field.smoothed_path_from(start)
    assert np.allclose(path[0], start) and np.allclose(path[-1], [6.0, 0.6])
    length = np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1))
    assert length <= d + 1e-6 and length >= d * 0.95
    # every taut segment is collision free
    for p, q in zip(path[:-1], path[1:], strict=True):
        assert grid.segment_free(p, q)


def test_goal_off_the_grid_is_an_error():
    grid = NavGrid(_scene([_room(0, 0, 4, 0, 4)]))
    with pytest.raises(ConfigError, match="not on the navigable grid"):
        grid.distance_field(np.array([0.05, 0.05]))


def test_collides_is_strict_like_miniworld():
    segs = np.array([[[0.0, 0.0], [0.0, 2.0]]])
    none = np.zeros((0, 3))
    assert not collides(np.array([[0.25, 1.0]]), 0.25, segs, none)[0]
    assert collides(np.array([[0.2499, 1.0]]), 0.25, segs, none)[0]
    circles = np.array([[1.0, 1.0, 0.5]])
    assert collides(np.array([[1.7, 1.0]]), 0.25, np.zeros((0, 2, 2)), circles)[0]
    assert not collides(np.array([[1.76, 1.0]]), 0.25, np.zeros((0, 2, 2)), circles)[0]


def test_goal_touching_a_wall_by_a_hair_still_seeds_the_field():
    # a goal rounded onto the inflated wall (0.25 m - 1e-5 from it) is a valid goal
    grid = NavGrid(_scene([_room(0, 0, 4, 0, 4)]))
    field = grid.distance_field(np.array([0.25 - 1e-5, 2.0]))
    assert float(field(np.array([[2.25, 2.0]]))[0]) == pytest.approx(2.0, abs=0.06)
