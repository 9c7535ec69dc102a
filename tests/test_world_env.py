"""VLNEnv: R2R-CE motion, the collision rule, frames, depth, pose and determinism."""

import math

import numpy as np
import pytest

from evaluation.world import Episode, VLNEnv, quaternion_from_heading
from evaluation.world.env import EpisodeStateError
from evaluation.world.splits import generate_episodes
from flowdec.actions import AtomicAction as A
from flowdec.errors import ConfigError


@pytest.fixture(scope="module")
def env():
    e = VLNEnv(frame_size=32)
    yield e
    e.close()


@pytest.fixture(scope="module")
def episode():
    return generate_episodes("house-00002", 1, stream=9, prefix="test")[0]


def _episode_at(episode, x, z, heading):
    return Episode(
        "probe",
        episode.scene_id,
        (x, 0.0, z),
        quaternion_from_heading(heading),
        episode.goals,
        "probe",
        (),
    )


def test_forward_is_exactly_a_quarter_metre_and_turns_exactly_15_degrees(env, episode):
    obs = env.reset(episode)
    assert obs["rgb"].shape == (32, 32, 3) and obs["rgb"].dtype == np.uint8
    assert obs["depth"].shape == (32, 32) and obs["depth"].dtype == np.float32
    assert obs["instruction"]["text"] == episode.instruction_text
    h0 = env.heading
    assert math.isclose(h0, episode.start_heading, abs_tol=1e-12)
    env.step(A.TURN_LEFT_15)
    assert math.isclose(env.heading - h0, math.radians(15), abs_tol=1e-12)
    env.step(A.TURN_RIGHT_15)
    env.step(A.TURN_RIGHT_15)
    assert math.isclose(h0 - env.heading, math.radians(15), abs_tol=1e-12)
    for _ in range(25):  # 24 turns come back exactly
        env.step(A.TURN_LEFT_15)
    assert math.isclose(env.heading, h0, abs_tol=1e-12)
    # walk forward wherever free: each move is 0.25 m along the heading
    moved = 0
    for _ in range(24):
        before = env.position.copy()
        env.step(A.FORWARD_25)
        if not env.collided:
            step = env.position - before
            assert math.isclose(np.linalg.norm(step), 0.25, abs_tol=1e-12)
            fwd = np.array([-math.sin(env.heading), 0.0, -math.cos(env.heading)])
            assert np.allclose(step / 0.25, fwd, atol=1e-12)
            moved += 1
        else:
            env.step(A.TURN_LEFT_15)
    assert moved > 0


def test_thirty_degree_unit_and_wrong_unit_rejected(episode):
    e30 = VLNEnv(frame_size=16, turn_unit=30)
    try:
        e30.reset(episode)
        h0 = e30.heading
        e30.step(A.TURN_RIGHT_30)
        assert math.isclose(h0 - e30.heading, math.radians(30), abs_tol=1e-12)
        with pytest.raises(ConfigError, match="turn unit"):
            e30.step(A.TURN_LEFT_15)
    finally:
        e30.close()


def test_blocked_forward_leaves_the_agent_in_place(env, episode):
    from evaluation.world.scenes import WEST, generate_scene

    # 0.3 m from a solid stretch of a west wall, facing west (heading +pi/2 faces -x)
    grid = env.navgrid(episode.scene_id)
    probes = []
    for room in generate_scene(episode.scene_id).rooms:
        for z in np.arange(room.min_z + 0.5, room.max_z - 0.5, 0.1):
            doors = [p for p in room.portals if p.edge == WEST and p.lo - 0.6 < z < p.hi + 0.6]
            if not doors and not grid.blocked(np.array([[room.min_x + 0.3, z]]))[0]:
                probes.append((room.min_x + 0.3, float(z)))
    assert probes
    x, z = probes[0]
    env.reset(_episode_at(episode, x, z, math.pi / 2))
    start = env.position.copy()
    env.step(A.FORWARD_25)
    assert env.collided and np.array_equal(env.position, start)
    assert env.steps == 1 and len(env.path) == 1
    env.step(A.TURN_LEFT_15)
    assert not env.collided
    env.step(A.TURN_LEFT_15)
    assert np.array_equal(env.position, start)


def test_stop_ends_the_episode_and_max_steps(env, episode):
    env.reset(episode)
    env.step(A.STOP)
    assert env.episode_over and env.called_stop
    with pytest.raises(EpisodeStateError):
        env.step(A.FORWARD_25)
    short = VLNEnv(frame_size=16, max_steps=3)
    try:
        short.reset(episode)
        for _ in range(3):
            short.step(A.TURN_LEFT_15)
        assert short.episode_over and not short.called_stop
    finally:
        short.close()


def test_same_episode_gives_identical_frames(env, episode):
    a = [env.reset(episode)["rgb"]] + [env.step(A.TURN_LEFT_15)["rgb"] for _ in range(3)]
    other = VLNEnv(frame_size=32)
    try:
        b = [other.reset(episode)["rgb"]] + [other.step(A.TURN_LEFT_15)["rgb"] for _ in range(3)]
    finally:
        other.close()
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0], a[1])


def test_depth_is_planar_z_and_pose_unprojects_onto_the_wall(episode):
    from evaluation.world.scenes import generate_scene

    env = VLNEnv(frame_size=48)
    try:
        scene = generate_scene(episode.scene_id)
        # face the solid north wall (-z, heading 0) of a room from 1.5 m away, away from objects
        for room in scene.rooms:
            north = [p for p in room.portals if p.edge == 1]
            x = (room.min_x + room.max_x) / 2
            if room.is_corridor or north or room.max_z - room.min_z < 3:
                continue
            z = room.min_z + 1.5
            if env.navgrid(scene.scene_id).blocked(np.array([[x, z]]))[0]:
                continue
            obs = env.reset(_episode_at(episode, x, z, 0.0))
            depth = obs["depth"]
            k = env.intrinsics
            v, u = np.mgrid[0:48, 0:48]
            cam = np.stack(
                [
                    (u - k[0, 2]) / k[0, 0] * depth,
                    (v - k[1, 2]) / k[1, 1] * depth,
                    depth,
                    np.ones_like(depth),
                ],
                -1,
            ).reshape(-1, 4)
            world = cam @ obs["pose"].T
            wall = np.abs(depth.reshape(-1) - 1.5) < 0.02
            if wall.mean() < 0.3:
                continue  # something in front of the wall: try another room
            assert np.allclose(world[wall, 2], room.min_z, atol=0.02)
            assert np.allclose(obs["pose"][:3, 3], [x, 1.25, z])
            # a z-depth map of a plane facing the camera is flat, a ray distance map is not
            assert abs(depth[24, 0] - depth[24, 24]) < 0.02
            return
        pytest.fail("no room with a clear north wall in this house")
    finally:
        env.close()


def test_intrinsics_and_pose_conventions(env, episode):
    k = env.intrinsics
    assert math.isclose(k[0, 0], 16.0, rel_tol=1e-12)  # 90 degrees: f = W / 2
    assert k[0, 2] == k[1, 2] == 15.5
    env.reset(_episode_at(episode, *episode.start_position[::2], 0.0))
    pose = env.pose
    assert np.allclose(pose[:3, :3], [[1, 0, 0], [0, -1, 0], [0, 0, -1]])  # faces -z
    assert math.isclose(np.linalg.det(pose[:3, :3]), 1.0)


def test_miniworld_geometry_matches_the_navigation_grid(env, episode):
    env.reset(episode)
    world = env._world
    mine = env.scene.wall_segments()
    theirs = np.asarray(world.wall_segs)[:, :, [0, 2]]

    def canon(segs):
        return sorted(tuple(np.round(np.sort(s, axis=0), 6).ravel()) for s in segs)

    assert canon(mine) == canon(theirs)
    radii = sorted(e.radius for e in world.entities if hasattr(e, "mesh") or hasattr(e, "size"))
    assert np.allclose(radii, sorted(o.radius for o in env.scene.objects), atol=1e-5)


def test_miniworld_own_step_moves_exactly_with_our_params(env, episode):
    """MiniWorld's own step with our params (forward_step 0.25, turn_step 15, no domain
    randomisation) moves exactly as VLNEnv does, where the target is free."""
    env.reset(episode)
    world = env._world
    grid = env.navgrid()
    checked = 0
    for k in range(24):
        world.agent.pos = env.position.copy()
        world.agent.dir = 0.1 + k * math.radians(15)
        direction = world.agent.dir
        world.step(world.actions.turn_left)
        assert math.isclose(world.agent.dir - direction, math.radians(15), abs_tol=1e-12)
        pos = world.agent.pos.copy()
        target = pos + 0.25 * world.agent.dir_vec
        world.step(world.actions.move_forward)
        if grid.blocked(target[None, [0, 2]])[0]:
            assert np.array_equal(world.agent.pos, pos)  # MiniWorld's intersect agrees
        else:
            assert math.isclose(np.linalg.norm(world.agent.pos - pos), 0.25, abs_tol=1e-12)
            checked += 1
    assert checked > 0


def test_bad_inputs_raise_typed_errors(env):
    with pytest.raises(ConfigError):
        VLNEnv(frame_size=3)
    with pytest.raises(ConfigError):
        VLNEnv(turn_unit=45)
    fresh = VLNEnv(frame_size=16)
    with pytest.raises(EpisodeStateError):
        fresh.step(A.FORWARD_25)
    with pytest.raises(ConfigError, match="Episode"):
        fresh.reset({"episode_id": 1})


def test_geodesic_distance_is_finite_in_pockets_the_navigable_grid_leaves_out(env):
    """A collision-free spot behind furniture, off the grid's clearance margin, still has a
    geodesic distance (the agent can stand there, so the metrics need one)."""
    from evaluation.world.navgrid import NavGrid, collides

    ep = generate_episodes("house-10014", 1, stream=9, prefix="test")[0]
    goal = np.array([ep.goal_position[0], ep.goal_position[2]])
    strict = env.navgrid(ep.scene_id)
    loose = NavGrid(strict.scene, clearance=0.0)
    cells = loose.navigable_centres()
    pocket = cells[~np.isfinite(strict.distance_field(goal)(cells))]
    assert len(pocket), "house-10014 has cells only the agent-disc grid reaches"
    x, z = pocket[0]
    # the agent disc fits there: the env's collision rule lets the agent stand on it
    assert not collides(pocket[:1], strict.agent_radius, strict.segments, strict.circles)[0]
    env.reset(ep)
    d = env.geodesic_distance((x, 0.0, z))
    assert math.isfinite(d)
    assert d >= np.linalg.norm(pocket[0] - goal) - 1e-9
    assert d == pytest.approx(float(loose.distance_field(goal)(pocket[:1])[0]))
    # positions the navigable grid reaches keep its distance
    on_grid = strict.navigable_centres()[:1]
    assert env.geodesic_distance((on_grid[0, 0], 0.0, on_grid[0, 1])) == pytest.approx(
        float(strict.distance_field(goal)(on_grid)[0])
    )
