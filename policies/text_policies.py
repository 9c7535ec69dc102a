"""Text policies for harness tests: they emit NaVid-dialect strings like an LLM agent would.

A text policy has two methods::

    policy.reset(instruction)          # a new episode
    text = policy.next_text(frame)     # frame: HxWx3 uint8 RGB; text: one LLM answer

:class:`TextAgent` turns any text policy into a NaVid-style agent (``reset()``,
``act(observations, info=None, episode_id=None) -> {"action": habitat id, "atomic": step}``)
that parses each answer with :func:`flowdec.parse_action`, queues its atomic steps and pops one
per call.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np

from flowdec.actions import AtomicAction, check_turn_unit
from flowdec.decorruptor import check_frame
from flowdec.errors import ActionParseError, ConfigError
from flowdec.parser import ParsedAction, parse_action


@runtime_checkable
class TextPolicy(Protocol):
    """Anything with ``reset(instruction)`` and ``next_text(frame) -> str``."""

    def reset(self, instruction: str) -> None: ...

    def next_text(self, frame: np.ndarray) -> str: ...


class ScriptedTextPolicy:
    """Returns scripted answers in order, the same script every episode.

    Args:
        texts: the answers, e.g. ["The next action is move forward 75 cm", "stop"].
        then: the answer once the script is used up (default "The next action is stop.").

    Attributes:
        instruction: the current episode's instruction.
        frames: the frames seen this episode (the arrays themselves, not copies).
    """

    def __init__(self, texts: Iterable[str], then: str = "The next action is stop."):
        self.texts = list(texts)
        if not all(isinstance(t, str) for t in self.texts):
            raise ConfigError("ScriptedTextPolicy texts must all be strings")
        self.then = then
        self.reset("")

    def reset(self, instruction: str) -> None:
        self.instruction = instruction
        self.frames: list[np.ndarray] = []
        self._index = 0

    def next_text(self, frame: np.ndarray) -> str:
        self.frames.append(check_frame(frame))
        text = self.texts[self._index] if self._index < len(self.texts) else self.then
        self._index += 1
        return text


class RandomTextPolicy:
    """Random NaVid-dialect answers from a seeded generator (a lower bound for success rates).

    Each answer is "The next action is stop." with probability ``stop_prob``, else a forward move
    of 25/50/75 cm (probability ``forward_prob`` of the rest) or a left/right turn of 1-3 turn
    units, e.g. "The next action is turn left 30 degrees".

    Args:
        seed: seeds the generator (the only source of randomness).
        turn_unit: the benchmark's turn unit in degrees (amounts are multiples of it).
        stop_prob: probability of "stop" per answer.
        forward_prob: probability of a forward move among the non-stop answers.

    ``reset(instruction, seed=None)`` reseeds when ``seed`` is given (else the stream goes on).
    """

    def __init__(
        self,
        seed: int = 0,
        turn_unit: int = 15,
        stop_prob: float = 0.05,
        forward_prob: float = 0.5,
    ):
        self.turn_unit = check_turn_unit(turn_unit)
        for name, p in (("stop_prob", stop_prob), ("forward_prob", forward_prob)):
            if not 0.0 <= p <= 1.0:
                raise ConfigError(f"{name} must be in [0, 1], got {p!r}")
        self.stop_prob = stop_prob
        self.forward_prob = forward_prob
        self._rng = np.random.default_rng(seed)
        self.instruction = ""

    def reset(self, instruction: str, seed: int | None = None) -> None:
        self.instruction = instruction
        if seed is not None:
            self._rng = np.random.default_rng(seed)

    def next_text(self, frame: np.ndarray) -> str:
        check_frame(frame)
        if self._rng.random() < self.stop_prob:
            return "The next action is stop."
        steps = int(self._rng.integers(1, 4))
        if self._rng.random() < self.forward_prob:
            return f"The next action is move forward {25 * steps} cm"
        direction = "left" if self._rng.random() < 0.5 else "right"
        return f"The next action is turn {direction} {self.turn_unit * steps} degrees"


class TextAgent:
    """A NaVid-style agent around a text policy: one answer, a queue of steps, one step per call.

    Args:
        policy: a :class:`TextPolicy`.
        dialect: how to read the policy's answers (default "navid").
        turn_unit: the benchmark's turn unit.
        max_repeat: at most this many steps per answer (NaVid: 3).
        on_unparsable: "stop" (default): an answer without a recognisable action ends the
            episode with STOP (never a random action); "raise": re-raise the ActionParseError.

    Attributes:
        rgb_list: every frame ``act`` received this episode (the agent's history).
        texts: the answers of this episode; ``parsed``: their :class:`ParsedAction` s
            (None for an unparsable answer); ``num_parse_failures``.
    """

    def __init__(
        self,
        policy: TextPolicy,
        dialect: str = "navid",
        turn_unit: int = 15,
        max_repeat: int | None = 3,
        on_unparsable: Literal["stop", "raise"] = "stop",
    ):
        if on_unparsable not in ("stop", "raise"):
            raise ConfigError(f"on_unparsable must be 'stop' or 'raise', got {on_unparsable!r}")
        self.policy = policy
        self.dialect = dialect
        self.turn_unit = check_turn_unit(turn_unit)
        self.max_repeat = max_repeat
        self.on_unparsable = on_unparsable
        self.num_parse_failures = 0
        self.reset()

    def reset(self, instruction: str | None = None) -> None:
        self.rgb_list: list[np.ndarray] = []
        self.texts: list[str] = []
        self.parsed: list[ParsedAction | None] = []
        self._queue: list[AtomicAction] = []
        self._instruction = instruction
        self._policy_reset = False

    def act(
        self, observations: Mapping[str, Any], info: Any = None, episode_id: Any = None
    ) -> dict[str, Any]:
        """Returns ``{"action": habitat id, "atomic": the AtomicAction}``."""
        frame = observations["rgb"]
        self.rgb_list.append(frame)
        if not self._policy_reset:
            instruction = self._instruction
            if instruction is None:
                raw = observations.get("instruction", "")
                instruction = raw.get("text", "") if isinstance(raw, Mapping) else str(raw)
            self.policy.reset(instruction)
            self._policy_reset = True
        if not self._queue:
            text = self.policy.next_text(frame)
            self.texts.append(text)
            try:
                parsed = parse_action(text, self.dialect, self.turn_unit, self.max_repeat)
            except ActionParseError:
                self.num_parse_failures += 1
                self.parsed.append(None)
                if self.on_unparsable == "raise":
                    raise
                self._queue = [AtomicAction.STOP]
            else:
                self.parsed.append(parsed)
                self._queue = list(parsed.atomic)
        action = self._queue.pop(0)
        return {"action": action.habitat_id, "atomic": action}
