"""One camera stream through the installed decorruptors: the object every adapter shares.

A :class:`FrameCleaner` is what an adapter (NaVid, Uni-NaVid, habitat-lab, a gymnasium wrapper, a
habitat-baselines observation transformer) holds to clean the frames of one agent::

    cleaner = FrameCleaner(decorruptor)                      # or plugin_manager=..., or neither
    cleaner.start_episode("ep-1", seed=0)                    # the decorruptors forget the past
    obs = cleaner.clean(obs, action=None)                    # first frame of the episode
    obs = cleaner.clean(obs, AtomicAction.FORWARD_25)        # the step that led to this frame
    cleaner.end_episode()

Rules, the same for every adapter:

- **Copies.** ``clean`` returns a new dict; the caller's dict and frame are never changed. The
  plugins get a copy of the frame, so even a plugin that writes into its input cannot touch it.
- **Fail-open** (the default): if cleaning raises, the caller's own, untouched frame comes back
  in the new dict, ``num_failures`` counts it and ``last_error`` keeps it; ``strict=True``
  raises instead.
- **Frames**: HxWx3 uint8 RGB; HxWx4 RGBA (habitat-sim's raw camera) is cleaned on its RGB
  channels and comes back RGBA with the caller's alpha; ``channel_order="bgr"`` frames (read
  with OpenCV) are turned to RGB for the decorruptors and back.
- **Seeds**: ``start_episode(seed=s)`` also reseeds every installed decorruptor whose
  ``reset`` takes a ``seed`` (FlowDec's noise generator), so a seeded episode is reproducible.

Where the decorruptors live: a ``decorruptor`` is installed in a private plugin manager that holds
only the built-in dialects and that decorruptor; a ``plugin_manager`` is used as given; with
neither, the process's default plugin manager (:func:`flowdec.install`) is looked up at each call.

Several streams at once (a habitat batch's rows, a gymnasium vector env's sub-envs): a
:class:`MultiStreamCleaner` cleans one frame of each stream per call, with the same rules per row.
Given a :class:`~flowdec.decorruptor.MultiStreamDecorruptor` (FlowDec, Dec-DPM) it makes ONE
``decorrupt_batch`` call for all rows, the decorruptor keeping each stream's state by its id; if
that call fails it retries the rows one by one, so one bad row does not cost the others. Given a
factory of decorruptors that cannot batch, each stream gets its own instance and
:class:`FrameCleaner`, row by row.
"""

from __future__ import annotations

import inspect
import logging
from collections.abc import Callable, Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import pluggy

from flowdec.actions import AtomicAction
from flowdec.decorruptor import Decorruptor, MultiStreamDecorruptor
from flowdec.errors import ConfigError, FrameError
from flowdec.plugins import (
    action_executed,
    end_episode,
    get_plugin_manager,
    install,
    new_plugin_manager,
    start_episode,
    transform_observation,
)

logger = logging.getLogger("flowdec.stream")

ChannelOrder = Literal["rgb", "bgr"]
CHANNEL_ORDERS: tuple[str, ...] = ("rgb", "bgr")


def _takes_seed(reset: Any) -> bool:
    try:
        params = inspect.signature(reset).parameters
    except (TypeError, ValueError):
        return False
    return "seed" in params or any(p.kind is p.VAR_KEYWORD for p in params.values())


class FrameCleaner:
    """Cleans the frames of one camera stream, episode by episode, fail-open.

    Args:
        decorruptor: the decorruptor (or pass ``plugin_manager``, or neither: the default one).
        plugin_manager: a plugin manager whose plugins clean the frames.
        strict: raise when cleaning fails instead of passing the caller's frame through.
        rgb_key: the observation key of the camera frame.
        channel_order: "rgb" (habitat, gymnasium, MiniWorld) or "bgr" (frames read by OpenCV).

    Attributes:
        num_frames: frames handled; ``num_failures`` / ``last_error``: failed cleanings.
        episode_id: the running episode's id; ``episode_open``: whether one is running.
    """

    def __init__(
        self,
        decorruptor: Decorruptor | None = None,
        *,
        plugin_manager: pluggy.PluginManager | None = None,
        strict: bool = False,
        rgb_key: str = "rgb",
        channel_order: ChannelOrder = "rgb",
    ):
        if decorruptor is not None and plugin_manager is not None:
            raise ConfigError("pass a decorruptor or a plugin_manager, not both")
        if channel_order not in CHANNEL_ORDERS:
            raise ConfigError(f"channel_order must be 'rgb' or 'bgr', got {channel_order!r}")
        if not isinstance(rgb_key, str) or not rgb_key:
            raise ConfigError(f"rgb_key must be a non-empty string, got {rgb_key!r}")
        if decorruptor is not None:
            plugin_manager = new_plugin_manager(load_entrypoints=False)
            install(decorruptor, plugin_manager=plugin_manager)
        self._plugin_manager = plugin_manager
        self.decorruptor = decorruptor
        self.strict = bool(strict)
        self.rgb_key = rgb_key
        self.channel_order: ChannelOrder = channel_order
        self.num_frames = 0
        self.num_failures = 0
        self.last_error: BaseException | None = None
        self.episode_id: Any = None
        self.episode_open = False

    @property
    def plugin_manager(self) -> pluggy.PluginManager:
        """The plugin manager this cleaner calls (private, given, or the default one)."""
        return self._plugin_manager if self._plugin_manager is not None else get_plugin_manager()

    # --- episodes --------------------------------------------------------------------------

    def start_episode(self, episode_id: Any = None, *, seed: int | None = None) -> None:
        """End the running episode (if any) and start a new one.

        Args:
            episode_id: passed to the episode hooks.
            seed: also reseed every installed decorruptor whose ``reset`` takes a seed.
        """
        self.end_episode()
        self.episode_id = episode_id
        self.episode_open = True
        pm = self.plugin_manager
        try:
            start_episode(episode_id, plugin_manager=pm)
            if seed is not None:
                for decorruptor in self._decorruptors(pm):
                    if _takes_seed(decorruptor.reset):
                        decorruptor.reset(seed=int(seed))
        except Exception as err:  # noqa: BLE001 -- fail-open by design
            self._failed(err)

    def end_episode(self) -> None:
        """Tell the plugins the running episode is over (nothing if none is running)."""
        if not self.episode_open:
            return
        self.episode_open = False
        try:
            end_episode(self.episode_id, plugin_manager=self.plugin_manager)
        except Exception as err:  # noqa: BLE001 -- fail-open by design
            self._failed(err)

    @staticmethod
    def _decorruptors(pm: pluggy.PluginManager) -> list[Decorruptor]:
        found = []
        for plugin in pm.get_plugins():
            decorruptor = getattr(plugin, "decorruptor", None)
            if isinstance(decorruptor, Decorruptor):
                found.append(decorruptor)
        return found

    # --- frames ----------------------------------------------------------------------------

    def clean(
        self,
        observation: Mapping[str, Any],
        action: AtomicAction | None,
        *,
        executed: Iterable[AtomicAction] | None = None,
    ) -> dict[str, Any]:
        """A new observation dict with ``observation[rgb_key]`` cleaned.

        Args:
            observation: the agent's observation (not changed; other keys are shared).
            action: the single atomic step that led to this frame, or None (first frame of an
                episode, or no single step links it to the previous one).
            executed: the steps reported to ``flowdec_action_executed`` (default: ``action``).

        Returns:
            A new dict; on a failure (fail-open) it holds the caller's own frame.
        """
        if not isinstance(observation, Mapping):
            raise FrameError(f"observation must be a mapping, got {type(observation).__name__}")
        out = dict(observation)
        if self.rgb_key not in observation:
            self.num_frames += 1
            keys = sorted(map(str, observation))
            self._failed(FrameError(f"observation has no {self.rgb_key!r} key; keys: {keys}"))
            return out
        out[self.rgb_key] = self._clean(observation[self.rgb_key], action, executed, observation)
        return out

    def clean_frame(
        self,
        frame: Any,
        action: AtomicAction | None,
        *,
        executed: Iterable[AtomicAction] | None = None,
    ) -> Any:
        """The cleaned frame (same shape, dtype and channel order); the caller's frame itself
        on a failure (fail-open). See :meth:`clean` for the arguments."""
        return self._clean(frame, action, executed, None)

    def _clean(
        self,
        frame: Any,
        action: AtomicAction | None,
        executed: Iterable[AtomicAction] | None,
        observation: Mapping[str, Any] | None,
    ) -> Any:
        self.num_frames += 1
        pm = self.plugin_manager
        steps = ([action] if action is not None else []) if executed is None else list(executed)
        try:
            rgb, alpha = self._to_rgb(frame)
            for step in steps:
                action_executed(step, self.episode_id, plugin_manager=pm)
            inner = {**(observation or {}), self.rgb_key: rgb}
            out = transform_observation(inner, action, rgb_key=self.rgb_key, plugin_manager=pm)
            return self._from_rgb(out[self.rgb_key], alpha)
        except Exception as err:  # noqa: BLE001 -- fail-open by design
            self._failed(err)
            return frame

    def _to_rgb(self, frame: Any) -> tuple[np.ndarray, np.ndarray | None]:
        """A private RGB copy of ``frame`` for the plugins, and its alpha channel (or None)."""
        if not isinstance(frame, np.ndarray):
            raise FrameError(f"frame must be a numpy array, got {type(frame).__name__}")
        if frame.ndim == 3 and frame.shape[2] == 4:
            rgb, alpha = frame[..., :3], frame[..., 3:]
        else:
            rgb, alpha = frame, None
        if self.channel_order == "bgr" and rgb.ndim == 3:
            rgb = rgb[..., ::-1]
        return np.array(rgb, copy=True, order="C"), alpha

    def _from_rgb(self, clean: np.ndarray, alpha: np.ndarray | None) -> np.ndarray:
        if self.channel_order == "bgr":
            clean = clean[..., ::-1]
        if alpha is not None:
            return np.ascontiguousarray(np.concatenate([clean, alpha], axis=-1))
        return np.ascontiguousarray(clean)

    def _failed(self, err: BaseException) -> None:
        if self.strict:
            raise err
        self.num_failures += 1
        self.last_error = err
        logger.warning("FrameCleaner: passing the caller's frame through: %r", err)

    def __repr__(self) -> str:
        return (
            f"FrameCleaner(rgb_key={self.rgb_key!r}, channel_order={self.channel_order!r}, "
            f"strict={self.strict}, frames={self.num_frames}, failures={self.num_failures})"
        )


@dataclass(eq=False)
class StreamCounts:
    """What a :class:`MultiStreamCleaner` did on one stream with a shared batching decorruptor
    (the per-stream :class:`FrameCleaner` holds the same attributes otherwise)."""

    stream_id: Hashable
    decorruptor: MultiStreamDecorruptor
    num_frames: int = 0
    num_failures: int = 0
    last_error: BaseException | None = None


class MultiStreamCleaner:
    """Cleans one frame of each of several camera streams per call, fail-open per row.

    Args:
        decorruptor: a :class:`~flowdec.decorruptor.MultiStreamDecorruptor` shared by every
            stream (one batched call per :meth:`clean_frames`); or a zero-argument factory of
            decorruptors: its first product is shared the same way if it can batch, else each
            stream gets a new one (row by row); or one plain :class:`~flowdec.Decorruptor`, for
            one stream only.
        batch: False makes a factory's decorruptors per stream even when they could batch.
        strict: raise when cleaning fails instead of passing the caller's rows through.
        channel_order: "rgb" or "bgr", as for :class:`FrameCleaner`; RGBA rows keep their alpha.

    Attributes:
        batched: whether one call cleans every row (a shared batching decorruptor).
        batch_calls: batched ``decorrupt_batch`` calls made (failed ones included);
        row_fallbacks: batches that failed and were retried row by row;
        last_batch_error: the last batched call's error (None if it never failed).
    """

    def __init__(
        self,
        decorruptor: Decorruptor | Callable[[], Decorruptor],
        *,
        batch: bool = True,
        strict: bool = False,
        channel_order: ChannelOrder = "rgb",
    ):
        if not isinstance(decorruptor, Decorruptor) and not callable(decorruptor):
            raise TypeError(f"expected a Decorruptor or a factory, got {decorruptor!r}")
        FrameCleaner(strict=strict, channel_order=channel_order)  # checks the settings
        self.strict = bool(strict)
        self.channel_order: ChannelOrder = channel_order
        self._factory: Callable[[], Decorruptor] | None = None
        self._single: Decorruptor | None = None
        self.shared: MultiStreamDecorruptor | None = None
        if isinstance(decorruptor, MultiStreamDecorruptor) and batch:
            self.shared = decorruptor
        elif isinstance(decorruptor, Decorruptor):
            self._single = decorruptor
        else:
            first = _made(decorruptor)
            if isinstance(first, MultiStreamDecorruptor) and batch:
                self.shared = first
            else:
                self._factory, self._single = decorruptor, first
        self._streams: dict[Hashable, StreamCounts | FrameCleaner] = {}
        self.batch_calls = 0
        self.row_fallbacks = 0
        self.last_batch_error: BaseException | None = None
        self._last_error: BaseException | None = None
        self._seed: int | None = None  # the last reset's seed, for streams made after it

    @property
    def batched(self) -> bool:
        return self.shared is not None

    @property
    def num_frames(self) -> int:
        return sum(s.num_frames for s in self._streams.values())

    @property
    def num_failures(self) -> int:
        return sum(s.num_failures for s in self._streams.values())

    def stream(self, stream_id: Hashable) -> StreamCounts | FrameCleaner:
        """A stream's counts (``num_frames``, ``num_failures``, ``last_error``,
        ``decorruptor``), made on first use: a :class:`StreamCounts` when batched, else the
        stream's own :class:`FrameCleaner`."""
        found = self._streams.get(stream_id)
        if found is not None:
            return found
        if self.shared is not None:
            made: StreamCounts | FrameCleaner = StreamCounts(stream_id, self.shared)
        else:
            if self._single is not None:
                decorruptor, self._single = self._single, None
            elif self._factory is not None:
                decorruptor = _made(self._factory)
            else:
                raise ConfigError(
                    "one plain Decorruptor cleans one stream only; pass a factory (one "
                    "decorruptor per stream) or a MultiStreamDecorruptor"
                )
            made = FrameCleaner(decorruptor, strict=self.strict, channel_order=self.channel_order)
        self._streams[stream_id] = made
        return made

    @property
    def stream_ids(self) -> list[Hashable]:
        return list(self._streams)

    # --- episodes --------------------------------------------------------------------------

    def start_episode(self, stream_ids: Iterable[Hashable]) -> None:
        """The given streams start a new episode (their next frame is a first frame)."""
        ids = list(stream_ids)
        if not ids:
            return
        if self.shared is not None:
            for s in ids:
                self.stream(s)
            self._guard(lambda: self.shared.reset_streams(ids), ids)
            return
        for s in ids:
            self.stream(s).start_episode(None, seed=self._seed)

    def reset(self, seed: int | None = None) -> None:
        """Every stream starts a new episode; ``seed`` also reseeds the decorruptors (as
        :meth:`FrameCleaner.start_episode` does)."""
        self._seed = seed
        if self.shared is not None:
            shared = self.shared
            if seed is not None and _takes_seed(shared.reset):
                self._guard(lambda: shared.reset(seed=int(seed)), list(self._streams))
            else:
                self._guard(shared.reset, list(self._streams))
            return
        for cleaner in self._streams.values():
            cleaner.start_episode(None, seed=seed)

    def end_stream(self, stream_id: Hashable) -> None:
        """Forget a stream for good (its decorruptor state, and its counts)."""
        found = self._streams.pop(stream_id, None)
        if self.shared is not None:
            self._guard(lambda: self.shared.end_stream(stream_id), [])
        elif isinstance(found, FrameCleaner):
            found.end_episode()

    def _guard(self, call: Callable[[], Any], ids: Sequence[Hashable]) -> None:
        try:
            call()
        except Exception as err:  # noqa: BLE001 -- fail-open by design
            if self.strict:
                raise
            for s in ids:
                self._failed(self._streams[s], err)

    # --- frames ----------------------------------------------------------------------------

    def clean_frames(
        self,
        frames: np.ndarray,
        actions: Sequence[AtomicAction | None],
        stream_ids: Sequence[Hashable],
    ) -> np.ndarray:
        """Clean row i of ``frames`` (N x H x W x 3 or 4 uint8) as the next frame of stream
        ``stream_ids[i]``, reached by ``actions[i]`` (None: a first frame, or no single step).

        Returns:
            A new array of the input's shape and dtype; a row whose cleaning failed is a copy of
            the caller's row (fail-open; counted on its stream). ``frames`` is not changed.

        Raises:
            FrameError: ``frames`` is not an N x H x W x C numpy array.
            ConfigError: actions or stream ids do not match the rows, or an id repeats.
        """
        if not isinstance(frames, np.ndarray) or frames.ndim != 4:
            shape = getattr(frames, "shape", type(frames).__name__)
            raise FrameError(f"frames must be an N x H x W x C numpy array, got {shape}")
        actions, ids = list(actions), list(stream_ids)
        n = frames.shape[0]
        try:
            distinct = len(set(ids))
        except TypeError:
            raise ConfigError(f"stream ids must be hashable, got {ids}") from None
        if len(actions) != n or len(ids) != n or distinct != n:
            raise ConfigError(
                f"need one action and one distinct stream id per row: {n} rows, "
                f"{len(actions)} actions, stream ids {ids}"
            )
        if self.shared is None:
            out = np.empty_like(frames)
            for i, s in enumerate(ids):
                cleaner = self.stream(s)
                if not cleaner.episode_open:
                    cleaner.start_episode(None, seed=self._seed)
                failures = cleaner.num_failures
                out[i] = cleaner.clean_frame(frames[i], actions[i])
                if cleaner.num_failures != failures:
                    self._last_error = cleaner.last_error
            return out
        records = [self.stream(s) for s in ids]
        for r in records:
            r.num_frames += 1
        out = frames.copy()  # the caller's rows (and alpha) until a cleaned row replaces them
        rgb = frames[..., :3] if frames.shape[-1] == 4 else frames
        if self.channel_order == "bgr":
            rgb = rgb[..., ::-1]
        rgb = np.ascontiguousarray(rgb)
        self.batch_calls += 1
        try:
            self._put(out, slice(None), self.shared.decorrupt_batch(rgb, actions, ids))
            return out
        except Exception as err:  # noqa: BLE001 -- fail-open by design
            if self.strict:
                raise
            self.last_batch_error = err
            if n == 1:  # nothing to retry: the row itself failed
                self._failed_row(records[0], err)
                return out
            self.row_fallbacks += 1
            logger.warning("MultiStreamCleaner: batch failed (%r), retrying row by row", err)
        for i, s in enumerate(ids):
            try:
                clean = self.shared.decorrupt_batch(rgb[i : i + 1], [actions[i]], [s])
                self._put(out, slice(i, i + 1), clean)
            except Exception as err:  # noqa: BLE001 -- fail-open by design
                self._failed_row(records[i], err)
        return out

    def _failed_row(self, record: StreamCounts, err: BaseException) -> None:
        """Count a row's failure; its temporal link is broken, so its stream starts anew."""
        self._failed(record, err)
        self._guard(lambda: self.shared.reset_streams([record.stream_id]), [])

    def _put(self, out: np.ndarray, rows: slice, clean: np.ndarray) -> None:
        """Write cleaned RGB rows into ``out[rows]`` in the caller's layout (alpha kept)."""
        if self.channel_order == "bgr":
            clean = clean[..., ::-1]
        out[rows, ..., :3] = clean

    def _failed(self, record: StreamCounts | FrameCleaner, err: BaseException) -> None:
        record.num_failures += 1
        record.last_error = self._last_error = err
        logger.warning(
            "MultiStreamCleaner: passing stream %r's frame through: %r",
            getattr(record, "stream_id", None),
            err,
        )

    @property
    def last_error(self) -> BaseException | None:
        """The error of the last failed row (None if none failed)."""
        if self._last_error is not None:
            return self._last_error
        errors = [s.last_error for s in self._streams.values() if s.last_error is not None]
        return errors[-1] if errors else None

    def __repr__(self) -> str:
        mode = "batched" if self.batched else "per-stream"
        return (
            f"MultiStreamCleaner({mode}, streams={len(self._streams)}, "
            f"frames={self.num_frames}, failures={self.num_failures})"
        )


def _made(factory: Callable[[], Decorruptor]) -> Decorruptor:
    decorruptor = factory()
    if not isinstance(decorruptor, Decorruptor):
        raise TypeError(f"the factory returned {decorruptor!r}, not a Decorruptor")
    return decorruptor
