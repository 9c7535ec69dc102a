"""A gymnasium 1.x vector-env wrapper that cleans every sub-env's frame in one batched call.

:class:`FlowDecVectorObservationWrapper` wraps a ``gymnasium.vector.VectorEnv`` (``SyncVectorEnv``,
``AsyncVectorEnv``, ``gymnasium.make_vec``) whose observations are a batch of frames
(N x H x W x 3 uint8) or a dict holding one under ``rgb_key``. Sub-env i is stream i of a
:class:`~flowdec.stream.MultiStreamCleaner`: with a
:class:`~flowdec.decorruptor.MultiStreamDecorruptor` (FlowDec, Dec-DPM) each ``reset`` / ``step``
makes ONE ``decorrupt_batch`` call for all sub-envs, each keeping its own episode state; given a
factory of decorruptors that cannot batch, each sub-env gets its own, row by row.

Episodes, per sub-env (``env.metadata["autoreset_mode"]``):

- ``NEXT_STEP`` (gymnasium's default): the step after sub-env i reported ``terminated`` or
  ``truncated`` resets it and ignores its action; that frame is a new episode's first (action
  None), and only stream i starts anew.
- ``DISABLED``: ``reset(options={"reset_mask": mask})`` restarts the masked sub-envs only; the
  others' rows are the frames they already had, and come back as they were cleaned before.
- ``SAME_STEP`` is refused (:class:`~flowdec.errors.ConfigError`): its step returns the new
  episode's first frame with the last one in ``infos``, which gymnasium's own
  ``VectorObservationWrapper`` refuses too.

``reset(seed=s)`` of every sub-env also reseeds the decorruptor (``s``, or the first of a list of
seeds), as :class:`~adapters.gym.FlowDecObservationWrapper` does; a masked reset restarts the
masked streams without reseeding (the noise seed is shared by all streams, so their draws replay).
Actions map to atomic steps as in :mod:`adapters.gym` (``action_to_atomic``). Fail-open per row:
a sub-env's frame whose cleaning fails comes back raw and is counted on its stream
(``cleaner.stream(i).num_failures``); ``strict=True`` raises.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper
from gymnasium.vector.utils import iterate

from adapters.gym import ActionToAtomic, check_action_to_atomic, to_atomic
from flowdec.actions import AtomicAction, check_turn_unit
from flowdec.decorruptor import Decorruptor
from flowdec.errors import ConfigError, FrameError
from flowdec.stream import ChannelOrder, MultiStreamCleaner


def _autoreset_mode(env: VectorEnv) -> AutoresetMode:
    mode = env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
    return AutoresetMode(mode) if isinstance(mode, str) else mode


class FlowDecVectorObservationWrapper(VectorWrapper):
    """Decorrupts the batched observations of a gymnasium vector env (see the module docstring).

    Args:
        env: the vector env (observations: N x H x W x 3 uint8, or a dict with ``rgb_key``).
        decorruptor: a :class:`~flowdec.decorruptor.MultiStreamDecorruptor` shared by all
            sub-envs, or a zero-argument factory (one decorruptor per sub-env unless its product
            batches).
        turn_unit: the benchmark's turn unit, for the default action mapping.
        action_to_atomic: a sub-env's action -> AtomicAction or None; a mapping or a callable.
        strict: raise instead of passing raw frames through when cleaning fails.
        rgb_key: the dict key of the frames.
        channel_order: "rgb" (gymnasium's convention) or "bgr".
        batch: False gives each sub-env its own decorruptor from the factory, row by row.

    Attributes:
        cleaner: the :class:`~flowdec.stream.MultiStreamCleaner` (``batched``, ``batch_calls``,
            per-stream counts by sub-env index).
    """

    def __init__(
        self,
        env: VectorEnv,
        decorruptor: Decorruptor | Callable[[], Decorruptor],
        *,
        turn_unit: int,
        action_to_atomic: ActionToAtomic = None,
        strict: bool = False,
        rgb_key: str = "rgb",
        channel_order: ChannelOrder = "rgb",
        batch: bool = True,
    ):
        super().__init__(env)
        mode = _autoreset_mode(env)
        if mode is AutoresetMode.SAME_STEP:
            raise ConfigError(
                "FlowDecVectorObservationWrapper needs autoreset_mode NEXT_STEP or DISABLED, "
                f"got {mode}: a same-step reset hides the new episode's first frame"
            )
        self.autoreset_mode = mode
        self.turn_unit = check_turn_unit(turn_unit)
        self.action_to_atomic = check_action_to_atomic(action_to_atomic)
        if not isinstance(rgb_key, str) or not rgb_key:
            raise ConfigError(f"rgb_key must be a non-empty string, got {rgb_key!r}")
        self.rgb_key = rgb_key
        self.cleaner = MultiStreamCleaner(
            decorruptor, batch=batch, strict=strict, channel_order=channel_order
        )
        self._restart = np.ones(self.num_envs, dtype=bool)  # next frame starts an episode
        self._last: np.ndarray | None = None  # the last cleaned frames, N x H x W x C

    @property
    def num_failures(self) -> int:
        return self.cleaner.num_failures

    @property
    def last_error(self) -> BaseException | None:
        return self.cleaner.last_error

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset the sub-envs (all, or ``options["reset_mask"]``'s) and clean their frames."""
        mask = None if options is None else options.get("reset_mask")
        observations, infos = self.env.reset(seed=seed, options=options)
        if mask is None or self._last is None:  # every sub-env: a new episode everywhere
            first = seed[0] if isinstance(seed, (list, tuple)) and seed else seed
            self.cleaner.reset(seed=first)
            self._restart[:] = False
            rows = np.ones(self.num_envs, dtype=bool)
        else:
            rows = np.asarray(mask, dtype=bool).reshape(self.num_envs)
            self._restart |= rows
        return self._cleaned(observations, [None] * self.num_envs, rows), infos

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        """Step every sub-env and clean all their frames in one call."""
        per_env = self._per_env(actions)
        observations, rewards, terminations, truncations, infos = self.env.step(actions)
        atomic = [None if self._restart[i] else self.to_atomic(a) for i, a in enumerate(per_env)]
        out = self._cleaned(observations, atomic, np.ones(self.num_envs, dtype=bool))
        if self.autoreset_mode is AutoresetMode.NEXT_STEP:
            self._restart = np.logical_or(terminations, truncations).astype(bool)
        return out, rewards, terminations, truncations, infos

    def to_atomic(self, action: Any) -> AtomicAction | None:
        """The atomic step one sub-env's action stands for (None: not one)."""
        return to_atomic(action, self.action_to_atomic, self.turn_unit)

    def _per_env(self, actions: Any) -> list[Any]:
        try:
            per_env = list(iterate(self.env.action_space, actions))
        except Exception:  # noqa: BLE001 -- a space gymnasium cannot iterate: rows then
            per_env = list(actions)
        if len(per_env) != self.num_envs:
            raise ConfigError(f"{self.num_envs} sub-envs but {len(per_env)} actions")
        return per_env

    def _cleaned(self, observations: Any, actions: list, rows: np.ndarray) -> Any:
        """``observations`` with the frames of ``rows`` cleaned (the others as last cleaned)."""
        is_dict = isinstance(observations, dict)
        if is_dict and self.rgb_key not in observations:
            keys = sorted(map(str, observations))
            raise FrameError(f"observations have no {self.rgb_key!r} key; keys: {keys}")
        frames = observations[self.rgb_key] if is_dict else observations
        if not isinstance(frames, np.ndarray) or frames.ndim != 4:
            shape = getattr(frames, "shape", type(frames).__name__)
            raise FrameError(f"frames must be an N x H x W x C numpy array, got {shape}")
        index = [int(i) for i in np.flatnonzero(rows)]
        starts = [i for i in index if self._restart[i]]
        self.cleaner.start_episode(starts)
        self._restart[index] = False
        actions = [None if i in starts else actions[i] for i in index]
        out = self._reuse(frames, rows)
        out[index] = self.cleaner.clean_frames(frames[index], actions, index)
        self._last = out
        return {**observations, self.rgb_key: out.copy()} if is_dict else out.copy()

    def _reuse(self, frames: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """A new array for the cleaned frames, the rows not in ``rows`` as last cleaned."""
        out = frames.copy()
        last = self._last
        if not rows.all() and last is not None and last.shape == frames.shape:
            out[~rows] = last[~rows]
        return out
