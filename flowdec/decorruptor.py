"""The backbone-agnostic decorruptor interface and frame checking.

A decorruptor sits in an agent's observation path: at each step it takes the (possibly corrupted)
camera frame and the atomic action that led to it, and returns a cleaned frame of the same shape.
The caller's frame is never changed: :meth:`Decorruptor.decorrupt` hands ``_decorrupt`` a
read-only view of it (a subclass that writes into its input fails with a
:class:`~flowdec.errors.DecorruptorError` instead of changing the agent's observation), and an
output that shares memory with the input is copied. Every failure of ``decorrupt`` is a
:class:`~flowdec.FlowDecError`.

Several camera streams at once (a vector env's sub-envs, a habitat batch's rows, several robots):
a :class:`MultiStreamDecorruptor` cleans one frame of each of B streams in one call,
:meth:`~MultiStreamDecorruptor.decorrupt_batch`, with the same checks and read-only guarantee,
keeping one episode state per stream id. A plain :class:`Decorruptor` has one state only: a caller
with several streams gives each its own instance (:class:`flowdec.stream.MultiStreamCleaner` does
either, whichever the decorruptor supports).
"""

from __future__ import annotations

import abc
from collections import OrderedDict
from collections.abc import Callable, Hashable, Sequence

import numpy as np

from flowdec.actions import AtomicAction
from flowdec.errors import ActionError, ConfigError, DecorruptorError, FlowDecError, FrameError
from flowdec.registry import Registry

#: Largest seed a decorruptor takes (what torch.Generator.manual_seed takes everywhere).
MAX_SEED = 2**63 - 1


def independent_seeds(base_seed: int, indices: Sequence[int]) -> list[int]:
    """One stream seed per index (for ``reset_streams(ids, seeds)``), derived from ``base_seed``:
    streams run as independent episodes (benchmark pairs, calibration pairs) each get a draw of
    their own, and another ``base_seed`` gives other draws."""
    return [(int(base_seed) * 1_000_003 + int(i)) & MAX_SEED for i in indices]


#: Most pixels (H x W) a learned decorruptor (FlowDec, Dec-DPM) takes in one frame: 1024 x 1024.
#: Their cost grows with the pixel count (a 512 x 512 frame already takes seconds on a CPU), so
#: bigger frames are a :class:`FrameError` (resize them first), not a call that runs for minutes.
MAX_FRAME_PIXELS = 1024 * 1024


def check_frame(frame: object, name: str = "frame") -> np.ndarray:
    """Return ``frame`` if it is an HxWx3 uint8 RGB numpy array, else raise :class:`FrameError`."""
    if not isinstance(frame, np.ndarray):
        raise FrameError(f"{name} must be a numpy array, got {type(frame).__name__}")
    if frame.dtype != np.uint8:
        raise FrameError(f"{name} must have dtype uint8, got {frame.dtype}")
    if frame.ndim != 3:
        raise FrameError(f"{name} must be HxWx3, got shape {frame.shape}")
    if frame.shape[2] != 3:
        raise FrameError(f"{name} must have 3 RGB channels, got shape {frame.shape}")
    if frame.shape[0] == 0 or frame.shape[1] == 0:
        raise FrameError(f"{name} is empty: shape {frame.shape}")
    return frame


def check_frame_size(height: int, width: int, max_pixels: int = MAX_FRAME_PIXELS) -> None:
    """Raise :class:`FrameError` if an ``height`` x ``width`` frame has more than ``max_pixels``."""
    if height * width > max_pixels:
        raise FrameError(
            f"frame size {height}x{width} is more than {max_pixels} pixels (1024x1024), the most "
            "a learned decorruptor takes; resize the frames first"
        )


def check_action(action: object) -> AtomicAction | None:
    """Return ``action`` if it is an :class:`AtomicAction` or None, else raise
    :class:`~flowdec.errors.ActionError` (a ``TypeError``)."""
    if action is not None and not isinstance(action, AtomicAction):
        raise ActionError(f"action must be an AtomicAction or None, got {action!r}")
    return action


def _guarded(
    owner: object, frames: np.ndarray, where: str, call: Callable[[np.ndarray], object]
) -> np.ndarray:
    """``call`` on a read-only view of checked ``frames``; its output checked to have their shape
    and dtype uint8, and copied if it shares their memory. A failure that is not a
    :class:`~flowdec.FlowDecError` becomes a :class:`DecorruptorError` (``where`` says on what)."""
    name = type(owner).__name__
    view = frames.view()
    view.flags.writeable = False
    try:
        out = call(view)
    except FlowDecError:
        raise
    except Exception as err:
        raise DecorruptorError(f"{name} failed{where}: {type(err).__name__}: {err}") from err
    if not isinstance(out, np.ndarray) or out.shape != frames.shape or out.dtype != np.uint8:
        raise FrameError(
            f"{name} returned {getattr(out, 'shape', type(out))} "
            f"{getattr(out, 'dtype', '')}, expected {frames.shape} uint8"
        )
    if np.may_share_memory(out, frames) or not out.flags.writeable:
        out = out.copy()
    return out


class Decorruptor(abc.ABC):
    """Cleans each camera frame before the agent sees it.

    Subclasses implement :meth:`_decorrupt` (and :meth:`reset` if they keep episode state);
    :meth:`decorrupt` checks the input and output. ``_decorrupt`` gets a read-only view of the
    caller's frame: copy it before changing anything.
    """

    #: Registered name, used by the harness and the CLI.
    name: str = "decorruptor"

    def reset(self) -> None:  # noqa: B027 -- stateless decorruptors need not override it
        """Start a new episode: forget any temporal state."""

    def decorrupt(self, frame: np.ndarray, action: AtomicAction | None = None) -> np.ndarray:
        """Clean one frame.

        Args:
            frame: HxWx3 uint8 RGB camera frame (possibly corrupted).
            action: the atomic action executed between the previous frame and this one;
                None on the first frame of an episode.

        Returns:
            HxWx3 uint8 RGB frame of the same shape, never sharing memory with ``frame``.

        Raises:
            FrameError: ``frame`` is not HxWx3 uint8, or the subclass returned a bad frame.
            ActionError: ``action`` is neither an AtomicAction nor None.
            DecorruptorError: the subclass failed with anything but a FlowDecError (e.g. it
                wrote into its read-only input); the original error is the ``__cause__``.
        """
        check_frame(frame)
        check_action(action)
        return _guarded(self, frame, "", lambda view: self._decorrupt(view, action))

    @abc.abstractmethod
    def _decorrupt(self, frame: np.ndarray, action: AtomicAction | None) -> np.ndarray:
        """Clean a checked frame; see :meth:`decorrupt`."""


#: The stream id :meth:`MultiStreamDecorruptor.decorrupt` uses for its one frame.
SINGLE_STREAM = "__single__"


def check_batch(
    frames: object,
    actions: Sequence[AtomicAction | None] | None = None,
    stream_ids: Sequence[Hashable] | None = None,
) -> tuple[np.ndarray, list[AtomicAction | None], list[Hashable]]:
    """Check one multi-stream batch and fill in the defaults.

    Args:
        frames: (B, H, W, 3) uint8, or a list of B HxWx3 uint8 frames of one size.
        actions: B actions (AtomicAction or None); None: B Nones (every stream's first frame).
        stream_ids: B distinct hashable ids; None: ``range(B)``.

    Returns:
        ``(frames (B, H, W, 3), actions, stream_ids)``; a list of frames is stacked (a copy).

    Raises:
        FrameError: not uint8 (B, H, W, 3), empty, or frames of mixed sizes (one call per size).
        ActionError: an action is neither an AtomicAction nor None.
        ConfigError: actions or stream ids of another length than the frames, an unhashable or
            a repeated stream id.
    """
    if isinstance(frames, (list, tuple)):
        if not frames:
            raise FrameError("frames is empty: a batch needs at least one frame")
        for i, f in enumerate(frames):
            check_frame(f, f"frames[{i}]")
        sizes = sorted({f.shape for f in frames})
        if len(sizes) > 1:
            raise FrameError(
                f"all frames of a batch must share one size, got {sizes}; call once per size"
            )
        batch = np.stack(frames)
    elif isinstance(frames, np.ndarray) and frames.ndim == 4:
        if frames.shape[0] == 0:
            raise FrameError("frames is empty: a batch needs at least one frame")
        check_frame(frames[0], "frames[0]")  # one dtype and shape for all rows
        batch = frames
    else:
        shape = getattr(frames, "shape", type(frames).__name__)
        raise FrameError(f"frames must be (B, H, W, 3) uint8 or a list of frames, got {shape}")
    b = batch.shape[0]
    actions = [None] * b if actions is None else list(actions)
    stream_ids = list(range(b)) if stream_ids is None else list(stream_ids)
    if len(actions) != b or len(stream_ids) != b:
        raise ConfigError(
            f"need one action and one stream id per frame: {b} frames, {len(actions)} actions, "
            f"{len(stream_ids)} stream ids"
        )
    for a in actions:
        check_action(a)
    for s in stream_ids:
        try:
            hash(s)
        except TypeError:
            raise ConfigError(f"stream ids must be hashable, got {s!r}") from None
    if len(set(stream_ids)) != b:
        repeated = sorted({repr(s) for s in stream_ids if stream_ids.count(s) > 1})
        raise ConfigError(f"stream ids in one batch must be distinct; repeated: {repeated}")
    return batch, actions, stream_ids


class MultiStreamDecorruptor(Decorruptor):
    """A decorruptor that cleans one frame of each of several streams in one call.

    Each stream (a camera, an agent, a vector env's sub-env) has a hashable id and its own episode
    state. Subclasses implement :meth:`_decorrupt_batch`, and :meth:`reset_streams` /
    :meth:`end_stream` if they keep per-stream state, under two rules callers rely on:

    - a row's result depends on its frame, action and stream's past only, never on the other
      rows, their number or its position (within one uint8 level: float kernels differ slightly
      between batch sizes);
    - a call that raises leaves every stream's state as it was, so a caller may retry the rows one
      by one (:class:`flowdec.stream.MultiStreamCleaner` does, to keep the good rows).

    :meth:`decorrupt` is the batch of one frame on stream :data:`SINGLE_STREAM`.

    Seeds: a decorruptor that draws noise draws it from its episode seed (``reset(seed)``), so
    streams that share it get the same draws at the same frame index. ``reset_streams(ids,
    seeds)`` gives streams seeds of their own (one independent draw per stream, e.g. per
    benchmark pair or per harness episode in one batch); :meth:`stream_seed` is what subclasses
    use. ``reset()`` forgets them (every stream back on the episode seed), and so does
    :meth:`end_stream` for its stream; at most :attr:`max_stream_seeds` are kept (the least
    recently set is dropped).
    """

    #: most streams with a seed of their own kept at once
    max_stream_seeds: int = 4096

    def reset_streams(
        self, stream_ids: Sequence[Hashable], seeds: Sequence[int] | None = None
    ) -> None:
        """Start a new episode on the given streams only (the others keep theirs); with
        ``seeds`` (one int in [0, 2**63) per stream), each stream's own episode seed from now on.

        Raises:
            ConfigError: ``seeds`` of another length than ``stream_ids``, or a seed that is not
                such an int.
        """
        if seeds is None:
            return
        ids, seeds = list(stream_ids), list(seeds)
        if len(seeds) != len(ids):
            raise ConfigError(f"need one seed per stream: {len(ids)} streams, {len(seeds)} seeds")
        for seed in seeds:
            if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool):
                raise ConfigError(f"stream seeds must be integers, got {seed!r}")
            if not 0 <= int(seed) <= MAX_SEED:
                raise ConfigError(f"stream seeds must lie in 0..2**63-1, got {seed}")
        table = self._stream_seed_table()
        for s, seed in zip(ids, seeds, strict=True):
            table[s] = int(seed)
            table.move_to_end(s)
        while len(table) > self.max_stream_seeds:
            table.popitem(last=False)

    def stream_seed(self, stream_id: Hashable, default: int) -> int:
        """The stream's own seed (:meth:`reset_streams`), else ``default`` (the episode seed)."""
        return self._stream_seed_table().get(stream_id, default)

    def forget_stream_seeds(self) -> None:
        """Every stream back on the episode seed (``reset()`` calls this)."""
        self._stream_seed_table().clear()

    def end_stream(self, stream_id: Hashable) -> bool:
        """Forget a stream for good (its seed too); True if it had state."""
        self._stream_seed_table().pop(stream_id, None)
        return False

    def _stream_seed_table(self) -> OrderedDict[Hashable, int]:
        # created on first use: subclasses need not call an __init__ of this class
        return self.__dict__.setdefault("_stream_seeds", OrderedDict())

    def decorrupt_batch(
        self,
        frames: np.ndarray | Sequence[np.ndarray],
        actions: Sequence[AtomicAction | None] | None = None,
        stream_ids: Sequence[Hashable] | None = None,
    ) -> np.ndarray:
        """Clean one frame of each of B streams.

        Args:
            frames: (B, H, W, 3) uint8 RGB, or a list of B HxWx3 uint8 frames of one size.
            actions: per stream, the atomic action since its previous frame (None: the first
                frame of an episode); default all None.
            stream_ids: B distinct hashable stream ids; default ``range(B)``.

        Returns:
            (B, H, W, 3) uint8, never sharing memory with ``frames``.

        Raises:
            FrameError / ActionError / ConfigError: a bad batch (see :func:`check_batch`), or
                the subclass returned frames of the wrong shape or dtype.
            DecorruptorError: the subclass failed with anything but a FlowDecError (e.g. it
                wrote into its read-only input); the original error is the ``__cause__``.
        """
        batch, actions, stream_ids = check_batch(frames, actions, stream_ids)
        return _guarded(
            self,
            batch,
            f" on a batch of {batch.shape[0]}",
            lambda view: self._decorrupt_batch(view, actions, stream_ids),
        )

    def _decorrupt(self, frame: np.ndarray, action: AtomicAction | None) -> np.ndarray:
        return self._decorrupt_batch(frame[None], [action], [SINGLE_STREAM])[0]

    @abc.abstractmethod
    def _decorrupt_batch(
        self,
        frames: np.ndarray,
        actions: list[AtomicAction | None],
        stream_ids: list[Hashable],
    ) -> np.ndarray:
        """Clean a checked, read-only (B, H, W, 3) uint8 batch; see :meth:`decorrupt_batch`."""


class IdentityDecorruptor(Decorruptor):
    """Returns each frame unchanged (a copy): the unwrapped arm of a benchmark."""

    name = "identity"

    def _decorrupt(self, frame: np.ndarray, action: AtomicAction | None) -> np.ndarray:
        return frame.copy()


#: Decorruptor factories by name: ``DECORRUPTORS.get(name)(**kwargs) -> Decorruptor``.
#: The harness and CLI also accept an import path ``package.module:Class``.
#: The built-ins register when their modules are first needed: the baselines ("nlm", "bilateral",
#: "median", "dec-dpm") and FlowDec ("flowdec", "flowdec-c1").
DECORRUPTORS = Registry("decorruptor", builtin_modules=("flowdec.baselines", "flowdec.filter"))
DECORRUPTORS.register("identity", IdentityDecorruptor)
