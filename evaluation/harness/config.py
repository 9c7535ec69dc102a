"""The typed configuration of one benchmark run (saved as JSON in the run's manifest)."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flowdec.actions import check_turn_unit
from flowdec.errors import ConfigError

#: The "no corruption" condition.
CLEAN = "clean"
#: The unwrapped arm: no adapter, frames go straight to the agent.
UNWRAPPED = "none"
#: The six corruptions the paper calls most destructive (table 2).
DESTRUCTIVE_SIX: tuple[str, ...] = (
    "gaussian_noise",
    "shot_noise",
    "snow",
    "fog",
    "jpeg_compression",
    "contrast",
)
#: The embedded world's split names (``evaluation.world.split_names()``; not imported here so
#: that reading a config never loads the world): R2R-CE-like difficulty, and the calibrated
#: "-near" curriculum.
SPLITS: tuple[str, ...] = (
    "train",
    "val_seen",
    "val_unseen",
    "train-near",
    "val_seen-near",
    "val_unseen-near",
)


@dataclass(frozen=True)
class EvalConfig:
    """Agent x decorruptors x corruptions x severities x episodes x seeds.

    Attributes:
        agent: registered agent name (see :data:`evaluation.harness.agents.AGENTS`) or an import
            path ``package.module:factory``.
        agent_kwargs: keyword arguments for the agent factory.
        decorruptors: arms; ``"none"`` is the unwrapped agent (no adapter), any other entry is a
            registered decorruptor name (``flowdec.decorruptor.DECORRUPTORS``) or an import path.
        decorruptor_kwargs: per decorruptor name, keyword arguments for its factory.
        corruptions: corruption names; ``"clean"`` is the uncorrupted condition.
        severities: severities 1-5 for every corruption except ``"clean"`` (run once, severity 0).
        split: episode split of the embedded world.
        num_episodes: episodes taken from the split (None: all of them).
        clean_num_episodes: episodes for the clean condition (None: ``num_episodes``); the paper's
            protocol uses more clean episodes than per-corruption ones. The corrupted conditions use
            the first ``num_episodes`` of the same list, so every arm sees the same episodes.
        episodes_file: a VLN-CE episode file (.json / .json.gz) used instead of the split.
        episode_source: import path of ``fn(split, num_episodes) -> list[Episode]``.
        env: import path of the environment class, built as ``cls(frame_size=, turn_unit=,
            max_steps=)`` (``max_steps`` only when set).
        seeds: base seeds; each repeats every (arm, episode) with its own corruption and agent
            draws. Per-episode seeds derive from (seed, scene_id, episode_id, corruption, severity).
        frame_size: rgb/depth frame size in pixels (square).
        turn_unit: degrees per turn step (15 as R2R-CE, 30 as RxR-CE / NaVid).
        max_steps: episode step cap (None: the env's default).
        success_distance: metres from the goal within which STOP counts as success (None: the
            metrics module's default, VLN-CE's 3.0 m).
        time_varying: the corruption changes mid-episode: the run's corruption for the first
            ``switch_step`` frames, then ``time_varying_to`` (a corruption name) for the rest.
        time_varying_to: the corruption switched to when ``time_varying`` is set.
        switch_step: the frame index where a time-varying corruption switches.
        warp_error: compute the warp error of the frames the agent saw (needs depth and pose).
        warp_episodes: only on the first this many episodes of each arm (None: all); the paper
            measures it on 100 trajectories. It costs about as much per step as the env.
        save_frames: episodes (ids) whose corrupted and decorrupted frames are kept for the
            report's strips (per arm). Empty: the first episode of the run.
        device: torch device for decorruptors that accept one ("cpu" or "cuda").
        torch_threads: torch CPU threads per worker (None: torch's default, or cores / workers
            when several workers run). On a shared 2-core machine 1 is often fastest.
    """

    agent: str = "oracle-text"
    agent_kwargs: dict[str, Any] = field(default_factory=dict)
    decorruptors: tuple[str, ...] = (UNWRAPPED, "flowdec")
    decorruptor_kwargs: dict[str, dict[str, Any]] = field(default_factory=dict)
    corruptions: tuple[str, ...] = (CLEAN, *DESTRUCTIVE_SIX)
    severities: tuple[int, ...] = (3,)
    split: str = "val_unseen"
    num_episodes: int | None = 50
    clean_num_episodes: int | None = 100
    episodes_file: str | None = None
    episode_source: str = "evaluation.world:episodes_for_split"
    env: str = "evaluation.world:VLNEnv"
    seeds: tuple[int, ...] = (0,)
    frame_size: int = 128
    turn_unit: int = 15
    max_steps: int | None = None
    success_distance: float | None = None
    time_varying: bool = False
    time_varying_to: str = "fog"
    switch_step: int = 20
    warp_error: bool = True
    warp_episodes: int | None = None
    save_frames: tuple[str, ...] = ()
    device: str = "cpu"
    torch_threads: int | None = None

    def __post_init__(self) -> None:
        for name in ("decorruptors", "corruptions", "severities", "seeds", "save_frames"):
            value = getattr(self, name)
            if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
                raise ConfigError(f"EvalConfig.{name} must be a sequence, got {value!r}")
            object.__setattr__(self, name, tuple(value))
        if not self.agent or not isinstance(self.agent, str):
            raise ConfigError(f"EvalConfig.agent must be a non-empty name, got {self.agent!r}")
        for name in ("decorruptors", "corruptions", "seeds"):
            values = getattr(self, name)
            if not values:
                raise ConfigError(f"EvalConfig.{name} is empty: nothing to evaluate")
            if len(set(values)) != len(values):
                raise ConfigError(f"EvalConfig.{name} has duplicates: {values!r}")
        if any(c != CLEAN for c in self.corruptions):
            if not self.severities:
                raise ConfigError("EvalConfig.severities is empty but corruptions need one")
            for s in self.severities:
                if not isinstance(s, int) or not 1 <= s <= 5:
                    raise ConfigError(f"severities must be integers 1-5, got {s!r}")
            if len(set(self.severities)) != len(self.severities):
                raise ConfigError(f"EvalConfig.severities has duplicates: {self.severities!r}")
        for s in self.seeds:
            if not isinstance(s, int) or s < 0:
                raise ConfigError(f"seeds must be non-negative integers, got {s!r}")
        if self.episodes_file is None and self.split not in SPLITS:
            raise ConfigError(f"split must be one of {SPLITS}, got {self.split!r}")
        for name in (
            "num_episodes",
            "clean_num_episodes",
            "max_steps",
            "torch_threads",
            "warp_episodes",
        ):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, int) or value < 1):
                raise ConfigError(f"EvalConfig.{name} must be a positive integer, got {value!r}")
        if not isinstance(self.frame_size, int) or self.frame_size < 8:
            raise ConfigError(f"frame_size must be an integer >= 8, got {self.frame_size!r}")
        check_turn_unit(self.turn_unit)
        if self.success_distance is not None and not (
            math.isfinite(self.success_distance) and self.success_distance > 0
        ):
            raise ConfigError(f"success_distance must be > 0, got {self.success_distance!r}")
        if self.time_varying:
            if self.time_varying_to == CLEAN or not self.time_varying_to:
                raise ConfigError("time_varying_to must name a corruption")
            if self.switch_step < 1:
                raise ConfigError(f"switch_step must be >= 1, got {self.switch_step}")
        if self.device not in ("cpu", "cuda") and not self.device.startswith("cuda:"):
            raise ConfigError(f"device must be 'cpu' or 'cuda[:N]', got {self.device!r}")

    # -- JSON round trip -------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (tuples become lists)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EvalConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"unknown EvalConfig keys {unknown}; known: {sorted(known)}")
        return cls(**data)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> EvalConfig:
        try:
            return cls.from_dict(json.loads(Path(path).read_text()))
        except (OSError, json.JSONDecodeError) as err:
            raise ConfigError(f"cannot read EvalConfig from {path}: {err}") from err

    def replace(self, **changes: Any) -> EvalConfig:
        return dataclasses.replace(self, **changes)


def smoke_config(base: EvalConfig | None = None) -> EvalConfig:
    """A run of a minute or two: 2 episodes, 2 corruptions, 64 px frames, a 120-step cap."""
    base = base or EvalConfig()
    corruptions = tuple(c for c in base.corruptions if c != CLEAN)[:1]
    return base.replace(
        num_episodes=2,
        clean_num_episodes=2,
        corruptions=(CLEAN, *corruptions) if corruptions else (CLEAN,),
        severities=base.severities[:1] or (3,),
        seeds=base.seeds[:1],
        frame_size=min(base.frame_size, 64),
        max_steps=min(base.max_steps or 120, 120),
    )
