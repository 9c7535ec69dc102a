"""Uni-NaVid adapter: ``reset(task_type)``, ``act({"observations": img, "instruction": str})``.

Uni-NaVid answers with four words from forward/left/right/stop and stores every frame it is given,
so the frame in ``data["observations"]`` is cleaned before ``act``. The adapter reads each answer
with the ``uninavid`` dialect (:attr:`UniNaVidAdapter.last_plan`) to know which atomic steps the
loop executes before the next call:

- ``steps_per_call=1`` (default): the loop executes the first step of each answer, then calls
  ``act`` again (receding horizon): the next frame gets that step as its action.
- ``steps_per_call=k`` (or None: all steps of the answer): the first k steps are executed unseen.
  With exactly one step the frame gets it; with several, each goes to the
  ``flowdec_action_executed`` hook and the frame gets ``action=None`` mid-episode (no single
  atomic step links the two frames) and ``num_multi_step_gaps`` counts it.
- ``act(data, executed=[...])`` states what the loop really executed since the previous call and
  overrides the rule above.
- An answer without a forward/left/right/stop word: the next frame gets ``action=None``
  mid-episode, ``num_parse_failures`` / ``last_parse_error`` record it, and the answer goes to the
  caller unchanged; ``strict=True`` raises the :class:`flowdec.ActionParseError` instead.
- Episodes: ``reset(task_type)`` ends the running episode; the next ``act`` starts one.
- ``bgr=True``: frames are BGR (Uni-NaVid's offline code reads them with OpenCV); they are
  turned to RGB for the decorruptor and back.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import pluggy

from adapters._common import DecorruptingAdapter
from flowdec.actions import AtomicAction
from flowdec.decorruptor import Decorruptor
from flowdec.errors import ActionParseError, ConfigError
from flowdec.parser import ParsedAction, parse_action

_INFER = object()


def answer_text(result: Any) -> str:
    """The words of a Uni-NaVid ``act`` result: its ``"actions"``, ``"raw_output"``, or text."""
    if isinstance(result, Mapping):
        if isinstance(result.get("actions"), Sequence) and not isinstance(result["actions"], str):
            return " ".join(str(word) for word in result["actions"])
        for key in ("actions", "raw_output", "text"):
            if isinstance(result.get(key), str):
                return result[key]
        return ""
    if isinstance(result, str):
        return result
    if isinstance(result, Sequence):
        return " ".join(str(word) for word in result)
    return ""


class UniNaVidAdapter(DecorruptingAdapter):
    """Wraps a Uni-NaVid style agent so that it sees and stores decorrupted frames.

    Args:
        agent: an object with ``reset(task_type)`` and ``act(data)``.
        decorruptor: the decorruptor (or pass ``plugin_manager``, or neither: the default one).
        turn_unit: the benchmark's turn unit in degrees (Uni-NaVid's own config: 30).
        steps_per_call: steps of each answer the loop executes before the next call (None: all).
        strict: raise on cleaning failures and unparsable answers.
        bgr: frames are BGR, not RGB.

    Attributes:
        agent: the wrapped agent; ``last_plan``: the last answer as a :class:`ParsedAction`
            (None if unparsable); ``num_parse_failures``, ``last_parse_error``,
            ``num_multi_step_gaps``; ``executed``: the steps executed this episode, in order.
    """

    def __init__(
        self,
        agent: Any,
        decorruptor: Decorruptor | None = None,
        *,
        turn_unit: int,
        steps_per_call: int | None = 1,
        strict: bool = False,
        bgr: bool = False,
        plugin_manager: pluggy.PluginManager | None = None,
    ):
        for method in ("reset", "act"):
            if not callable(getattr(agent, method, None)):
                raise TypeError(f"{type(agent).__name__} has no {method}() method")
        if steps_per_call is not None and (
            isinstance(steps_per_call, bool) or not isinstance(steps_per_call, int)
        ):
            raise ConfigError(f"steps_per_call must be None or an int >= 1, got {steps_per_call!r}")
        if steps_per_call is not None and steps_per_call < 1:
            raise ConfigError(f"steps_per_call must be None or an int >= 1, got {steps_per_call!r}")
        super().__init__(
            decorruptor,
            plugin_manager=plugin_manager,
            strict=strict,
            turn_unit=turn_unit,
            rgb_key="rgb",
        )
        self.agent = agent
        self.steps_per_call = steps_per_call
        self.bgr = bool(bgr)
        self.last_plan: ParsedAction | None = None
        self.num_parse_failures = 0
        self.last_parse_error: ActionParseError | None = None
        self.num_multi_step_gaps = 0
        self.executed: list[AtomicAction] = []
        self._start_pending = True
        self._pending_steps: list[AtomicAction] | None = []

    def reset(self, *args: Any, **kwargs: Any) -> Any:
        """End the running episode and reset the agent (``reset(task_type)``)."""
        self._finish_episode()
        self._start_pending = True
        return self.agent.reset(*args, **kwargs)

    def _frame_action(self, steps: list[AtomicAction] | None) -> AtomicAction | None:
        if steps is None or not steps:
            return None
        if len(steps) == 1:
            return steps[0]
        self.num_multi_step_gaps += 1
        return None

    def act(self, data: Mapping[str, Any], executed: Iterable[AtomicAction] | Any = _INFER) -> Any:
        """Clean ``data["observations"]`` (in a copy of ``data``), then call ``agent.act``.

        Args:
            data: ``{"observations": HxWx3 uint8 frame, "instruction": str}``.
            executed: the atomic steps executed since the previous call (default: inferred from
                the previous answer and ``steps_per_call``).
        """
        if not isinstance(data, Mapping) or "observations" not in data:
            raise TypeError("Uni-NaVid act() takes a dict with 'observations' and 'instruction'")
        if self._start_pending or not self._episode_open:
            self._start_pending = False
            self.executed = []
            self.last_plan = None
            self._begin_episode(None)
            steps: list[AtomicAction] | None = []
        elif executed is _INFER:
            steps = self._pending_steps
        else:
            steps = list(executed)
            if not all(isinstance(s, AtomicAction) for s in steps):
                raise TypeError(f"executed must hold AtomicActions, got {steps!r}")
        if steps:
            self.executed.extend(steps)
        action = self._frame_action(steps)
        frame = data["observations"]
        flip = self.bgr and isinstance(frame, np.ndarray) and frame.ndim == 3
        obs = {"rgb": np.ascontiguousarray(frame[..., ::-1]) if flip else frame}
        clean = self._clean(obs, action, executed=steps or [])["rgb"]
        if flip:
            clean = np.ascontiguousarray(clean[..., ::-1])
        result = self.agent.act({**data, "observations": clean})
        self._read_answer(result)
        return result

    def _read_answer(self, result: Any) -> None:
        text = answer_text(result)
        try:
            plan = parse_action(
                text, "uninavid", self.turn_unit, plugin_manager=self._plugin_manager
            )
        except ActionParseError as err:
            self.num_parse_failures += 1
            self.last_parse_error = err
            self.last_plan = None
            self._pending_steps = None
            if self.strict:
                raise
            return
        self.last_plan = plan
        n = len(plan.atomic) if self.steps_per_call is None else self.steps_per_call
        self._pending_steps = list(plan.atomic[:n])
