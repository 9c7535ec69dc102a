"""Training samples: what the codec, the velocity network and the centroids learn from.

Any iterable of :class:`FramePair` feeds training, so frames collected in the embedded MiniWorld
benchmark (``flowdec collect``) and frames a user collected in Habitat go in the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowdec.actions import AtomicAction
from flowdec.decorruptor import check_frame
from flowdec.errors import FrameError


@dataclass(frozen=True)
class FramePair:
    """Two consecutive clean frames and the atomic action that led from ``previous`` to ``current``.

    Attributes:
        action: the executed atomic action.
        current: HxWx3 uint8 RGB frame after the action.
        previous: HxWx3 uint8 RGB frame before the action (same shape).
    """

    action: AtomicAction
    current: np.ndarray
    previous: np.ndarray

    def __post_init__(self) -> None:
        if not isinstance(self.action, AtomicAction):
            raise TypeError(f"FramePair.action must be an AtomicAction, got {self.action!r}")
        check_frame(self.current, "current")
        check_frame(self.previous, "previous")
        if self.current.shape != self.previous.shape:
            raise FrameError(
                f"current {self.current.shape} and previous {self.previous.shape} differ in shape"
            )
