"""Units of work: one (agent, decorruptor, corruption, severity, seed) arm on one episode.

Every arm gets the same episodes (the clean condition may get more, the corrupted ones use the
first ``num_episodes`` of the same list). A unit is keyed by (arm, scene_id, episode_id).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

from evaluation.harness.config import CLEAN, EvalConfig
from flowdec.errors import ConfigError


@dataclass(frozen=True)
class Arm:
    """One condition of the benchmark (``severity`` is 0 for the clean condition)."""

    agent: str
    decorruptor: str
    corruption: str
    severity: int
    seed: int

    @property
    def key(self) -> str:
        """A stable string key, e.g. ``oracle-text|flowdec|fog@3|s0``."""
        return f"{self.agent}|{self.decorruptor}|{self.corruption}@{self.severity}|s{self.seed}"

    @property
    def condition(self) -> tuple[str, str, str, int]:
        """The arm without its seed: (agent, decorruptor, corruption, severity)."""
        return (self.agent, self.decorruptor, self.corruption, self.severity)

    @classmethod
    def from_key(cls, key: str) -> Arm:
        try:
            agent, decorruptor, cond, seed = key.split("|")
            corruption, _, severity = cond.rpartition("@")
            return cls(agent, decorruptor, corruption, int(severity), int(seed.removeprefix("s")))
        except ValueError as err:
            raise ConfigError(f"not an arm key: {key!r}") from err


@dataclass(frozen=True)
class Unit:
    """One episode of one arm, with the episode's index in the run's episode list."""

    arm: Arm
    scene_id: str
    episode_id: str
    episode_index: int

    @property
    def key(self) -> tuple[str, str, str]:
        """(arm key, scene_id, episode_id): how results are keyed, resumed and deduplicated."""
        return (self.arm.key, self.scene_id, self.episode_id)


def arms(config: EvalConfig) -> list[Arm]:
    """Every arm of ``config`` in a fixed order."""
    out = []
    for seed in config.seeds:
        for corruption in config.corruptions:
            severities = (0,) if corruption == CLEAN else config.severities
            for severity in severities:
                for decorruptor in config.decorruptors:
                    out.append(Arm(config.agent, decorruptor, corruption, severity, seed))
    return out


def episodes_for_arm(config: EvalConfig, arm: Arm, num_loaded: int) -> int:
    """How many of the loaded episodes (a prefix of the list) ``arm`` runs."""
    if arm.corruption == CLEAN and config.clean_num_episodes is not None:
        wanted = config.clean_num_episodes
    else:
        wanted = config.num_episodes if config.num_episodes is not None else num_loaded
    return min(wanted, num_loaded)


def plan_units(config: EvalConfig, episodes: list[Any]) -> list[Unit]:
    """All units of the run, episode-major so a partial run covers every arm evenly.

    ``episodes`` are objects with ``scene_id`` and ``episode_id`` (``evaluation.world.Episode``).
    Raises :class:`ConfigError` when two episodes share a (scene_id, episode_id) key.
    """
    seen: set[tuple[str, str]] = set()
    for ep in episodes:
        key = (str(ep.scene_id), str(ep.episode_id))
        if key in seen:
            raise ConfigError(f"duplicate episode {key} in the episode list")
        seen.add(key)
    all_arms = arms(config)
    limits = {arm: episodes_for_arm(config, arm, len(episodes)) for arm in all_arms}
    units = []
    for index, ep in enumerate(episodes):
        for arm in all_arms:
            if index < limits[arm]:
                units.append(Unit(arm, str(ep.scene_id), str(ep.episode_id), index))
    return units


def episode_seed(base_seed: int, scene_id: str, episode_id: str, *parts: Any) -> int:
    """A 63-bit seed from the base seed, the episode key and any further parts (stable across
    processes and Python versions, unlike ``hash``)."""
    text = "|".join(str(p) for p in (base_seed, scene_id, episode_id, *parts))
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little") >> 1


def corruption_seed(unit: Unit) -> int:
    """The seed of the unit's corruption draws: the same for every decorruptor arm, so wrapped
    and unwrapped agents face the same corruption of each frame index."""
    arm = unit.arm
    return episode_seed(arm.seed, unit.scene_id, unit.episode_id, arm.corruption, arm.severity)


def agent_seed(unit: Unit) -> int:
    """The seed of the agent's own random draws (e.g. a random action on unparsable output)."""
    return episode_seed(unit.arm.seed, unit.scene_id, unit.episode_id, "agent")


def decorruptor_seed(unit: Unit) -> int:
    """The seed a stochastic decorruptor (FlowDec's noise) is reset with at the episode start."""
    return episode_seed(unit.arm.seed, unit.scene_id, unit.episode_id, "decorruptor")
