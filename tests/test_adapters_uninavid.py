"""Uni-NaVid adapter: stored frames are decorrupted; executed steps reach the decorruptor."""

from __future__ import annotations

import numpy as np
import pytest

from adapters.uninavid import UniNaVidAdapter, answer_text
from flowdec import ActionParseError, AtomicAction, ConfigError, hookimpl
from flowdec.plugins import install, new_plugin_manager
from policies.mocks import MockUniNaVidAgent, RecordingDecorruptor

F = AtomicAction.FORWARD_25
L30, R30 = AtomicAction.TURN_LEFT_30, AtomicAction.TURN_RIGHT_30
SCRIPT = ["forward forward left right", "left left forward stop", "right forward forward forward"]


def frames(n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 250, (4, 6, 3), dtype=np.uint8) for _ in range(n)]


def test_receding_horizon_one_step_per_call():
    agent = MockUniNaVidAgent(SCRIPT)
    decorruptor = RecordingDecorruptor(delta=1)
    adapter = UniNaVidAdapter(agent, decorruptor, turn_unit=30)
    adapter.reset("vln")
    raw = frames(4)
    for frame in raw:
        data = {"observations": frame, "instruction": "walk to the sofa"}
        result = adapter.act(data)
        assert data["observations"] is frame and 1 <= len(result["actions"]) <= 4
    # the loop executes the first word of each answer: forward, left, right
    assert decorruptor.actions == [None, F, L30, R30]
    assert adapter.executed == [F, L30, R30]
    for stored, frame in zip(agent.rgb_list, raw, strict=True):
        np.testing.assert_array_equal(stored, frame + 1)
    assert adapter.last_plan.atomic == (AtomicAction.STOP,)  # the script ran out: "stop"


def test_all_steps_executed_unseen_go_to_the_action_hook_in_order():
    class Steps:
        def __init__(self):
            self.seen = []

        @hookimpl
        def flowdec_action_executed(self, action, episode_id):
            self.seen.append(action)

    pm = new_plugin_manager(load_entrypoints=False)
    decorruptor = RecordingDecorruptor()
    install(decorruptor, plugin_manager=pm)
    steps = Steps()
    pm.register(steps)
    agent = MockUniNaVidAgent(["forward forward left right", "left stop"])
    adapter = UniNaVidAdapter(agent, turn_unit=30, steps_per_call=None, plugin_manager=pm)
    for frame in frames(3):
        adapter.act({"observations": frame, "instruction": "go"})
    assert steps.seen == [F, F, L30, R30, L30, AtomicAction.STOP]
    # frames 4 steps apart / 2 steps apart: no single atomic step links them
    assert decorruptor.actions == [None, None, None]
    assert adapter.num_multi_step_gaps == 2


def test_steps_per_call_one_of_several_and_explicit_executed():
    decorruptor = RecordingDecorruptor()
    agent = MockUniNaVidAgent(["right left", "forward", "left"])
    adapter = UniNaVidAdapter(agent, decorruptor, turn_unit=15, steps_per_call=1)
    raw = frames(3)
    adapter.act({"observations": raw[0], "instruction": "go"})
    adapter.act({"observations": raw[1], "instruction": "go"}, executed=[AtomicAction.STOP])
    adapter.act({"observations": raw[2], "instruction": "go"})
    assert decorruptor.actions == [None, AtomicAction.STOP, F]
    with pytest.raises(TypeError):
        adapter.act({"observations": raw[0], "instruction": "go"}, executed=[1])


class TextAgent:
    """Returns raw strings, like a Uni-NaVid variant without its own word filter."""

    def __init__(self, outputs):
        self.outputs = list(outputs)
        self.rgb_list = []

    def reset(self, task_type="vln"):
        self.rgb_list = []

    def act(self, data):
        self.rgb_list.append(data["observations"])
        return self.outputs.pop(0)


def test_unparsable_answer_gives_no_action_next_and_is_counted():
    decorruptor = RecordingDecorruptor()
    adapter = UniNaVidAdapter(
        TextAgent(["forward", "I am lost", "left"]), decorruptor, turn_unit=30
    )
    for frame in frames(3):
        adapter.act({"observations": frame, "instruction": "go"})
    assert decorruptor.actions == [None, F, None]
    assert adapter.num_parse_failures == 1
    assert adapter.last_parse_error.text == "I am lost"
    strict = UniNaVidAdapter(TextAgent(["???"]), RecordingDecorruptor(), turn_unit=30, strict=True)
    with pytest.raises(ActionParseError):
        strict.act({"observations": frames(1)[0], "instruction": "go"})


def test_bgr_frames_reach_the_decorruptor_as_rgb():
    decorruptor = RecordingDecorruptor(delta=1)
    agent = MockUniNaVidAgent(["stop"])
    adapter = UniNaVidAdapter(agent, decorruptor, turn_unit=30, bgr=True)
    bgr = np.zeros((2, 3, 3), np.uint8)
    bgr[..., 0] = 200  # blue channel first in BGR
    adapter.act({"observations": bgr, "instruction": "go"})
    assert np.all(decorruptor.inputs[0][..., 2] == 200) and np.all(
        decorruptor.inputs[0][..., 0] == 0
    )
    np.testing.assert_array_equal(agent.rgb_list[0], bgr + 1)  # back in BGR for the agent


def test_reset_starts_a_new_episode_and_fail_open():
    decorruptor = RecordingDecorruptor(fail_at={1})
    agent = MockUniNaVidAgent(["forward"] * 4)
    adapter = UniNaVidAdapter(agent, decorruptor, turn_unit=30)
    raw = frames(2)
    adapter.act({"observations": raw[0], "instruction": "go"})
    adapter.act({"observations": raw[1], "instruction": "go"})
    np.testing.assert_array_equal(agent.rgb_list[1], raw[1])  # failed: raw frame
    assert adapter.num_failures == 1
    adapter.reset("vln")
    adapter.act({"observations": raw[0], "instruction": "go"})
    assert decorruptor.num_resets == 2 and decorruptor.actions == [None, None]
    assert agent.task_type == "vln"


def test_answer_text_and_checks():
    assert answer_text({"actions": ["forward", "left"]}) == "forward left"
    assert answer_text({"raw_output": "stop"}) == "stop"
    assert answer_text("left") == "left"
    assert answer_text(["right", "stop"]) == "right stop"
    assert answer_text(42) == ""
    with pytest.raises(ConfigError):
        UniNaVidAdapter(
            MockUniNaVidAgent([]), RecordingDecorruptor(), turn_unit=30, steps_per_call=0
        )
    adapter = UniNaVidAdapter(MockUniNaVidAgent([]), RecordingDecorruptor(), turn_unit=30)
    with pytest.raises(TypeError):
        adapter.act(frames(1)[0])
