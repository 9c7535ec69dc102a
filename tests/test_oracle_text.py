"""The privileged oracle text policy: the oracle's steps as NaVid text, the upper bound."""

from __future__ import annotations

import pytest

from flowdec.actions import AtomicAction
from flowdec.errors import ConfigError
from flowdec.parser import parse_action
from policies.lm_agent.toy_env import ToyEnv, ToyOracle, toy_episodes
from policies.oracle_text import OracleTextAgent, OracleTextPolicy


def run(agent, env, episode):
    obs = env.reset(episode)
    agent.reset()
    while not env.episode_over:
        obs = env.step(AtomicAction.from_habitat_id(agent.act(obs)["action"], env.turn_unit))
    return env.success


@pytest.mark.parametrize("unit", [15, 30])
def test_oracle_text_agent_succeeds_and_speaks_navid(unit):
    env = ToyEnv(16, turn_unit=unit)
    agent = OracleTextAgent(env, turn_unit=unit, oracle=ToyOracle(env))
    for ep in toy_episodes(8, seed=11):
        assert run(agent, env, ep)
        assert agent.texts[-1] == "The next action is stop"
        for text in agent.texts:
            assert text.startswith("The next action is ")
            assert len(parse_action(text, "navid", unit).atomic) == 1
        assert len(agent.rgb_list) == len(agent.texts)


def test_oracle_text_matches_the_oracle_step_by_step():
    env = ToyEnv(16)
    oracle = ToyOracle(env)
    agent = OracleTextAgent(env, oracle=oracle)
    ep = toy_episodes(1, seed=12)[0]
    obs = env.reset(ep)
    while not env.episode_over:
        expected = oracle.action()
        got = agent.act(obs)["action"]
        assert got == expected.habitat_id
        obs = env.step(expected)


def test_oracle_text_policy_checks_its_inputs():
    env = ToyEnv(16, turn_unit=15)
    with pytest.raises(ConfigError):
        OracleTextPolicy(env, turn_unit=30, oracle=ToyOracle(env))

    class Bad:
        def action(self):
            return "forward"

    env.reset(toy_episodes(1)[0])
    with pytest.raises(ConfigError):
        OracleTextPolicy(env, oracle=Bad()).next_text()


def test_oracle_text_agent_in_the_benchmark_world():
    """Two short val_unseen episodes in the MiniWorld world, rendered at 16 px."""
    from evaluation.world import VLNEnv, episodes_for_split

    eps = sorted(episodes_for_split("val_unseen"), key=lambda e: len(e.reference_path))[:2]
    env = VLNEnv(frame_size=16, render_depth=False)
    agent = OracleTextAgent(env)  # the world's OracleFollower by default
    try:
        for ep in eps:
            obs = env.reset(ep)
            agent.reset()
            while not env.episode_over:
                obs = env.step(AtomicAction.from_habitat_id(agent.act(obs)["action"]))
            assert env.called_stop and env.geodesic_distance() <= ep.goals[0]["radius"]
    finally:
        env.close()
