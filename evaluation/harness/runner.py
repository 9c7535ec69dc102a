"""Run one unit: one (agent, decorruptor, corruption, severity, seed) arm on one episode.

Per step: the env's clean frame is corrupted (seeded per episode and frame index, the same for
every arm), goes through the decorruptor inside the NaVid adapter (or straight to the agent for
the unwrapped arm ``"none"``), and the agent's habitat action is stepped in the env. The record
holds VLN-CE's episode metrics, unparsable-output counts, per-frame latency and extra peak
memory of the decorruptor and of the agent separately, and the warp error of the frames the agent
saw, with the flow taken from the clean frames' depth and pose.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from evaluation.harness.agents import build_agent
from evaluation.harness.components import (
    build_decorruptor,
    build_env,
    load_run_episodes,
    wrap_agent,
)
from evaluation.harness.config import CLEAN, UNWRAPPED, EvalConfig
from evaluation.harness.probes import ComponentStats, MemoryProbe, now_ms
from evaluation.harness.units import Unit, agent_seed, corruption_seed, decorruptor_seed
from flowdec.actions import AtomicAction
from flowdec.decorruptor import Decorruptor
from flowdec.errors import ConfigError, FlowDecError

#: Frames kept per saved episode for the report's strips.
STRIP_FRAMES = 8


class EpisodeError(FlowDecError, RuntimeError):
    """An episode could not be run (the agent or env misbehaved); the message names the unit."""


def _takes_seed(fn: Any) -> bool:
    try:
        return "seed" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


class ProbedDecorruptor(Decorruptor):
    """Wraps a decorruptor: times each call, measures its extra peak memory, keeps its outputs.

    If the inner decorruptor raises, the input frame is recorded as what the agent saw (the
    adapter fails open and passes the raw frame) and the error is counted, then re-raised.
    """

    def __init__(self, inner: Decorruptor, probe: MemoryProbe, seed: int | None = None):
        self.inner = inner
        self.seed = seed
        self.name = getattr(inner, "name", type(inner).__name__)
        self.probe = probe
        self.stats = ComponentStats()
        self.outputs: list[np.ndarray] = []
        self.failures = 0
        self.pre_call_peak: float | None = None
        self.elapsed_in_call_ms = 0.0

    def reset(self) -> None:
        """Reset the inner decorruptor; reseed it too when its ``reset`` takes ``seed`` (FlowDec
        does), so its noise draws depend on the episode, not on the order a worker ran them."""
        if self.seed is not None and _takes_seed(self.inner.reset):
            self.inner.reset(seed=self.seed)
        else:
            self.inner.reset()

    def _decorrupt(self, frame: np.ndarray, action: AtomicAction | None) -> np.ndarray:
        pre = self.probe.stop()
        if pre is not None:
            self.pre_call_peak = pre if self.pre_call_peak is None else max(self.pre_call_peak, pre)
        self.probe.start()
        start = now_ms()
        try:
            out = self.inner.decorrupt(frame, action)
        except Exception:
            self.failures += 1
            self.outputs.append(frame.copy())
            raise
        finally:
            elapsed = now_ms() - start
            self.stats.add(elapsed, self.probe.stop())
            self.elapsed_in_call_ms += elapsed
            self.probe.start()
        self.outputs.append(out)
        return out


@dataclasses.dataclass
class RunContext:
    """What one worker keeps across units: config, env, episodes, agent, decorruptors."""

    config: EvalConfig
    run_dir: Path | None = None
    env: Any = None
    episodes: list[Any] | None = None
    agent: Any = None
    decorruptors: dict[str, Decorruptor] = dataclasses.field(default_factory=dict)
    probe: MemoryProbe | None = None
    #: per arm, the checkpoint files its decorruptor loaded (manifest name -> sha256)
    loaded_checkpoints: dict[str, dict[str, str]] = dataclasses.field(default_factory=dict)

    def setup(self) -> RunContext:
        if self.env is None:
            self.env = build_env(self.config)
        if self.episodes is None:
            self.episodes = load_run_episodes(self.config)
        if self.probe is None:
            self.probe = MemoryProbe("auto", cuda=self.config.device.startswith("cuda"))
        return self

    def get_agent(self) -> Any:
        if self.agent is None:
            cfg = self.config
            self.agent = build_agent(
                cfg.agent, self.env, cfg.turn_unit, cfg.seeds[0], dict(cfg.agent_kwargs)
            )
        return self.agent

    def get_decorruptor(self, name: str) -> Decorruptor:
        """The arm's decorruptor, built once. In a run folder, the files it loaded
        (``checkpoint_files``) are checked against the manifest's hashes."""
        if name not in self.decorruptors:
            decorruptor = build_decorruptor(name, self.config)
            loaded = getattr(decorruptor, "checkpoint_files", None) or {}
            if self.run_dir is not None and loaded:
                from evaluation.harness.manifest import check_loaded

                self.loaded_checkpoints[name] = check_loaded(self.run_dir, loaded)
            self.decorruptors[name] = decorruptor
        return self.decorruptors[name]

    def close(self) -> None:
        if self.env is not None and hasattr(self.env, "close"):
            self.env.close()


def corruption_schedule(config: EvalConfig, unit: Unit) -> Any:
    """The unit's per-frame corruption (a TimeVaryingCorruption), None for the clean condition."""
    from evaluation.corruptions import TimeVaryingCorruption

    arm = unit.arm
    seed = corruption_seed(unit)
    if arm.corruption == CLEAN:
        return None
    if config.time_varying:
        return TimeVaryingCorruption.from_list(
            [
                (0, arm.corruption, arm.severity),
                (config.switch_step, config.time_varying_to, arm.severity),
            ],
            seed=seed,
        )
    return TimeVaryingCorruption.constant(arm.corruption, arm.severity, seed=seed)


def _unparsable(out: dict[str, Any]) -> bool:
    return bool(out.get("unparsable")) or out.get("parse_error") not in (None, False, "")


def _counter(agent: Any) -> int | None:
    for holder in (agent, getattr(agent, "agent", None), getattr(agent, "inner", None)):
        if holder is None:
            continue
        for name in ("num_unparsable", "unparsable_count", "num_parse_failures"):
            value = getattr(holder, name, None)
            if isinstance(value, int):
                return value
    return None


def _action_from(out: Any, turn_unit: int, unit: Unit) -> AtomicAction:
    if not isinstance(out, dict) or "action" not in out:
        raise EpisodeError(f"{unit.key}: agent.act returned {out!r}, expected {{'action': int}}")
    value = out["action"]
    if isinstance(value, AtomicAction):
        return value
    try:
        return AtomicAction.from_habitat_id(int(value), turn_unit)
    except (ValueError, TypeError, ConfigError) as err:
        raise EpisodeError(f"{unit.key}: agent action {value!r} is not a habitat id") from err


def _warp_pair(
    prev_seen: np.ndarray, cur_seen: np.ndarray, prev_obs: dict, cur_obs: dict, K: np.ndarray
) -> float:
    """Warp error between two consecutive frames the agent saw, with the exact flow of the clean
    frames from depth and pose (occlusions masked); NaN when no pixel can be compared."""
    from evaluation import warp

    flow, mask = warp.flow_from_depth_pose(
        prev_obs["depth"], prev_obs["pose"], cur_obs["pose"], K, depth_cur=cur_obs["depth"]
    )
    return float(warp.warp_error(prev_seen, cur_seen, flow, mask))


def _strip_indices(n: int, k: int = STRIP_FRAMES) -> list[int]:
    if n <= k:
        return list(range(n))
    return sorted({int(round(i)) for i in np.linspace(0, n - 1, k)})


def safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.@-]+", "_", text)


def _metrics(
    path: list[list[float]],
    episode: Any,
    distances: list[float],
    called_stop: bool,
    config: EvalConfig,
) -> dict:
    from evaluation.metrics import episode_metrics

    kwargs = {}
    if config.success_distance is not None:
        kwargs["success_distance"] = config.success_distance
    m = episode_metrics(
        np.asarray(path, dtype=np.float64),
        np.asarray([tuple(map(float, p)) for p in episode.reference_path], dtype=np.float64),
        np.asarray(distances, dtype=np.float64),
        bool(called_stop),
        steps=len(path) - 1,
        **kwargs,
    )
    values = dataclasses.asdict(m) if dataclasses.is_dataclass(m) else dict(m)
    return {
        k: (float(v) if isinstance(v, (int, float, np.floating, np.integer)) else v)
        for k, v in values.items()
    }


def _position(env: Any) -> list[float]:
    return [round(float(c), 4) for c in np.asarray(env.position, dtype=np.float64).reshape(3)]


def filter_summary(frame_stats: list[Any]) -> dict[str, Any] | None:
    """One episode of FlowDec :class:`~flowdec.filter.FrameStats`: how often the temporal pass
    (c3) ran and was fused, the mean eq. 12 distance w of the c1 output, on how many frames
    the veil correction (:mod:`flowdec.veil`) applied at all, and the input blend's mean
    weights (:mod:`flowdec.input_blend`; None when it was off)."""
    if not frame_stats:
        return None
    ws = [s.w for s in frame_stats if getattr(s, "w", None) is not None]
    blends = [s.blend_weights for s in frame_stats if getattr(s, "blend_weights", None)]
    return {
        "frames": len(frame_stats),
        "c3_ran": sum(bool(getattr(s, "c3_ran", False)) for s in frame_stats),
        "fused": sum(bool(getattr(s, "fused", False)) for s in frame_stats),
        "w_mean": float(np.mean(ws)) if ws else None,
        "veiled": sum(float(getattr(s, "veil_gate", 0.0)) > 0.0 for s in frame_stats),
        "blend_mean": [round(float(x), 4) for x in np.mean(blends, axis=0)] if blends else None,
    }


def run_unit(unit: Unit, ctx: RunContext, save_frames: bool = False) -> dict[str, Any]:
    """Run ``unit`` and return its result record (JSON-ready)."""
    ctx.setup()
    config, env = ctx.config, ctx.env
    arm = unit.arm
    episode = ctx.episodes[unit.episode_index]
    if (str(episode.scene_id), str(episode.episode_id)) != (unit.scene_id, unit.episode_id):
        raise EpisodeError(f"{unit.key}: episode list changed (index {unit.episode_index})")
    agent = ctx.get_agent()
    probe = ctx.probe
    schedule = corruption_schedule(config, unit)
    probed: ProbedDecorruptor | None = None
    frame_log = None  # a decorruptor's per-frame stats (FlowDec's pop_history), if it keeps them
    if arm.decorruptor == UNWRAPPED:
        actor = agent
    else:
        decorruptor = ctx.get_decorruptor(arm.decorruptor)
        frame_log = getattr(decorruptor, "pop_history", None)
        if frame_log is not None:
            frame_log()  # drop what earlier episodes left
        probed = ProbedDecorruptor(decorruptor, probe, seed=decorruptor_seed(unit))
        actor = wrap_agent(agent, probed, config.turn_unit)
    if hasattr(agent, "seed") and callable(agent.seed):
        agent.seed(agent_seed(unit))
    actor.reset()
    counter_start = _counter(actor)

    obs = env.reset(episode)
    distances = [float(env.geodesic_distance())]
    path = [_position(env)]
    agent_stats = ComponentStats()
    unparsable = 0
    warp_values: list[float] = []
    warp_empty = 0
    with_warp = config.warp_error and (
        config.warp_episodes is None or unit.episode_index < config.warp_episodes
    )
    K = np.asarray(env.intrinsics, dtype=np.float64) if with_warp else None
    prev_obs: dict | None = None
    prev_seen: np.ndarray | None = None
    kept: dict[str, list[np.ndarray]] = {"clean": [], "corrupted": [], "seen": []}
    actions: list[int] = []
    step = 0
    while not env.episode_over:
        rgb = obs["rgb"] if schedule is None else schedule(obs["rgb"], step)
        agent_obs = {"rgb": rgb, "instruction": dict(obs["instruction"])}
        n_before = len(probed.outputs) if probed else 0
        if probed:
            probed.pre_call_peak = None
            probed.elapsed_in_call_ms = 0.0
        probe.start()
        start = now_ms()
        out = actor.act(agent_obs, {"step": step}, unit.episode_id)
        elapsed = now_ms() - start
        post = probe.stop()
        if probed:
            elapsed -= probed.elapsed_in_call_ms
            peaks = [p for p in (probed.pre_call_peak, post) if p is not None]
            post = max(peaks) if peaks else None
            if len(probed.outputs) != n_before + 1:
                raise EpisodeError(
                    f"{unit.key}: the adapter called the decorruptor "
                    f"{len(probed.outputs) - n_before} times on one act()"
                )
            seen = probed.outputs[-1]
        else:
            seen = rgb
        agent_stats.add(max(0.0, elapsed), post)
        unparsable += int(isinstance(out, dict) and _unparsable(out))
        action = _action_from(out, config.turn_unit, unit)
        actions.append(action.habitat_id)
        if K is not None and prev_obs is not None:
            value = _warp_pair(prev_seen, seen, prev_obs, obs, K)
            if math.isfinite(value):
                warp_values.append(value)
            else:
                warp_empty += 1  # no pixel in common (e.g. facing a wall): nothing to compare
        if save_frames:
            kept["clean"].append(obs["rgb"].copy())
            kept["corrupted"].append(np.asarray(rgb).copy())
            kept["seen"].append(np.asarray(seen).copy())
        if K is not None:
            prev_obs, prev_seen = obs, seen
        obs = env.step(action)
        distances.append(float(env.geodesic_distance()))
        path.append(_position(env))
        step += 1

    counter_end = _counter(actor)
    if counter_start is not None and counter_end is not None and unparsable == 0:
        unparsable = counter_end - counter_start
    metrics = _metrics(path, episode, distances, bool(env.called_stop), config)
    record: dict[str, Any] = {
        "arm": arm.key,
        "scene_id": unit.scene_id,
        "episode_id": unit.episode_id,
        "episode_index": unit.episode_index,
        "agent": arm.agent,
        "decorruptor": arm.decorruptor,
        "corruption": arm.corruption,
        "severity": arm.severity,
        "seed": arm.seed,
        "corruption_seed": corruption_seed(unit) if schedule is not None else None,
        "corruption_schedule": schedule.to_list() if schedule is not None else [],
        "agent_seed": agent_seed(unit),
        "decorruptor_seed": decorruptor_seed(unit) if probed else None,
        "metrics": metrics,
        "frames": step,
        "unparsable": int(unparsable),
        "decorruptor_failures": probed.failures if probed else 0,
        "decorruptor_checkpoints": ctx.loaded_checkpoints.get(arm.decorruptor, {}),
        "warp_error": (float(np.mean(warp_values)) if warp_values else None),
        "warp_pairs": len(warp_values),
        "warp_pairs_without_overlap": warp_empty,
        "actions": actions,
        "path": path,
        "reference_path": [[round(float(c), 4) for c in p] for p in episode.reference_path],
        **agent_stats.summary("agent"),
        **(
            probed.stats.summary("decorruptor")
            if probed
            else ComponentStats().summary("decorruptor")
        ),
        "memory_probe": probe.backend,
        "filter": filter_summary(frame_log()) if frame_log is not None else None,
    }
    if save_frames and ctx.run_dir is not None and step:
        save_strip(ctx.run_dir, unit, kept)
        record["frames_file"] = str(strip_path(ctx.run_dir, unit).relative_to(ctx.run_dir))
    _check_finite(record, unit)
    return record


def _check_finite(record: dict[str, Any], unit: Unit) -> None:
    """A NaN metric is a bug in a component: fail the episode loudly rather than record it."""
    bad = [k for k, v in record["metrics"].items() if isinstance(v, float) and not math.isfinite(v)]
    if record["warp_error"] is not None and not math.isfinite(record["warp_error"]):
        bad.append("warp_error")
    if bad:
        raise EpisodeError(f"{unit.key}: non-finite values for {bad}")


def strip_path(run_dir: Path, unit: Unit) -> Path:
    name = safe_name(f"{unit.arm.key}__{unit.scene_id}__{unit.episode_id}") + ".npz"
    return Path(run_dir) / "frames" / name


def save_strip(run_dir: Path, unit: Unit, kept: dict[str, list[np.ndarray]]) -> None:
    """Keep up to :data:`STRIP_FRAMES` evenly spaced (clean, corrupted, seen) frames."""
    idx = _strip_indices(len(kept["seen"]))
    path = strip_path(run_dir, unit)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        path,
        steps=np.asarray(idx, dtype=np.int64),
        **{k: np.stack([v[i] for i in idx]) for k, v in kept.items()},
    )
