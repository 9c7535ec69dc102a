"""A gymnasium ``ObservationWrapper`` that decorrupts every observation an env returns.

Observations are a dict with an ``"rgb"`` HxWx3 uint8 frame (a new dict comes back) or a bare
frame (MiniWorld's image observations). The decorruptor receives the atomic action the wrapped
env just executed, read from the action passed to ``step`` by ``action_to_atomic``:

- default: an :class:`~flowdec.AtomicAction` as is; a habitat id 0-3 (or name) under
  ``turn_unit``;
- :func:`miniworld_action_map` for MiniWorld's discrete actions (turn_left, turn_right,
  move_forward, ..., done); any mapping ``env action -> AtomicAction`` or a callable works.

An action that maps to None (e.g. MiniWorld's ``move_back``) is no atomic step: the next frame
gets ``action=None`` mid-episode. ``reset()`` starts an episode (action None); an episode ends
when ``step`` reports ``terminated`` or ``truncated``, or at the next ``reset()``. Fail-open:
see :mod:`adapters._common`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import gymnasium
import numpy as np
import pluggy

from adapters._common import DecorruptingAdapter, atomic_from_habitat
from flowdec.actions import AtomicAction, check_turn_unit
from flowdec.decorruptor import Decorruptor
from flowdec.errors import ConfigError


def miniworld_action_map(turn_unit: int) -> dict[int, AtomicAction]:
    """MiniWorld's action ids -> atomic steps (0 turn_left, 1 turn_right, 2 move_forward, 7 done).

    MiniWorld's ``turn_step`` and ``forward_step`` must match (``turn_unit`` degrees, 0.25 m).
    """
    check_turn_unit(turn_unit)
    return {
        0: AtomicAction.turn("left", turn_unit),
        1: AtomicAction.turn("right", turn_unit),
        2: AtomicAction.FORWARD_25,
        7: AtomicAction.STOP,
    }


class FlowDecObservationWrapper(gymnasium.ObservationWrapper):
    """Decorrupts the observations of a gymnasium env.

    Args:
        env: the env (observations: dict with ``rgb_key`` or a bare HxWx3 uint8 frame).
        decorruptor: the decorruptor (or pass ``plugin_manager``, or neither: the default one).
        turn_unit: the benchmark's turn unit, for the default action mapping.
        action_to_atomic: env action -> AtomicAction or None; a mapping or a callable.
        strict: raise instead of passing the raw observation through when cleaning fails.
        rgb_key: the dict key of the frame.

    Attributes:
        adapter: the fail-open bookkeeping (``num_failures``, ``last_error``, ``num_frames``).
    """

    def __init__(
        self,
        env: gymnasium.Env,
        decorruptor: Decorruptor | None = None,
        *,
        turn_unit: int,
        action_to_atomic: Mapping[Any, AtomicAction | None]
        | Callable[[Any], AtomicAction | None]
        | None = None,
        strict: bool = False,
        rgb_key: str = "rgb",
        plugin_manager: pluggy.PluginManager | None = None,
    ):
        super().__init__(env)
        if action_to_atomic is not None and not (
            isinstance(action_to_atomic, Mapping) or callable(action_to_atomic)
        ):
            raise ConfigError(
                f"action_to_atomic must be a mapping or callable: {action_to_atomic!r}"
            )
        self.adapter = DecorruptingAdapter(
            decorruptor,
            plugin_manager=plugin_manager,
            strict=strict,
            turn_unit=turn_unit,
            rgb_key=rgb_key,
        )
        self.action_to_atomic = action_to_atomic
        self._next_action: AtomicAction | None = None

    @property
    def num_failures(self) -> int:
        return self.adapter.num_failures

    @property
    def last_error(self) -> BaseException | None:
        return self.adapter.last_error

    def to_atomic(self, action: Any) -> AtomicAction | None:
        """The atomic step an env action stands for (None: not one)."""
        mapping = self.action_to_atomic
        if mapping is None:
            return atomic_from_habitat(action, self.adapter.turn_unit)
        if isinstance(mapping, Mapping):
            key = action.item() if isinstance(action, np.ndarray | np.integer) else action
            return mapping.get(key)
        return mapping(action)

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        self.adapter._begin_episode(None)
        self._next_action = None
        return super().reset(**kwargs)

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        self._next_action = self.to_atomic(action)
        obs, reward, terminated, truncated, info = super().step(action)
        if terminated or truncated:
            self.adapter._finish_episode()
        return obs, reward, terminated, truncated, info

    def observation(self, observation: Any) -> Any:
        """The decorrupted observation (a new dict, or a new frame for a bare frame)."""
        bare = isinstance(observation, np.ndarray)
        obs = {self.adapter.rgb_key: observation} if bare else observation
        clean = self.adapter._clean(obs, self._next_action)
        return clean[self.adapter.rgb_key] if bare else clean
