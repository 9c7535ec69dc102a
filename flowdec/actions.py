"""Atomic actions: the simulator steps of VLN-CE, each knowing its motion.

An LLM agent's text ("move forward 75 cm") decomposes into atomic actions, one per simulator step
(see :mod:`flowdec.parser`). The decorruptor receives the atomic action executed between the
previous frame and the current one; its ``embedding_id`` indexes the velocity network's action
embedding, where id 0 means "none" (first frame of an episode).
"""

from __future__ import annotations

import enum
from typing import Literal

from flowdec.errors import ConfigError

#: Turn units a benchmark may use: 15 degrees (R2R-CE), 30 degrees (RxR-CE, NaVid's own config).
TURN_UNITS: tuple[int, ...] = (15, 30)
#: Length of one forward step in metres (VLN-CE).
FORWARD_STEP_M: float = 0.25

Direction = Literal["left", "right"]


class AtomicAction(enum.Enum):
    """One simulator step. ``value`` is (embedding id, forward metres, turn degrees; left > 0)."""

    STOP = (1, 0.0, 0.0)
    FORWARD_25 = (2, 0.25, 0.0)
    TURN_LEFT_15 = (3, 0.0, 15.0)
    TURN_RIGHT_15 = (4, 0.0, -15.0)
    TURN_LEFT_30 = (5, 0.0, 30.0)
    TURN_RIGHT_30 = (6, 0.0, -30.0)

    @property
    def embedding_id(self) -> int:
        """Index in the velocity network's action embedding (0 is reserved for "none")."""
        return self.value[0]

    @property
    def forward_m(self) -> float:
        """Metres moved forward by this step."""
        return self.value[1]

    @property
    def turn_deg(self) -> float:
        """Degrees turned by this step, counter-clockwise (left) positive."""
        return self.value[2]

    @property
    def is_turn(self) -> bool:
        return self.value[2] != 0.0

    @property
    def habitat_id(self) -> int:
        """habitat-lab's discrete action: STOP=0, MOVE_FORWARD=1, TURN_LEFT=2, TURN_RIGHT=3."""
        if self is AtomicAction.STOP:
            return 0
        if self is AtomicAction.FORWARD_25:
            return 1
        return 2 if self.turn_deg > 0 else 3

    @classmethod
    def turn(cls, direction: Direction, unit: int) -> AtomicAction:
        """The single turn step of ``unit`` degrees to ``direction`` ("left" or "right")."""
        check_turn_unit(unit)
        if direction not in ("left", "right"):
            raise ConfigError(f"turn direction must be 'left' or 'right', got {direction!r}")
        return cls[f"TURN_{direction.upper()}_{unit}"]

    @classmethod
    def from_embedding_id(cls, embedding_id: int) -> AtomicAction | None:
        """Inverse of :attr:`embedding_id`; 0 gives None."""
        if embedding_id == 0:
            return None
        for action in cls:
            if action.embedding_id == embedding_id:
                return action
        known = f"0-{NUM_IDS - 1}"
        raise ConfigError(f"no atomic action has embedding id {embedding_id} (known: {known})")

    @classmethod
    def from_habitat_id(cls, habitat_id: int, turn_unit: int = 15) -> AtomicAction:
        """habitat-lab's discrete action id (0-3) under a benchmark's turn unit."""
        check_turn_unit(turn_unit)
        if habitat_id == 0:
            return cls.STOP
        if habitat_id == 1:
            return cls.FORWARD_25
        if habitat_id in (2, 3):
            return cls.turn("left" if habitat_id == 2 else "right", turn_unit)
        raise ConfigError(f"habitat action id must be 0-3, got {habitat_id}")


#: Size of the action embedding table: "none" plus every atomic action.
NUM_IDS: int = 1 + len(AtomicAction)


def check_turn_unit(unit: int) -> int:
    """Return ``unit`` if it is a supported turn unit, else raise :class:`ConfigError`."""
    if unit not in TURN_UNITS:
        raise ConfigError(f"turn unit must be one of {TURN_UNITS} degrees, got {unit!r}")
    return unit


def embedding_id(action: AtomicAction | None) -> int:
    """Embedding id of ``action``, 0 for None."""
    return 0 if action is None else action.embedding_id
