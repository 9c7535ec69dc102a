"""Mock agents with the real signatures and history behaviour of NaVid, Uni-NaVid and habitat-lab
agents, emitting scripted LLM strings; and a recording decorruptor. Used by the adapter tests.

- :class:`MockNaVidAgent`: ``reset()``, ``act(observations, info, episode_id) -> {"action": int}``;
  appends ``observations["rgb"]`` to ``rgb_list`` on every call, parses its LLM string with
  NaVid's own rules (:func:`navid_extract`) into a queue of habitat ids and pops one per call.
- :class:`MockUniNaVidAgent`: ``reset(task_type)``, ``act({"observations": img, "instruction":
  str})`` -> ``{"step", "actions": [up to 4 words], "raw_output"}``; stores every frame.
- :class:`MockHabitatAgent`: habitat-lab ``Agent``: ``reset()``, ``act(observations)``.
- :class:`RecordingDecorruptor`: adds ``delta`` to every pixel (mod 256) and logs the actions.
"""

from __future__ import annotations

import re
from collections.abc import Collection, Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from flowdec.actions import AtomicAction, check_turn_unit
from flowdec.decorruptor import Decorruptor


class _Script:
    """Scripted LLM outputs, one per inference; ``then`` once the script is used up."""

    def __init__(self, texts: Iterable[str], then: str):
        self.texts = list(texts)
        self.then = then
        self.index = 0

    def next(self) -> str:
        text = self.texts[self.index] if self.index < len(self.texts) else self.then
        self.index += 1
        return text


def navid_extract(output: str) -> tuple[int | None, float | None]:
    """NaVid's own parser: (0 stop / 1 forward / 2 left / 3 right, first number) or (None, None).

    It checks "stop", "forward", "left", "right" as substrings in that order and takes the first
    integer anywhere in the text, as NaVid's ``extract_result`` does.
    """
    if "stop" in output:
        return 0, None
    for index, word in ((1, "forward"), (2, "left"), (3, "right")):
        if word in output:
            match = re.search(r"-?\d+", output)
            return (index, float(match.group())) if match else (None, None)
    return None, None


class MockNaVidAgent:
    """NaVid's agent loop with a scripted LLM.

    Args:
        script: the LLM's answers, one per inference (after the script: "stop").
        turn_unit: degrees per habitat turn step when expanding "turn left N degrees".
        cap: at most this many queued steps per answer (NaVid: 3).
        seed: seeds the random action NaVid queues when its parser finds nothing.

    Attributes:
        rgb_list: every frame ``act`` received in this episode (NaVid's history), in order.
        outputs: the LLM strings used in this episode.
        pending_action_list: queued habitat ids.
    """

    def __init__(self, script: Iterable[str], turn_unit: int = 30, cap: int = 3, seed: int = 0):
        self._script = _Script(script, "stop")
        self.turn_unit = check_turn_unit(turn_unit)
        self.cap = cap
        self._rng = np.random.default_rng(seed)
        self.episode_id: Any = None
        self.num_resets = 0
        self.reset()

    def reset(self) -> None:
        self.rgb_list: list[np.ndarray] = []
        self.outputs: list[str] = []
        self.pending_action_list: list[int] = []
        self.num_resets += 1

    def act(self, observations: Mapping[str, Any], info: Any, episode_id: Any) -> dict[str, int]:
        self.episode_id = episode_id
        self.rgb_list.append(observations["rgb"])
        if self.pending_action_list:
            return {"action": self.pending_action_list.pop(0)}
        navigation = self._script.next()
        self.outputs.append(navigation)
        index, num = navid_extract(navigation)
        if index == 0:
            self.pending_action_list.append(0)
        elif index == 1 and num is not None:
            self.pending_action_list.extend([1] * min(self.cap, int(num // 25)))
        elif index in (2, 3) and num is not None:
            self.pending_action_list.extend([index] * min(self.cap, int(num // self.turn_unit)))
        if not self.pending_action_list:  # NaVid queues a random move here
            self.pending_action_list.append(int(self._rng.integers(1, 4)))
        return {"action": self.pending_action_list.pop(0)}


_UNINAVID_WORDS = ("forward", "left", "right", "stop")


class MockUniNaVidAgent:
    """Uni-NaVid's offline agent with a scripted LLM.

    Args:
        script: the LLM's answers (four space-separated words each), one per call; after the
            script: "stop".

    Attributes:
        rgb_list: every frame ``act`` received since ``reset``, in order.
        outputs: the LLM strings used since ``reset``.
        task_type: the task type given to ``reset``.
    """

    def __init__(self, script: Iterable[str]):
        self._script = _Script(script, "stop")
        self.reset()

    def reset(self, task_type: str = "vln") -> None:
        self.task_type = task_type
        self.rgb_list: list[np.ndarray] = []
        self.outputs: list[str] = []
        self.executed_steps = 0

    def act(self, data: Mapping[str, Any]) -> dict[str, Any]:
        self.rgb_list.append(data["observations"])
        navigation = self._script.next()
        self.outputs.append(navigation)
        words = re.sub(r"[,.\n\r\t]+", " ", navigation.lower()).split()
        actions = [w for w in words if w in _UNINAVID_WORDS][:4] or ["stop"]
        self.executed_steps += 1
        return {"step": self.executed_steps, "actions": actions, "raw_output": navigation}


class MockHabitatAgent:
    """A habitat-lab ``Agent``: ``reset()``, ``act(observations) -> {"action": int}``.

    Args:
        actions: habitat action ids to return in order (after them: 0, STOP).

    Attributes:
        rgb_list: every frame ``act`` received since ``reset``.
    """

    def __init__(self, actions: Sequence[int | str]):
        self.actions = list(actions)
        self.reset()

    def reset(self) -> None:
        self.rgb_list: list[np.ndarray] = []
        self._index = 0

    def act(self, observations: Mapping[str, Any]) -> dict[str, int | str]:
        self.rgb_list.append(observations["rgb"])
        action = self.actions[self._index] if self._index < len(self.actions) else 0
        self._index += 1
        return {"action": action}


class RecordingDecorruptor(Decorruptor):
    """Adds ``delta`` to every pixel (mod 256) and logs what it received.

    Args:
        delta: added to every pixel value, wrapping at 256.
        fail_at: 0-based call indices at which ``decorrupt`` raises RuntimeError.

    Attributes:
        actions: the ``action`` of every call, in order (None included).
        inputs: a copy of every input frame, in order.
        num_resets: how many times ``reset`` was called.
        calls: how many times ``decorrupt`` was called (failed calls included).
    """

    name = "recording"

    def __init__(self, delta: int = 1, fail_at: Collection[int] = ()):
        self.delta = int(delta)
        self.fail_at = set(fail_at)
        self.actions: list[AtomicAction | None] = []
        self.inputs: list[np.ndarray] = []
        self.num_resets = 0
        self.calls = 0

    def reset(self) -> None:
        self.num_resets += 1

    def _decorrupt(self, frame: np.ndarray, action: AtomicAction | None) -> np.ndarray:
        index = self.calls
        self.calls += 1
        if index in self.fail_at:
            raise RuntimeError(f"RecordingDecorruptor: scripted failure at call {index}")
        self.actions.append(action)
        self.inputs.append(frame.copy())
        return (frame.astype(np.uint16) + self.delta).astype(np.uint8)
