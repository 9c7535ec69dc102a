"""What every adapter shares: where the decorruptor lives, episode bookkeeping, fail-open.

Every adapter takes either a ``decorruptor`` (installed in a private plugin manager that holds
only the built-in dialects and that decorruptor) or a ``plugin_manager`` (its plugins are used),
or neither (the process's default plugin manager, see :func:`flowdec.install`, looked up at each
call). Passing both is a :class:`ConfigError`.

Fail-open (the default): if cleaning a frame raises, the agent gets the raw frame, and the adapter
counts the failure (``num_failures``) and keeps it (``last_error``); ``strict=True`` raises.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import pluggy

from flowdec.actions import AtomicAction, check_turn_unit
from flowdec.decorruptor import Decorruptor
from flowdec.errors import ConfigError
from flowdec.plugins import (
    action_executed,
    end_episode,
    get_plugin_manager,
    install,
    new_plugin_manager,
    start_episode,
    transform_observation,
)

logger = logging.getLogger("flowdec.adapters")

_HABITAT_NAMES = {"stop": 0, "move_forward": 1, "turn_left": 2, "turn_right": 3}


def atomic_from_habitat(action: Any, turn_unit: int) -> AtomicAction | None:
    """The atomic step a habitat-style action stands for, or None if it is not one.

    Accepts an :class:`AtomicAction`, a habitat id 0-3 (int or numpy integer or 1-element
    array/tensor), a habitat action name ("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT", any
    case), or a dict with an ``"action"`` key holding one of these.
    """
    if isinstance(action, AtomicAction):
        return action
    if isinstance(action, Mapping):
        return atomic_from_habitat(action.get("action"), turn_unit) if "action" in action else None
    if isinstance(action, str):
        habitat_id = _HABITAT_NAMES.get(action.strip().lower())
        return None if habitat_id is None else AtomicAction.from_habitat_id(habitat_id, turn_unit)
    if isinstance(action, np.ndarray) or type(action).__module__.startswith("torch"):
        try:
            action = action.item()  # a 1-element array or tensor
        except (ValueError, RuntimeError):
            return None
    if isinstance(action, bool) or not isinstance(action, (int, np.integer)):
        return None
    if int(action) not in (0, 1, 2, 3):
        return None
    return AtomicAction.from_habitat_id(int(action), turn_unit)


class DecorruptingAdapter:
    """Base of the adapters: cleans observations through the plugin hooks, fail-open.

    Attributes:
        strict: raise instead of passing the raw frame through.
        turn_unit: the benchmark's turn unit, used to map habitat turn ids to atomic actions.
        num_frames: frames handled; ``num_failures`` / ``last_error``: failed cleanings.
    """

    def __init__(
        self,
        decorruptor: Decorruptor | None = None,
        *,
        plugin_manager: pluggy.PluginManager | None = None,
        strict: bool = False,
        turn_unit: int = 15,
        rgb_key: str = "rgb",
    ):
        if decorruptor is not None and plugin_manager is not None:
            raise ConfigError("pass a decorruptor or a plugin_manager, not both")
        if decorruptor is not None:
            plugin_manager = new_plugin_manager(load_entrypoints=False)
            install(decorruptor, plugin_manager=plugin_manager)
        self._plugin_manager = plugin_manager
        self.decorruptor = decorruptor
        self.strict = bool(strict)
        self.turn_unit = check_turn_unit(turn_unit)
        self.rgb_key = rgb_key
        self.num_frames = 0
        self.num_failures = 0
        self.last_error: BaseException | None = None
        self.episode_id: Any = None
        self._episode_open = False

    @property
    def plugin_manager(self) -> pluggy.PluginManager:
        """The plugin manager this adapter calls (private, given, or the default one)."""
        return self._plugin_manager if self._plugin_manager is not None else get_plugin_manager()

    def _record_failure(self, err: BaseException) -> None:
        if self.strict:
            raise err
        self.num_failures += 1
        self.last_error = err
        logger.warning("%s: passing the raw frame through: %r", type(self).__name__, err)

    def _begin_episode(self, episode_id: Any = None) -> None:
        self._finish_episode()
        self.episode_id = episode_id
        self._episode_open = True
        try:
            start_episode(episode_id, plugin_manager=self.plugin_manager)
        except Exception as err:  # noqa: BLE001 -- fail-open by design
            self._record_failure(err)

    def _finish_episode(self) -> None:
        if not self._episode_open:
            return
        self._episode_open = False
        try:
            end_episode(self.episode_id, plugin_manager=self.plugin_manager)
        except Exception as err:  # noqa: BLE001 -- fail-open by design
            self._record_failure(err)

    def _clean(
        self,
        observation: Mapping[str, Any],
        action: AtomicAction | None,
        executed: Iterable[AtomicAction] | None = None,
    ) -> dict[str, Any]:
        """A cleaned copy of ``observation`` (the raw copy on failure, unless strict).

        Args:
            observation: the agent's observation dict (not changed).
            action: the single atomic step that led to this frame, or None.
            executed: the steps reported to ``flowdec_action_executed`` (default: ``action``).
        """
        self.num_frames += 1
        pm = self.plugin_manager
        steps = ([action] if action is not None else []) if executed is None else list(executed)
        try:
            for step in steps:
                action_executed(step, self.episode_id, plugin_manager=pm)
            return transform_observation(
                observation, action, rgb_key=self.rgb_key, plugin_manager=pm
            )
        except Exception as err:  # noqa: BLE001 -- fail-open by design
            self._record_failure(err)
            return dict(observation)

    def __getattr__(self, name: str) -> Any:
        """Other attributes come from the wrapped agent (e.g. ``adapter.rgb_list``)."""
        agent = self.__dict__.get("agent")
        if name.startswith("_") or agent is None:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        return getattr(agent, name)
