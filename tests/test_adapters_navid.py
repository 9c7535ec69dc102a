"""NaVid adapter: history holds decorrupted frames; the decorruptor sees the popped queue steps."""

from __future__ import annotations

import numpy as np
import pytest

import flowdec
from adapters.navid import NaVidAdapter
from flowdec import ActionParseError, AtomicAction, ConfigError, FrameError
from flowdec.plugins import new_plugin_manager, use_plugin_manager
from policies.mocks import MockNaVidAgent, RecordingDecorruptor

F = AtomicAction.FORWARD_25
L30, R30 = AtomicAction.TURN_LEFT_30, AtomicAction.TURN_RIGHT_30
SCRIPT = [
    "The next action is move forward 75 cm",
    "The next action is turn left 60 degrees",
    "stop",
]


def frames(n: int, shape=(6, 8, 3)) -> list[np.ndarray]:
    return [np.full(shape, 10 * (i + 1), dtype=np.uint8) for i in range(n)]


def run_episode(adapter, raw_frames, episode_id="ep-1", max_steps=20):
    """A habitat-like loop: each frame is what the previous returned action led to."""
    returned = []
    observations = []
    for raw in raw_frames[:max_steps]:
        obs = {"rgb": raw, "instruction": {"text": "go to the kitchen"}}
        observations.append(obs)
        result = adapter.act(obs, {"top_down_map": None}, episode_id)
        returned.append(result["action"])
        if result["action"] == 0:
            break
    return returned, observations


def test_history_holds_decorrupted_frames_and_actions_follow_the_queue():
    agent = MockNaVidAgent(SCRIPT, turn_unit=30)
    decorruptor = RecordingDecorruptor(delta=1)
    adapter = NaVidAdapter(agent, decorruptor, turn_unit=30)
    raw = frames(10)
    returned, observations = run_episode(adapter, raw)
    # "75 cm" -> 3 forward steps popped one per call, "60 degrees" -> 2 left turns, then stop
    assert returned == [1, 1, 1, 2, 2, 0]
    assert agent.outputs == SCRIPT
    # the decorruptor saw, with each frame, the step executed before it, in order
    assert decorruptor.actions == [None, F, F, F, L30, L30]
    # the agent's history holds the decorrupted frames, not the raw ones
    assert len(agent.rgb_list) == 6
    for stored, original in zip(agent.rgb_list, raw, strict=False):
        np.testing.assert_array_equal(stored, original + 1)
    # the observations were copied, never changed
    for obs, original in zip(observations, raw, strict=False):
        assert obs["rgb"] is original and np.all(original == original.flat[0])
    assert adapter.executed == [F, F, F, L30, L30, AtomicAction.STOP]
    assert adapter.num_frames == 6 and adapter.num_failures == 0


def test_reset_starts_a_new_episode():
    agent = MockNaVidAgent(SCRIPT + SCRIPT, turn_unit=30)
    decorruptor = RecordingDecorruptor()
    adapter = NaVidAdapter(agent, decorruptor, turn_unit=30)
    run_episode(adapter, frames(10))
    adapter.reset()
    assert agent.rgb_list == []
    run_episode(adapter, frames(10), episode_id="ep-2")
    assert decorruptor.num_resets == 2
    assert decorruptor.actions == [None, F, F, F, L30, L30] * 2


def test_new_episode_id_without_reset_starts_an_episode():
    decorruptor = RecordingDecorruptor()
    adapter = NaVidAdapter(MockNaVidAgent(["forward 50 cm"] * 4), decorruptor, turn_unit=30)
    adapter.act({"rgb": frames(1)[0]}, None, "a")
    adapter.act({"rgb": frames(1)[0]}, None, "a")
    adapter.act({"rgb": frames(1)[0]}, None, "b")
    assert decorruptor.actions == [None, F, None]
    assert decorruptor.num_resets == 2


def test_turn_unit_15_maps_habitat_turns_to_15_degree_steps():
    agent = MockNaVidAgent(["turn right 45 degrees", "stop"], turn_unit=15)
    decorruptor = RecordingDecorruptor()
    returned, _ = run_episode(NaVidAdapter(agent, decorruptor, turn_unit=15), frames(6))
    assert returned == [3, 3, 3, 0]
    assert decorruptor.actions == [None] + [AtomicAction.TURN_RIGHT_15] * 3


def test_fail_open_passes_the_raw_frame_and_records_it():
    agent = MockNaVidAgent(SCRIPT, turn_unit=30)
    decorruptor = RecordingDecorruptor(delta=1, fail_at={1})
    adapter = NaVidAdapter(agent, decorruptor, turn_unit=30)
    raw = frames(10)
    returned, _ = run_episode(adapter, raw)
    assert returned == [1, 1, 1, 2, 2, 0]  # the agent went on
    np.testing.assert_array_equal(agent.rgb_list[1], raw[1])  # raw frame passed through
    np.testing.assert_array_equal(agent.rgb_list[2], raw[2] + 1)
    assert adapter.num_failures == 1
    assert isinstance(adapter.last_error, RuntimeError)
    assert decorruptor.actions == [None, F, F, L30, L30]  # the failed call logged nothing


def test_strict_raises_and_the_agent_is_not_called():
    agent = MockNaVidAgent(SCRIPT, turn_unit=30)
    adapter = NaVidAdapter(agent, RecordingDecorruptor(fail_at={0}), turn_unit=30, strict=True)
    with pytest.raises(RuntimeError, match="scripted failure"):
        adapter.act({"rgb": frames(1)[0]}, None, "e")
    assert agent.rgb_list == []


def test_bad_frame_fail_open_and_strict():
    bad = {"rgb": np.zeros((6, 8, 3), np.float32)}
    agent = MockNaVidAgent(SCRIPT)
    adapter = NaVidAdapter(agent, RecordingDecorruptor(), turn_unit=30)
    adapter.act(bad, None, "e")
    assert isinstance(adapter.last_error, FrameError)
    assert agent.rgb_list[0] is bad["rgb"]
    strict = NaVidAdapter(MockNaVidAgent(SCRIPT), RecordingDecorruptor(), turn_unit=30, strict=True)
    with pytest.raises(FrameError):
        strict.act(bad, None, "e")


class OddAgent:
    def __init__(self, outputs):
        self.outputs = list(outputs)
        self.rgb_list = []

    def reset(self):
        self.rgb_list = []

    def act(self, observations, info, episode_id):
        self.rgb_list.append(observations["rgb"])
        return {"action": self.outputs.pop(0)}


def test_unknown_agent_output_gives_no_action_next_and_is_counted():
    decorruptor = RecordingDecorruptor()
    adapter = NaVidAdapter(OddAgent(["jump", "MOVE_FORWARD", 1]), decorruptor, turn_unit=30)
    for raw in frames(3):
        adapter.act({"rgb": raw}, None, "e")
    assert decorruptor.actions == [None, None, F]
    assert adapter.num_unknown_actions == 1
    strict = NaVidAdapter(OddAgent(["jump"]), RecordingDecorruptor(), turn_unit=30, strict=True)
    with pytest.raises(ActionParseError):
        strict.act({"rgb": frames(1)[0]}, None, "e")


def test_record_executed_overrides():
    decorruptor = RecordingDecorruptor()
    adapter = NaVidAdapter(MockNaVidAgent(["forward 75 cm"]), decorruptor, turn_unit=30)
    adapter.act({"rgb": frames(1)[0]}, None, "e")
    adapter.record_executed(AtomicAction.STOP)
    adapter.act({"rgb": frames(1)[0]}, None, "e")
    assert decorruptor.actions == [None, AtomicAction.STOP]
    with pytest.raises(TypeError):
        adapter.record_executed(1)


def test_default_plugin_manager_via_flowdec_install():
    with use_plugin_manager(new_plugin_manager(load_entrypoints=False)):
        decorruptor = RecordingDecorruptor(delta=3)
        flowdec.install(decorruptor)
        agent = MockNaVidAgent(SCRIPT)
        adapter = NaVidAdapter(agent, turn_unit=30)
        run_episode(adapter, frames(10))
        assert decorruptor.actions == [None, F, F, F, L30, L30]
        assert np.all(agent.rgb_list[0] == 13)
        assert adapter.rgb_list is agent.rgb_list  # attributes forward to the agent


def test_constructor_checks():
    with pytest.raises(ConfigError):
        NaVidAdapter(MockNaVidAgent([]), RecordingDecorruptor(), turn_unit=45)
    with pytest.raises(ConfigError):
        NaVidAdapter(
            MockNaVidAgent([]),
            RecordingDecorruptor(),
            turn_unit=30,
            plugin_manager=new_plugin_manager(load_entrypoints=False),
        )
    with pytest.raises(TypeError):
        NaVidAdapter(object(), RecordingDecorruptor(), turn_unit=30)
