"""One contract run over every adapter: the agent sees decorrupted copies, inputs stay untouched,
fail-open passes the caller's own untouched frame and counts, strict raises, episode hooks fire
once per episode."""

from __future__ import annotations

from collections.abc import Callable

import gymnasium
import numpy as np
import pytest
import torch

from adapters.gym import FlowDecObservationWrapper
from adapters.gym_vector import FlowDecVectorObservationWrapper
from adapters.habitat import HabitatAgentAdapter
from adapters.navid import NaVidAdapter
from adapters.obs_transformer import FlowDecObservationTransformer
from adapters.uninavid import UniNaVidAdapter
from flowdec import AtomicAction, hookimpl
from flowdec.plugins import install, new_plugin_manager
from policies.mocks import (
    MockHabitatAgent,
    MockNaVidAgent,
    MockUniNaVidAgent,
    MockUniNaVidBenchmarkAgent,
    RecordingDecorruptor,
)

RAW = [np.full((3, 4, 3), 40 * (i + 1), np.uint8) for i in range(3)]


class Episodes:
    def __init__(self):
        self.events: list[str] = []

    @hookimpl
    def flowdec_episode_start(self, episode_id):
        self.events.append("start")

    @hookimpl
    def flowdec_episode_end(self, episode_id):
        self.events.append("end")


def plugin_manager(decorruptor):
    pm = new_plugin_manager(load_entrypoints=False)
    install(decorruptor, plugin_manager=pm)
    episodes = Episodes()
    pm.register(episodes)
    return pm, episodes


# Each runner feeds RAW through one adapter and returns (frames the agent got, adapter).
Runner = Callable[..., tuple[list[np.ndarray], object]]


def run_navid(pm, strict):
    agent = MockNaVidAgent(["move forward 75 cm."])
    adapter = NaVidAdapter(agent, turn_unit=30, strict=strict, plugin_manager=pm)
    for frame in RAW:
        adapter.act({"rgb": frame, "instruction": {"text": "go"}}, {}, "ep")
    return agent.rgb_list, adapter


def run_habitat(pm, strict):
    agent = MockHabitatAgent([1, 1, 1])
    adapter = HabitatAgentAdapter(agent, turn_unit=15, strict=strict, plugin_manager=pm)
    for frame in RAW:
        adapter.act({"rgb": frame})
    return agent.rgb_list, adapter


def run_uninavid(pm, strict):
    agent = MockUniNaVidAgent(["forward forward forward forward"] * 3)
    adapter = UniNaVidAdapter(
        agent, turn_unit=30, channel_order="rgb", strict=strict, plugin_manager=pm
    )
    for frame in RAW:
        adapter.act({"observations": frame, "instruction": "go"})
    return agent.history, adapter


def run_uninavid_benchmark(pm, strict):
    # EVT-Bench: RGBA camera; the adapter cleans RGB and gives back the caller's alpha
    agent = MockUniNaVidBenchmarkAgent(["forward left"] * 3)
    adapter = UniNaVidAdapter(
        agent, turn_unit=30, channel_order="rgb", strict=strict, plugin_manager=pm
    )
    alpha = np.full(RAW[0].shape[:2] + (1,), 255, np.uint8)
    got = []
    for frame in RAW:
        rgba = np.concatenate([frame, alpha], axis=-1)
        adapter.act({"agent_1_articulated_agent_jaw_rgb": rgba}, {}, "follow", "ep")
        got.append(agent.history[-1])
    return got, adapter


def run_transformer(pm, strict):
    # the transformer owns one decorruptor per env: take the pm's decorruptor for env 0
    decorruptor = next(p.decorruptor for p in pm.get_plugins() if hasattr(p, "decorruptor"))
    transformer = FlowDecObservationTransformer(decorruptor, turn_unit=15, strict=strict)
    got = []
    for k, frame in enumerate(RAW):
        if k:
            transformer.record_step([1])
        got.append(transformer({"rgb": torch.from_numpy(frame[None])})["rgb"][0].numpy())
    return got, transformer


class FrameEnv(gymnasium.Env):
    observation_space = gymnasium.spaces.Box(0, 255, (3, 4, 3), np.uint8)
    action_space = gymnasium.spaces.Discrete(4)

    def reset(self, *, seed=None, options=None):
        self.t = 0
        return RAW[0], {}

    def step(self, action):
        self.t += 1
        return RAW[self.t], 0.0, False, False, {}


def run_gym(pm, strict):
    wrapped = FlowDecObservationWrapper(FrameEnv(), turn_unit=15, strict=strict, plugin_manager=pm)
    got = [wrapped.reset()[0]]
    for _ in RAW[1:]:
        got.append(wrapped.step(1)[0])
    return got, wrapped


def run_gym_vector(pm, strict):
    # one sub-env; the wrapper owns its decorruptor (no plugin manager): take the pm's
    decorruptor = next(p.decorruptor for p in pm.get_plugins() if hasattr(p, "decorruptor"))
    envs = gymnasium.vector.SyncVectorEnv([FrameEnv])
    wrapped = FlowDecVectorObservationWrapper(envs, decorruptor, turn_unit=15, strict=strict)
    got = [wrapped.reset()[0][0]]
    for _ in RAW[1:]:
        got.append(wrapped.step(np.array([1]))[0][0])
    return got, wrapped


RUNNERS = {
    "navid": run_navid,
    "habitat": run_habitat,
    "uninavid": run_uninavid,
    "uninavid_benchmark": run_uninavid_benchmark,
    "obs_transformer": run_transformer,
    "gym": run_gym,
    "gym_vector": run_gym_vector,
}


@pytest.mark.parametrize("name", sorted(RUNNERS))
def test_agent_sees_decorrupted_copies_and_inputs_stay_untouched(name):
    decorruptor = RecordingDecorruptor(delta=1)
    pm, episodes = plugin_manager(decorruptor)
    got, adapter = RUNNERS[name](pm, strict=False)
    assert len(got) == len(RAW)
    for clean, raw, i in zip(got, RAW, range(len(RAW)), strict=True):
        np.testing.assert_array_equal(clean, raw + 1)
        assert np.all(raw == 40 * (i + 1))
    assert decorruptor.actions[0] is None and len(decorruptor.actions) == 3
    assert all(isinstance(a, AtomicAction) for a in decorruptor.actions[1:])
    assert adapter.num_failures == 0 and adapter.last_error is None
    if name not in ("obs_transformer", "gym_vector"):  # they use per-env private managers
        assert episodes.events == ["start"]


@pytest.mark.parametrize("name", sorted(RUNNERS))
def test_fail_open_and_strict(name):
    decorruptor = RecordingDecorruptor(delta=1, fail_at={1})
    pm, _ = plugin_manager(decorruptor)
    got, adapter = RUNNERS[name](pm, strict=False)
    np.testing.assert_array_equal(got[1], RAW[1])  # raw frame passed through
    np.testing.assert_array_equal(got[2], RAW[2] + 1)
    assert adapter.num_failures == 1 and isinstance(adapter.last_error, RuntimeError)
    pm, _ = plugin_manager(RecordingDecorruptor(fail_at={0}))
    with pytest.raises(RuntimeError, match="scripted failure"):
        RUNNERS[name](pm, strict=True)


def test_episode_ends_when_a_habitat_agent_stops():
    decorruptor = RecordingDecorruptor()
    pm, episodes = plugin_manager(decorruptor)
    adapter = HabitatAgentAdapter(MockHabitatAgent([1, 0]), turn_unit=15, plugin_manager=pm)
    for frame in RAW[:2]:
        adapter.act({"rgb": frame})
    assert episodes.events == ["start", "end"]
    adapter.act({"rgb": RAW[2]})  # a loop that goes on after STOP gets a new episode
    # (which the mock, out of script, stops at once)
    assert episodes.events == ["start", "end", "start", "end"]
    assert decorruptor.actions == [None, AtomicAction.FORWARD_25, None]


class WritesThenFails(RecordingDecorruptor):
    """Scribbles over its input frame, then fails, on the calls in ``fail_at``.

    ``Decorruptor.decorrupt`` hands ``_decorrupt`` a read-only view, so the write itself raises
    (issue 19); either way the call fails once and counts once.
    """

    def _decorrupt(self, frame, action):
        if self.calls in self.fail_at:
            self.calls += 1
            frame[...] = 7  # a buggy decorruptor writing into the frame it was given
            raise RuntimeError("WritesThenFails: scripted failure after the write")
        return super()._decorrupt(frame, action)


@pytest.mark.parametrize("name", sorted(RUNNERS))
def test_fail_open_passes_the_callers_untouched_frame(name):
    decorruptor = WritesThenFails(delta=1, fail_at={1})
    pm, _ = plugin_manager(decorruptor)
    got, adapter = RUNNERS[name](pm, strict=False)
    np.testing.assert_array_equal(got[1], RAW[1])  # not the scribbled copy
    assert all(np.all(raw == 40 * (i + 1)) for i, raw in enumerate(RAW))
    assert adapter.num_failures == 1
