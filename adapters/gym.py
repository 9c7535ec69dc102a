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
when ``step`` reports ``terminated`` or ``truncated``, or at the next ``reset()``.

gymnasium 1.x: the wrapper records its constructor arguments
(:class:`gymnasium.utils.RecordConstructorArgs`), so ``env.spec`` can rebuild it and
``gymnasium.utils.env_checker.check_env`` passes; ``reset(seed=s)`` reseeds the decorruptors too
(:meth:`flowdec.stream.FrameCleaner.start_episode`), so a seeded reset is deterministic with
FlowDec's noise. Fail-open and copies: see :mod:`flowdec.stream`.

A gymnasium *vector* env (several sub-envs stepped together): :mod:`adapters.gym_vector` cleans
all sub-envs' frames in one batched call.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import gymnasium
import numpy as np
import pluggy

from adapters._common import atomic_from_habitat
from flowdec.actions import AtomicAction, check_turn_unit
from flowdec.decorruptor import Decorruptor
from flowdec.errors import ConfigError
from flowdec.stream import ChannelOrder, FrameCleaner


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


#: env action -> AtomicAction or None: a mapping or a callable (None: habitat ids under turn_unit)
ActionToAtomic = Mapping[Any, AtomicAction | None] | Callable[[Any], AtomicAction | None] | None


def check_action_to_atomic(action_to_atomic: Any) -> ActionToAtomic:
    """Return ``action_to_atomic`` if it is None, a mapping or a callable, else ConfigError."""
    if action_to_atomic is not None and not (
        isinstance(action_to_atomic, Mapping) or callable(action_to_atomic)
    ):
        raise ConfigError(f"action_to_atomic must be a mapping or callable: {action_to_atomic!r}")
    return action_to_atomic


def to_atomic(action: Any, action_to_atomic: ActionToAtomic, turn_unit: int) -> AtomicAction | None:
    """The atomic step an env action stands for under ``action_to_atomic`` (None: not one)."""
    if action_to_atomic is None:
        return atomic_from_habitat(action, turn_unit)
    if isinstance(action_to_atomic, Mapping):
        key = action.item() if isinstance(action, np.ndarray | np.integer) else action
        return action_to_atomic.get(key)
    return action_to_atomic(action)


class FlowDecObservationWrapper(
    gymnasium.ObservationWrapper, gymnasium.utils.RecordConstructorArgs
):
    """Decorrupts the observations of a gymnasium env.

    Args:
        env: the env (observations: dict with ``rgb_key`` or a bare HxWx3 uint8 frame).
        decorruptor: the decorruptor (or pass ``plugin_manager``, or neither: the default one).
        turn_unit: the benchmark's turn unit, for the default action mapping.
        action_to_atomic: env action -> AtomicAction or None; a mapping or a callable.
        strict: raise instead of passing the raw observation through when cleaning fails.
        rgb_key: the dict key of the frame.
        channel_order: "rgb" (gymnasium's convention) or "bgr".

    Attributes:
        cleaner: the :class:`~flowdec.stream.FrameCleaner` (``num_failures``, ``last_error``,
            ``num_frames``).
    """

    def __init__(
        self,
        env: gymnasium.Env,
        decorruptor: Decorruptor | None = None,
        *,
        turn_unit: int,
        action_to_atomic: ActionToAtomic = None,
        strict: bool = False,
        rgb_key: str = "rgb",
        channel_order: ChannelOrder = "rgb",
        plugin_manager: pluggy.PluginManager | None = None,
    ):
        # the decorruptor and plugin manager are shared, not deep-copied, when env.spec rebuilds
        gymnasium.utils.RecordConstructorArgs.__init__(
            self,
            _disable_deepcopy=True,
            decorruptor=decorruptor,
            turn_unit=turn_unit,
            action_to_atomic=action_to_atomic,
            strict=strict,
            rgb_key=rgb_key,
            channel_order=channel_order,
            plugin_manager=plugin_manager,
        )
        gymnasium.ObservationWrapper.__init__(self, env)
        check_action_to_atomic(action_to_atomic)
        self.turn_unit = check_turn_unit(turn_unit)
        self.cleaner = FrameCleaner(
            decorruptor,
            plugin_manager=plugin_manager,
            strict=strict,
            rgb_key=rgb_key,
            channel_order=channel_order,
        )
        self.action_to_atomic = action_to_atomic
        self._next_action: AtomicAction | None = None

    @property
    def num_failures(self) -> int:
        return self.cleaner.num_failures

    @property
    def last_error(self) -> BaseException | None:
        return self.cleaner.last_error

    def to_atomic(self, action: Any) -> AtomicAction | None:
        """The atomic step an env action stands for (None: not one)."""
        return to_atomic(action, self.action_to_atomic, self.turn_unit)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset the env and start an episode; ``seed`` also reseeds the decorruptors."""
        self.cleaner.start_episode(None, seed=seed)
        self._next_action = None
        return super().reset(seed=seed, options=options)

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        self._next_action = self.to_atomic(action)
        obs, reward, terminated, truncated, info = super().step(action)
        if terminated or truncated:
            self.cleaner.end_episode()
        return obs, reward, terminated, truncated, info

    def observation(self, observation: Any) -> Any:
        """The decorrupted observation (a new dict, or a new frame for a bare frame)."""
        if isinstance(observation, np.ndarray):
            return self.cleaner.clean_frame(observation, self._next_action)
        return self.cleaner.clean(observation, self._next_action)
