"""The harness with the real pieces: text agents, the NaVid adapter, an (untrained) FlowDec."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_harness_fakes import FakeEnv
from test_harness_run import comparable, fake_config

from evaluation.harness.agents import AGENTS, build_agent
from evaluation.harness.results import ResultStore
from evaluation.harness.runner import RunContext, run_unit
from evaluation.harness.shard import run_eval
from evaluation.harness.units import plan_units
from flowdec.errors import ConfigError


@pytest.fixture
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_registered_agents_are_listed_and_build():
    assert {"oracle-text", "lm-agent", "random-text", "scripted"} <= set(AGENTS.names())
    env = FakeEnv()
    for name in ("random-text", "scripted"):
        agent = build_agent(name, env, 15, 0, {})
        agent.reset()
        env.reset(__import__("test_harness_fakes").fake_episodes("val_unseen", 1)[0])
        out = agent.act({"rgb": env._obs()["rgb"], "instruction": {"text": "go"}}, {}, "1")
        assert out["action"] in (0, 1, 2, 3)


def test_random_text_agent_is_seeded_per_episode(tmp_path):
    cfg = fake_config(
        agent="random-text",
        decorruptors=("none", "identity"),
        corruptions=("clean",),
        clean_num_episodes=4,
    )
    run_eval(cfg, tmp_path / "a", progress=False)
    run_eval(cfg, tmp_path / "b", progress=False)
    a = comparable(ResultStore(tmp_path / "a").records())
    assert a == comparable(ResultStore(tmp_path / "b").records())
    # different episodes get different random streams; identity == unwrapped for the same one
    actions = {k: r["actions"] for k, r in a.items()}
    plain = [v for k, v in actions.items() if "|none|" in k[0]]
    wrapped = [v for k, v in actions.items() if "|identity|" in k[0]]
    assert len({tuple(v) for v in plain}) > 1
    assert sorted(map(tuple, plain)) == sorted(map(tuple, wrapped))


def test_unparsable_answers_are_counted(tmp_path):
    cfg = fake_config(
        agent="scripted",
        agent_kwargs={"texts": ["move forward 25 cm", "dance"]},
        decorruptors=("none",),
        corruptions=("clean",),
        clean_num_episodes=2,
    )
    run_eval(cfg, tmp_path, progress=False)
    records = ResultStore(tmp_path).records()
    assert [r["unparsable"] for r in records] == [1, 1]
    assert all(r["actions"] == [1, 0] for r in records)  # unparsable -> STOP (TextAgent's rule)


def test_flowdec_in_the_harness_is_seeded_per_episode(one_thread, tmp_path):
    """FlowDec's noise is reseeded per episode, so the order units run in does not matter."""
    cfg = fake_config(
        decorruptors=("test_harness_fakes:untrained_flowdec",),
        corruptions=("fog",),
        num_episodes=2,
        frame_size=32,
        max_steps=8,
    )
    ctx = RunContext(cfg).setup()
    units = plan_units(cfg, ctx.episodes)
    forward = {u.key: run_unit(u, ctx) for u in units}
    backward = {u.key: run_unit(u, ctx) for u in reversed(units)}
    assert comparable(list(forward.values())) == comparable(list(backward.values()))
    for r in forward.values():
        assert r["decorruptor_calls"] == r["frames"] and r["decorruptor_ms_median"] > 0
        assert r["decorruptor_seed"] is not None and np.isfinite(r["warp_error"])


def test_one_decorruptor_under_two_arm_names(tmp_path):
    from evaluation.harness.components import build_decorruptor

    cfg = fake_config(
        decorruptors=("none", "nlm", "nlm#strong"), decorruptor_kwargs={"nlm#strong": {"h": 30.0}}
    )
    assert build_decorruptor("nlm#strong", cfg).config.h == 30.0
    assert build_decorruptor("nlm", cfg).config.h != 30.0


class KeywordOnlyAgent:
    """An agent class that does not take the env (built from its own keywords)."""

    def __init__(self, turn_unit: int = 15):
        self.turn_unit = turn_unit

    def reset(self):
        pass

    def act(self, observations, info=None, episode_id=None):
        return {"action": 0}


def test_agent_classes_by_import_path_with_or_without_env():
    env = FakeEnv()
    agent = build_agent("test_harness_integration:KeywordOnlyAgent", env, 30, 0, {})
    assert isinstance(agent, KeywordOnlyAgent) and agent.turn_unit == 30
    fake = build_agent("test_harness_fakes:FakeAgent", env, 15, 3, {"noise": 0.0})
    assert fake.noise == 0.0
    with pytest.raises(ConfigError, match="without act"):
        build_agent("test_harness_fakes:Darken", env, 15, 0, {})
