"""A time estimate before a long run: a few timed calls of each piece, times the planned steps."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from evaluation.harness.config import CLEAN, UNWRAPPED, EvalConfig
from evaluation.harness.runner import RunContext, corruption_schedule
from evaluation.harness.units import Unit
from flowdec.actions import AtomicAction

#: Extra steps on top of the reference path's forward steps (turns, detours, STOP).
TURN_OVERHEAD = 1.4
#: Frames of one episode on which the agent and each decorruptor are timed (history grows).
STREAM_FRAMES = 9


@dataclass(frozen=True)
class TimeEstimate:
    """Seconds per step of each piece and the whole run's expected and worst-case seconds."""

    units: int
    steps_per_episode: float
    max_steps: int | None
    env_s: float
    warp_s: float
    agent_s: float
    corrupt_s: float
    decorruptor_s: dict[str, float]
    expected_s: float
    worst_s: float | None
    workers: int

    def describe(self) -> str:
        dec = ", ".join(f"{k} {1000 * v:.1f}" for k, v in self.decorruptor_s.items()) or "none"
        worst = (
            f", at most {fmt_duration(self.worst_s)} if every episode hits the step cap"
            if (self.worst_s is not None)
            else ""
        )
        return (
            f"{self.units} episodes to run, ~{self.steps_per_episode:.0f} steps each; per step: "
            f"env {1000 * self.env_s:.1f} ms, warp error {1000 * self.warp_s:.1f} ms, agent "
            f"{1000 * self.agent_s:.1f} ms, corruption "
            f"{1000 * self.corrupt_s:.1f} ms, decorruptor ms: {dec}. Estimated "
            f"{fmt_duration(self.expected_s)} on {self.workers} worker(s){worst} (start-up and "
            "a busy machine come on top)."
        )


def fmt_duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


def _timed(fn: Any, repeats: int) -> float:
    fn()  # warm-up (first calls of torch models are slow)
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats


def _path_length(points: Any) -> float:
    p = np.asarray(points, dtype=np.float64)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def _frame_stream(
    env: Any, episode: Any, n: int, turn_unit: int
) -> list[tuple[np.ndarray, AtomicAction | None]]:
    """``n`` consecutive (frame, action since the previous frame) of one episode, first frame
    with None, so a decorruptor's temporal path (FlowDec's c3) is timed as an episode runs it."""
    obs = env.reset(episode)
    out = [(obs["rgb"], None)]
    for i in range(n - 1):
        action = AtomicAction.FORWARD_25 if i % 2 == 0 else AtomicAction.turn("left", turn_unit)
        if env.episode_over:
            break
        out.append((env.step(action)["rgb"], action))
    return out


def estimate_run(
    config: EvalConfig, units: list[Unit], ctx: RunContext, workers: int = 1, repeats: int = 3
) -> TimeEstimate:
    """Time ``repeats`` calls of the env, the warp error and the corruption, and the agent and
    each decorruptor over a stream of :data:`STREAM_FRAMES` frames of the first episode (so
    memory and temporal passes count), and scale by the planned units' expected steps."""
    ctx.setup()
    env, episodes = ctx.env, ctx.episodes
    lengths = [_path_length(e.reference_path) for e in episodes] or [0.0]
    steps = TURN_OVERHEAD * (float(np.mean(lengths)) / 0.25) + 1
    cap = config.max_steps or getattr(env, "max_steps", None)
    if isinstance(cap, int):
        steps = min(steps, cap)
    obs = env.reset(episodes[0])
    frame = obs["rgb"]

    def env_step() -> None:
        if env.episode_over:  # a tiny step cap: start again
            env.reset(episodes[0])
        env.step(AtomicAction.turn("left", config.turn_unit))

    env_s = _timed(env_step, repeats)
    warp_s = 0.0
    if config.warp_error:
        from evaluation.harness.runner import _warp_pair

        obs = env.reset(episodes[0])
        nxt = env.step(AtomicAction.FORWARD_25)
        K = np.asarray(env.intrinsics, dtype=np.float64)
        warp_s = _timed(lambda: _warp_pair(frame, nxt["rgb"], obs, nxt, K), repeats)
    stream = _frame_stream(env, episodes[0], max(repeats + 1, STREAM_FRAMES), config.turn_unit)
    instruction = dict(obs["instruction"])
    agent = ctx.get_agent()
    agent.reset()
    agent.act({"rgb": frame, "instruction": instruction}, {}, str(episodes[0].episode_id))
    agent.reset()  # warm-up done; an agent with memory slows as its history grows: time a stream
    start = time.perf_counter()
    for f, _ in stream:
        agent.act({"rgb": f, "instruction": instruction}, {}, str(episodes[0].episode_id))
    agent_s = (time.perf_counter() - start) / len(stream)
    corrupted = [u for u in units if u.arm.corruption != CLEAN]
    corrupt_s = 0.0
    if corrupted:
        schedule = corruption_schedule(config, corrupted[0])
        corrupt_s = _timed(lambda: schedule(frame, 0), repeats)
    dec_s: dict[str, float] = {}
    for name in config.decorruptors:
        if name == UNWRAPPED:
            continue
        dec = ctx.get_decorruptor(name)
        dec.reset()
        dec.decorrupt(frame, None)  # warm-up, then a fresh episode of moving frames
        dec.reset()
        start = time.perf_counter()
        for f, action in stream:
            dec.decorrupt(f, action)
        dec_s[name] = (time.perf_counter() - start) / len(stream)
    per_unit = []
    for u in units:
        with_warp = config.warp_episodes is None or u.episode_index < config.warp_episodes
        per_step = env_s + (warp_s if with_warp else 0.0) + agent_s
        per_step += dec_s.get(u.arm.decorruptor, 0.0)
        per_step += corrupt_s if u.arm.corruption != CLEAN else 0.0
        per_unit.append(per_step)
    total = float(sum(per_unit))
    workers = max(1, workers)
    expected = steps * total / workers
    worst = cap * total / workers if isinstance(cap, int) else None
    return TimeEstimate(
        units=len(units),
        steps_per_episode=steps,
        max_steps=cap if isinstance(cap, int) else None,
        env_s=env_s,
        warp_s=warp_s,
        agent_s=agent_s,
        corrupt_s=corrupt_s,
        decorruptor_s=dec_s,
        expected_s=expected if math.isfinite(expected) else 0.0,
        worst_s=worst,
        workers=workers,
    )
