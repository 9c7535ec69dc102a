"""Generated houses: determinism, names, textures, geometry (no OpenGL needed)."""

import importlib.util
import os

import numpy as np
import pytest

from evaluation.world.navgrid import NavGrid, collides
from evaluation.world.scenes import (
    TEXTURES,
    HouseConfig,
    generate_scene,
    scene_id_for_seed,
    seed_from_scene_id,
)
from flowdec.errors import ConfigError


def test_same_seed_same_scene_and_different_seeds_differ():
    a = generate_scene(7)
    b = generate_scene("house-00007", HouseConfig())
    assert a == b
    assert a.scene_id == "house-00007"
    c = generate_scene(8)
    assert c.rooms != a.rooms


def test_scene_id_round_trip_and_errors():
    assert scene_id_for_seed(42) == "house-00042"
    assert seed_from_scene_id("house-00042") == 42
    assert seed_from_scene_id("data/scenes/house-00042.glb") == 42
    with pytest.raises(ConfigError, match="not a generated house"):
        seed_from_scene_id("mp3d/7y3sRwLe3Va/7y3sRwLe3Va.glb")
    with pytest.raises(ConfigError):
        scene_id_for_seed(-1)


def test_texture_table_is_miniworlds_whole_texture_set():
    folder = os.path.join(
        list(importlib.util.find_spec("miniworld").submodule_search_locations)[0], "textures"
    )
    on_disk = sorted(f[:-4] for f in os.listdir(folder) if f.endswith(".png"))
    assert sorted(t for t, _ in TEXTURES) == on_disk


def test_houses_have_distinct_room_names_and_landmarks():
    for seed in range(6):
        scene = generate_scene(seed)
        rooms = [r for r in scene.rooms if not r.is_corridor]
        assert 4 <= len(rooms) <= 9
        assert len({r.name for r in rooms}) == len(rooms)
        names = [o.name for o in scene.objects]
        assert len(set(names)) == len(names) and len(names) >= len(rooms)
        # every object lies inside its room
        for o in scene.objects:
            assert scene.rooms[o.room].contains(*o.position)


def test_every_room_reachable_and_walls_block():
    scene = generate_scene(3)
    grid = NavGrid(scene)
    assert grid.is_connected()
    segs = scene.wall_segments()
    # a point on a wall is blocked, the navigable centres are not
    (x0, z0), (x1, z1) = segs[0]
    assert collides(np.array([[(x0 + x1) / 2, (z0 + z1) / 2]]), 0.25, segs, np.zeros((0, 3)))[0]
    assert not grid.blocked(grid.navigable_centres()).any()
    # navigable cells keep the agent radius from every wall
    assert grid.agent_radius == 0.25
