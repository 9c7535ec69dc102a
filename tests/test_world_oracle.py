"""The oracle follower reaches the goal on every episode of a batch, at both turn units."""

import pytest

from evaluation.world import OracleFollower, VLNEnv
from evaluation.world.splits import generate_episodes
from flowdec.actions import AtomicAction as A


@pytest.mark.parametrize("unit", [15, 30])
def test_oracle_succeeds_on_a_batch(unit):
    episodes = [
        e
        for s in (10000, 10001, 5)
        for e in generate_episodes(f"house-{s:05d}", 3, stream=1, prefix="t")
    ]
    env = VLNEnv(frame_size=16, turn_unit=unit, render_depth=False)
    oracle = OracleFollower(env)
    try:
        for ep in episodes:
            env.reset(ep)
            d0 = env.geodesic_distance()
            assert d0 > 3.0
            while not env.episode_over:
                action = oracle.action()
                assert action in (A.STOP, A.FORWARD_25, A.turn("left", unit), A.turn("right", unit))
                env.step(action)
            assert env.called_stop, ep.episode_id
            assert env.geodesic_distance() <= 0.5, ep.episode_id
            # near-shortest: forward steps cover little more than the geodesic distance
            forward = 0.25 * (len(env.path) - 1)
            assert forward <= 1.15 * d0 + 0.5, (ep.episode_id, forward, d0)
    finally:
        env.close()
