"""The privileged oracle text policy: the world's shortest-path actions written as NaVid text.

It reads the environment (not the frames), asks the oracle follower for the next atomic action
and answers "The next action is move forward 25 cm" / "turn left 15 degrees" / "stop"; the answer
goes through :func:`flowdec.parse_action` like any LLM answer. One answer per step (the oracle is
re-asked at every pose, so it never queues a stale plan): this is the upper bound a text agent can
reach in the world. Same signature as NaVid's agent: ``reset()``, ``act(observations, info=None,
episode_id=None) -> {"action": habitat id}``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from flowdec.actions import AtomicAction, check_turn_unit
from flowdec.errors import ConfigError
from flowdec.parser import parse_action
from policies.lm_agent.text import Command


def _default_oracle(env: Any) -> Any:
    from evaluation.world import OracleFollower

    return OracleFollower(env)


class OracleTextPolicy:
    """Text policy (``reset(instruction)``, ``next_text(frame)``) that voices the oracle.

    Args:
        env: the environment the agent acts in (privileged access).
        turn_unit: the benchmark's turn unit (must match the env's).
        seed: unused (the oracle is deterministic); accepted for the harness's factories.
        oracle: an object with ``action() -> AtomicAction``; default the world's
            ``OracleFollower(env)``.
    """

    def __init__(self, env: Any, turn_unit: int = 15, seed: int = 0, oracle: Any = None):
        self.env = env
        self.turn_unit = check_turn_unit(turn_unit)
        env_unit = getattr(env, "turn_unit", turn_unit)
        if env_unit != turn_unit:
            raise ConfigError(f"turn_unit {turn_unit} does not match the env's {env_unit}")
        self.oracle = oracle if oracle is not None else _default_oracle(env)
        self.instruction = ""

    def reset(self, instruction: str = "") -> None:
        self.instruction = instruction

    def next_text(self, frame: np.ndarray | None = None) -> str:
        """The oracle's next step as NaVid text (the frame is ignored)."""
        action = self.oracle.action()
        if not isinstance(action, AtomicAction):
            raise ConfigError(f"oracle.action() must give an AtomicAction, got {action!r}")
        return Command(action).text()


class OracleTextAgent:
    """NaVid-style agent around :class:`OracleTextPolicy`.

    Attributes:
        texts: the answers of this episode; ``rgb_list``: the frames ``act`` received.
    """

    def __init__(self, env: Any, turn_unit: int = 15, seed: int = 0, oracle: Any = None):
        self.policy = OracleTextPolicy(env, turn_unit, seed, oracle)
        self.turn_unit = self.policy.turn_unit
        self.reset()

    def reset(self) -> None:
        self.texts: list[str] = []
        self.rgb_list: list[np.ndarray] = []
        self._queue: list[AtomicAction] = []

    def act(self, observations: dict, info: Any = None, episode_id: Any = None) -> dict:
        """{"action": habitat id} of the oracle's next step (parsed from its text)."""
        self.rgb_list.append(observations["rgb"])
        if not self._queue:
            text = self.policy.next_text(observations["rgb"])
            self.texts.append(text)
            self._queue = list(parse_action(text, "navid", self.turn_unit, max_repeat=3).atomic)
        return {"action": self._queue.pop(0).habitat_id}
