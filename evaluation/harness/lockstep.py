"""Several known frame sequences cleaned in lockstep: one batched decorruptor call per step.

In the decision-fidelity replay (:mod:`evaluation.harness.fidelity`) every frame an arm's
decorruptor gets is known before the replay starts: the clean trajectory is fixed and the
corruption draws are seeded per frame index. So the decorruptor's work on several units can be
done ahead of their agents': the units advance together, one
:meth:`flowdec.stream.MultiStreamCleaner.clean_frames` call per step for every unit still running
(one stream per unit, the true atomic action per row), and each unit's agent is then replayed on
its own cleaned frames, alone, exactly as without batching. The batch changes when the
decorruptor is called, never what an agent sees (beyond the one uint8 level a float kernel may
move between batch sizes, :class:`flowdec.decorruptor.MultiStreamDecorruptor`'s rule).

Rules the single-unit replay follows too, so both give the same records:

- **Seeds.** A unit resets a seeded decorruptor (its ``reset`` takes ``seed``) with its own
  :func:`~evaluation.harness.units.decorruptor_seed` (one per episode and base seed). In a batch,
  each stream gets its unit's seed as a seed of its own (``reset_streams(ids, seeds)``: FlowDec,
  Dec-DPM), which draws what the decorruptor reset to that seed would draw, so units of any
  episodes may share a batch. A seeded decorruptor whose ``reset_streams`` takes no ``seeds`` has
  one seed per instance: its units share a batch only when their seeds agree (:func:`batch_key`).
  A decorruptor without seeds may batch any units of its arm.
- **Fail-open per row.** A row whose cleaning fails shows the agent the corrupted frame, is
  counted in its unit's ``decorruptor_failures``, and its stream starts anew (the temporal link is
  broken); the other rows of the call are kept (the cleaner retries them one by one).
- **Memory.** A batch holds its units' cleaned frames until their agents are replayed:
  ``batch x steps`` frames, next to the clean reference's ``steps`` frames.
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Callable, Hashable, Sequence
from typing import Any

import numpy as np

from evaluation.harness.probes import now_ms
from evaluation.harness.runner import _takes_seed
from evaluation.harness.units import Unit
from flowdec.actions import AtomicAction
from flowdec.decorruptor import Decorruptor, MultiStreamDecorruptor
from flowdec.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class FrameSequence:
    """One stream's frames in order: ``frame(t)`` (HxWx3 uint8) and ``action(t)`` (the atomic
    action that led to frame t, None for the first) for ``t < length``."""

    length: int
    frame: Callable[[int], np.ndarray]
    action: Callable[[int], AtomicAction | None]


@dataclasses.dataclass
class Cleaned:
    """What the decorruptor did with one unit's frames.

    Attributes:
        seen: per step, the frame the agent sees (HxWx3 uint8; the input frame where cleaning
            failed).
        ms_total: the unit's share of the calls' time (each call's time split evenly over its
            rows).
        failures: frames whose cleaning failed (fail-open).
        stats: the decorruptor's per-frame stats of this stream (FlowDec's ``FrameStats``, from
            ``pop_history``), in order; empty when it keeps none.
        batch: units cleaned together with this one (1: alone).
    """

    seen: list[np.ndarray] = dataclasses.field(default_factory=list)
    ms_total: float = 0.0
    failures: int = 0
    stats: list[Any] = dataclasses.field(default_factory=list)
    batch: int = 1


def can_batch(decorruptor: Decorruptor) -> bool:
    """Whether ``decorruptor`` cleans several streams in one call."""
    return isinstance(decorruptor, MultiStreamDecorruptor)


def own_stream_seeds(decorruptor: Decorruptor) -> bool:
    """Whether ``decorruptor``'s streams take seeds of their own (``reset_streams(ids, seeds)``)."""
    if not can_batch(decorruptor):
        return False
    try:
        return "seeds" in inspect.signature(decorruptor.reset_streams).parameters
    except (TypeError, ValueError):
        return False


def one_seed_per_instance(decorruptor: Decorruptor) -> bool:
    """A seeded decorruptor whose streams all draw from its one episode seed."""
    return _takes_seed(decorruptor.reset) and not own_stream_seeds(decorruptor)


def batch_key(decorruptor: Decorruptor, unit: Unit, seed: int) -> Hashable:
    """Units whose keys are equal may share a batch: the same arm, and the same seed when the
    decorruptor has one seed per instance (:func:`one_seed_per_instance`)."""
    return (unit.arm.decorruptor, seed if one_seed_per_instance(decorruptor) else None)


def plan_batches(
    units: Sequence[Unit], size: int, key: Callable[[Unit], Hashable | None]
) -> list[list[Unit]]:
    """Units in batches of at most ``size``: consecutive units (in the given order) with the same
    ``key`` fill a batch before the next one opens; a unit whose key is None runs alone. The
    batches come in the order of their first unit, each in the given order.

    Raises:
        ConfigError: ``size`` is not a positive integer.
    """
    if not isinstance(size, int) or isinstance(size, bool) or size < 1:
        raise ConfigError(f"batch size must be a positive integer, got {size!r}")
    batches: list[list[Unit]] = []
    open_batch: dict[Hashable, list[Unit]] = {}
    for unit in units:
        k = key(unit)
        if k is None:
            batches.append([unit])
            continue
        current = open_batch.get(k)
        if current is None or len(current) >= size:
            current = []
            open_batch[k] = current
            batches.append(current)
        current.append(unit)
    return batches


def reset_decorruptor(decorruptor: Decorruptor, seed: int) -> None:
    """A new episode on every stream, reseeded with ``seed`` when ``reset`` takes one."""
    if _takes_seed(decorruptor.reset):
        decorruptor.reset(seed=seed)
    else:
        decorruptor.reset()


def check_batch_size(decorruptor: Decorruptor, size: int) -> None:
    """A batch of ``size`` streams must fit the decorruptor's ``config.max_streams`` (FlowDec,
    Dec-DPM keep at most that many stream states).

    Raises:
        ConfigError: it does not.
    """
    limit = getattr(getattr(decorruptor, "config", None), "max_streams", None)
    if isinstance(limit, int) and size > limit:
        name = getattr(decorruptor, "name", type(decorruptor).__name__)
        raise ConfigError(
            f"--batch-streams {size} exceeds {name}'s max_streams={limit}; use at most {limit}"
        )


def clean_in_lockstep(
    decorruptor: MultiStreamDecorruptor,
    sequences: Sequence[FrameSequence],
    seeds: Sequence[int],
) -> list[Cleaned]:
    """Clean ``sequences`` together, one batched call per step for every sequence still running.

    The decorruptor is reset and sequence i is stream i, seeded with ``seeds[i]`` (module
    docstring); a stream ends (``end_stream``) after its last frame, so shorter sequences drop out
    of later calls. Failed rows fail open (module docstring).

    Returns:
        One :class:`Cleaned` per sequence, in order.

    Raises:
        ConfigError: more sequences than the decorruptor keeps streams, a seed per sequence
            missing, or different seeds for a decorruptor with one seed per instance.
    """
    from flowdec.stream import MultiStreamCleaner

    n = len(sequences)
    check_batch_size(decorruptor, n)
    seeds = [int(s) for s in seeds]
    if len(seeds) != n or (one_seed_per_instance(decorruptor) and len(set(seeds)) > 1):
        raise ConfigError(
            f"{n} sequences with seeds {seeds}: need one seed each, all equal for a "
            "decorruptor with one seed per instance"
        )
    reset_decorruptor(decorruptor, seeds[0] if seeds else 0)
    log = getattr(decorruptor, "pop_history", None)
    if callable(log):
        log()  # what earlier batches left
    cleaner = MultiStreamCleaner(decorruptor)
    ids = list(range(n))
    cleaner.start_episode(ids)
    if _takes_seed(decorruptor.reset) and own_stream_seeds(decorruptor):
        decorruptor.reset_streams(ids, seeds=seeds)
    out = [Cleaned(batch=n) for _ in sequences]
    for t in range(max((s.length for s in sequences), default=0)):
        rows = [i for i in ids if t < sequences[i].length]
        frames = np.stack([np.asarray(sequences[i].frame(t)) for i in rows])
        actions = [sequences[i].action(t) for i in rows]
        start = now_ms()
        cleaned = cleaner.clean_frames(frames, actions, rows)
        share = (now_ms() - start) / len(rows)
        for j, i in enumerate(rows):
            out[i].seen.append(cleaned[j])
            out[i].ms_total += share
        if callable(log):
            for s in log():
                i = getattr(s, "stream", None)
                if isinstance(i, int) and 0 <= i < n:
                    out[i].stats.append(s)
        for i in rows:
            if t == sequences[i].length - 1:
                out[i].failures = cleaner.stream(i).num_failures
                cleaner.end_stream(i)
    return out
