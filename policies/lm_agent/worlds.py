"""Where the agent trains and is evaluated: the benchmark world or the toy world, one interface.

A world makes envs and oracles and lists episodes per split. ``"benchmark"`` is
:mod:`evaluation.world` (MiniWorld houses, imported lazily); ``"toy"`` is
:mod:`policies.lm_agent.toy_env` (tests and smoke runs).
"""

from __future__ import annotations

import os
from typing import Any

from flowdec.errors import ConfigError

WORLDS: tuple[str, ...] = ("benchmark", "toy")


class World:
    """Factory of envs, oracles and episodes. ``make_env(frame_size)`` -> env with the contract."""

    name = "world"

    def __init__(self, turn_unit: int = 15, max_steps: int | None = None):
        self.turn_unit = turn_unit
        self.max_steps = max_steps

    def make_env(self, frame_size: int) -> Any:
        raise NotImplementedError

    def make_oracle(self, env: Any) -> Any:
        raise NotImplementedError

    def episodes(self, split: str, num_episodes: int | None = None) -> list:
        raise NotImplementedError


class BenchmarkWorld(World):
    """The embedded MiniWorld benchmark (``evaluation.world``)."""

    name = "benchmark"

    def _world(self):
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
        import pyglet

        pyglet.options["headless"] = True
        import evaluation.world as world

        return world

    def make_env(self, frame_size: int) -> Any:
        kw = {"frame_size": frame_size, "turn_unit": self.turn_unit}
        if self.max_steps is not None:
            kw["max_steps"] = self.max_steps
        return self._world().VLNEnv(**kw)

    def make_oracle(self, env: Any) -> Any:
        return self._world().OracleFollower(env)

    def episodes(self, split: str, num_episodes: int | None = None) -> list:
        return self._world().episodes_for_split(split, num_episodes)


class ToyWorld(World):
    """The numpy toy world; splits are disjoint seeds."""

    name = "toy"
    SPLIT_SEEDS = {"train": 0, "val_seen": 1, "val_unseen": 2}

    def make_env(self, frame_size: int) -> Any:
        from policies.lm_agent.toy_env import ToyEnv

        return ToyEnv(frame_size, self.turn_unit, self.max_steps or 40)

    def make_oracle(self, env: Any) -> Any:
        from policies.lm_agent.toy_env import ToyOracle

        return ToyOracle(env)

    def episodes(self, split: str, num_episodes: int | None = None) -> list:
        from policies.lm_agent.toy_env import toy_episodes

        if split not in self.SPLIT_SEEDS:
            raise ConfigError(f"unknown split {split!r}; known: {sorted(self.SPLIT_SEEDS)}")
        return toy_episodes(num_episodes or 200, seed=1000 + self.SPLIT_SEEDS[split])


def get_world(name: str, turn_unit: int = 15, max_steps: int | None = None) -> World:
    """The world called ``name`` ("benchmark" or "toy")."""
    if name == "benchmark":
        return BenchmarkWorld(turn_unit, max_steps)
    if name == "toy":
        return ToyWorld(turn_unit, max_steps)
    raise ConfigError(f"unknown world {name!r}; known: {', '.join(WORLDS)}")
