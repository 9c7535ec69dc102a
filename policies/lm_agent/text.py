"""Answer texts in NaVid's dialect and the conversion of oracle steps into them.

An answer is "The next action is move forward 50 cm", "The next action is turn left 30 degrees"
or "The next action is stop". One answer stands for 1..``max_repeat`` identical atomic steps, the
way NaVid's parser reads it: forward n cm is n // 25 steps, a turn of n degrees is n // unit steps.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from flowdec.actions import AtomicAction, check_turn_unit
from flowdec.errors import ConfigError

PREFIX = "The next action is"


@dataclass(frozen=True)
class Command:
    """One answer: ``repeat`` copies of the atomic ``action`` (STOP always has repeat 1)."""

    action: AtomicAction
    repeat: int = 1

    def __post_init__(self) -> None:
        if not isinstance(self.action, AtomicAction):
            raise ConfigError(f"Command.action must be an AtomicAction, got {self.action!r}")
        if self.repeat < 1 or (self.action is AtomicAction.STOP and self.repeat != 1):
            raise ConfigError(f"bad repeat {self.repeat} for {self.action.name}")

    @property
    def atomic(self) -> tuple[AtomicAction, ...]:
        return (self.action,) * self.repeat

    def text(self) -> str:
        """The NaVid-dialect answer, e.g. "The next action is turn left 45 degrees"."""
        if self.action is AtomicAction.STOP:
            return f"{PREFIX} stop"
        if self.action is AtomicAction.FORWARD_25:
            return f"{PREFIX} move forward {25 * self.repeat} cm"
        direction = "left" if self.action.turn_deg > 0 else "right"
        degrees = int(abs(self.action.turn_deg)) * self.repeat
        return f"{PREFIX} turn {direction} {degrees} degrees"


def all_commands(turn_unit: int = 15, max_repeat: int = 3) -> list[Command]:
    """Every answer the agent can give under ``turn_unit``: stop, 3 forward and 6 turn lengths."""
    check_turn_unit(turn_unit)
    moves = [
        AtomicAction.FORWARD_25,
        AtomicAction.turn("left", turn_unit),
        AtomicAction.turn("right", turn_unit),
    ]
    out = [Command(AtomicAction.STOP)]
    for action in moves:
        out.extend(Command(action, k) for k in range(1, max_repeat + 1))
    return out


def merge_steps(steps: Sequence[AtomicAction], max_repeat: int = 3) -> Command:
    """The command for the first run of identical ``steps`` (at most ``max_repeat`` long).

    ``merge_steps([FORWARD_25, FORWARD_25, TURN_LEFT_15])`` is "move forward 50 cm".
    """
    if not steps:
        raise ConfigError("merge_steps needs at least one step")
    first = steps[0]
    if first is AtomicAction.STOP:
        return Command(first)
    k = 1
    while k < min(max_repeat, len(steps)) and steps[k] is first:
        k += 1
    return Command(first, k)


def action_words(turn_unit: int = 15, max_repeat: int = 3) -> list[str]:
    """Every word of every answer (lower case), for the tokenizer's vocabulary."""
    words: list[str] = []
    for cmd in all_commands(turn_unit, max_repeat):
        for w in cmd.text().lower().split():
            if w not in words:
                words.append(w)
    return words
