"""Paired decision fidelity: every arm replayed along the clean agent's own trajectory.

A closed-loop success rate mixes two things: how well a decorruptor restores frames, and how
sensitive a chaotic agent is to *any* change (one different action and the episode goes
elsewhere). The replay removes the second. Per episode:

1. **Reference.** The agent runs the episode on clean frames, closed loop, exactly as the clean
   unwrapped arm of ``flowdec eval`` does (same seeds, same step cap): its executed actions fix the
   trajectory, and at every step its *fresh decision* (what it would answer from its history
   now: first atomic action, command, and the probability of every valid command) is kept.
2. **Arms.** Each (decorruptor, corruption) arm is replayed along that same trajectory
   (teacher forcing): at step t it gets that step's clean frame, corrupted with the run's seeded
   draw for frame t (the closed loop's own), then decorrupted by the arm's decorruptor, which is
   given its own frame history and the true atomic action that led to the frame; the agent
   observes the result (its own history of those frames) and decides, queue untouched.
3. **Scores per episode** (means over the replayed steps): ``agreement`` (the arm's first atomic
   action equals the reference's), ``command_agreement`` (the whole command), ``tv`` and
   ``action_tv`` (total variation between the arm's and the reference's distributions over
   commands and over first actions), ``kl`` (KL(reference || arm) over commands), ``psnr`` of
   the frames the agent saw against the clean frames, and the warp error of consecutive seen
   frames with the exact flow of the clean frames: every arm is scored on identical frames and
   identical motion, so the comparison is paired frame by frame.

The agent must expose a decision probe: ``observe(observations)`` (append a frame, decide
nothing) and ``decide() -> {"action": int, "command": str, "probs": array | None,
"action_probs": array | None}`` (``policies.lm_agent.LMNavAgent`` does).

A decorruptor that fails on a frame fails open, as the closed loop's adapter does: the agent sees
the corrupted frame, the record counts it (``decorruptor_failures``), and the decorruptor's stream
starts anew (its temporal link is broken). A record also keeps the arm's decided first action per
step (``actions``) and, for a decorruptor that logs per-frame stats (FlowDec's ``pop_history``),
their summary (``filter``: c3 runs, fusions, mean w, as in the closed loop's records).

**Batched streams** (``batch_streams`` K > 1, ``flowdec eval --batch-streams K``): the frames of
every arm are known before its replay, so up to K units of one batching decorruptor arm
(:class:`flowdec.decorruptor.MultiStreamDecorruptor`: FlowDec, Dec-DPM) are cleaned in lockstep,
one ``decorrupt_batch`` call per step for all of them (:mod:`evaluation.harness.lockstep`), and
then each unit's agent is replayed on its own cleaned frames, alone, as with K = 1. Each unit's
stream keeps its own decorruptor seed (``reset_streams(ids, seeds)``), so a batch may hold units of
several episodes (their references are held together: K episodes at most); a seeded decorruptor
without seeds per stream batches only units of one seed (one episode). The records are the same
within one uint8 level of the frames; timings are each call's time split over its rows. K is a
setting of how the replay runs, like the number of workers, not of what it measures: it is
recorded per invocation in the manifest (``invocations[i].batch_streams``) and in each record
(``decorruptor_batch``), and a resumed replay may use another K.

Results go to ``<run>/fidelity/`` (its own ``manifest.json`` and ``results/part-*.jsonl``, one
line per (arm, episode), resumable), beside the closed-loop run's records.
"""

from __future__ import annotations

import logging
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from evaluation.harness.config import CLEAN, UNWRAPPED, EvalConfig
from evaluation.harness.lockstep import (
    Cleaned,
    FrameSequence,
    batch_key,
    can_batch,
    clean_in_lockstep,
    one_seed_per_instance,
    plan_batches,
    reset_decorruptor,
)
from evaluation.harness.manifest import (
    MANIFEST,
    build_manifest,
    read_manifest,
    write_or_check_manifest,
)
from evaluation.harness.probes import now_ms
from evaluation.harness.results import ResultStore
from evaluation.harness.runner import RunContext, corruption_schedule, filter_summary
from evaluation.harness.shard import RunSummary
from evaluation.harness.units import Unit, agent_seed, decorruptor_seed, plan_units
from flowdec.actions import AtomicAction
from flowdec.checkpoint import write_json
from flowdec.decorruptor import SINGLE_STREAM, Decorruptor, MultiStreamDecorruptor
from flowdec.errors import ConfigError, FlowDecError

logger = logging.getLogger("evaluation.harness.fidelity")

#: The replay's subfolder of a run folder.
FIDELITY_DIR = "fidelity"
#: Per-frame PSNR cap (dB): a frame equal to the clean one would be infinite.
PSNR_CAP_DB = 100.0
#: Probabilities are clipped here before the KL divergence's logarithm.
KL_EPS = 1e-12
#: The replay's metrics: (record metric, report name).
FIDELITY_METRICS: tuple[tuple[str, str], ...] = (
    ("agreement", "Decision fidelity"),
    ("command_agreement", "Command fidelity"),
    ("tv", "TV"),
    ("psnr", "PSNR"),
)


class FidelityError(FlowDecError, RuntimeError):
    """The replay could not run (an agent without a decision probe, a changed trajectory)."""


def fidelity_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / FIDELITY_DIR


@dataclass(frozen=True)
class FidelityOptions:
    """Settings of the replay (saved in its manifest under ``"fidelity"``).

    Attributes:
        max_steps: replay at most the first this many steps of each clean trajectory (None:
            all). Long trajectories (an agent wandering to the 500-step cap) cost most and add
            least: their steps are correlated.
    """

    max_steps: int | None = None

    def __post_init__(self) -> None:
        if self.max_steps is not None and (
            not isinstance(self.max_steps, int) or self.max_steps < 1
        ):
            raise ConfigError(
                f"fidelity max_steps must be a positive integer, got {self.max_steps}"
            )

    def to_dict(self) -> dict[str, Any]:
        return {"max_steps": self.max_steps}


def decision_probe(agent: Any, name: str = "agent") -> Any:
    """``agent`` if it exposes ``observe`` and ``decide``; :class:`FidelityError` otherwise."""
    for method in ("observe", "decide"):
        if not callable(getattr(agent, method, None)):
            raise FidelityError(
                f"{name} ({type(agent).__name__}) has no {method}(): decision fidelity needs an "
                "agent with observe(observations) and decide() (policies.lm_agent.LMNavAgent has "
                "both); closed-loop evaluation works without them"
            )
    return agent


@dataclass
class Reference:
    """The clean agent's episode: frames, executed actions, fresh decisions, flows.

    ``rgb[t]`` is frame t (T frames); ``actions[t]`` the action executed after frame t;
    ``decisions[t]`` the fresh decision at frame t; ``decided[t]`` whether the agent consulted
    its model there (its queue was empty); ``flows[t]`` (t >= 1) the clean flow t-1 -> t with its
    mask, or None without warp error.
    """

    instruction: dict
    rgb: list[np.ndarray] = field(default_factory=list)
    actions: list[AtomicAction] = field(default_factory=list)
    decisions: list[dict] = field(default_factory=list)
    decided: list[bool] = field(default_factory=list)
    flows: list[tuple[np.ndarray, np.ndarray] | None] = field(default_factory=list)
    called_stop: bool = False


def _decisions_count(agent: Any) -> int | None:
    stats = getattr(agent, "stats", None)
    if isinstance(stats, dict) and isinstance(stats.get("decisions"), int):
        return stats["decisions"]
    return None


def _action(out: Any, turn_unit: int) -> AtomicAction:
    if not isinstance(out, dict) or "action" not in out:
        raise FidelityError(f"agent.act returned {out!r}, expected {{'action': int}}")
    return AtomicAction.from_habitat_id(int(out["action"]), turn_unit)


def clean_reference(
    ctx: RunContext, unit: Unit, with_warp: bool, max_steps: int | None
) -> Reference:
    """Run ``unit``'s episode on clean frames closed loop (as the clean unwrapped arm) and keep
    what the replay needs; at most ``max_steps`` steps are kept (the episode runs on to its
    end only when it is shorter)."""
    from evaluation import warp

    config, env = ctx.config, ctx.env
    episode = ctx.episodes[unit.episode_index]
    agent = decision_probe(ctx.get_agent(), config.agent)
    if hasattr(agent, "seed") and callable(agent.seed):
        agent.seed(agent_seed(unit))
    agent.reset()
    obs = env.reset(episode)
    ref = Reference(instruction=dict(obs["instruction"]))
    K = np.asarray(env.intrinsics, dtype=np.float64) if with_warp else None
    prev = None
    while not env.episode_over and (max_steps is None or len(ref.rgb) < max_steps):
        before = _decisions_count(agent)
        out = agent.act({"rgb": obs["rgb"], "instruction": dict(obs["instruction"])}, {}, None)
        after = _decisions_count(agent)
        ref.decided.append(bool(after is not None and before is not None and after > before))
        ref.decisions.append(agent.decide())
        ref.rgb.append(np.asarray(obs["rgb"]).copy())
        if K is not None and prev is not None:
            flow, mask = warp.flow_from_depth_pose(
                prev["depth"], prev["pose"], obs["pose"], K, depth_cur=obs["depth"]
            )
            ref.flows.append((flow.astype(np.float32), mask))
        else:
            ref.flows.append(None)
        if K is not None:
            prev = {"depth": obs["depth"], "pose": obs["pose"]}
        action = _action(out, config.turn_unit)
        ref.actions.append(action)
        obs = env.step(action)
    ref.called_stop = bool(getattr(env, "called_stop", False))
    return ref


def _tv(p: np.ndarray | None, q: np.ndarray | None) -> float | None:
    if p is None or q is None:
        return None
    return float(0.5 * np.abs(np.asarray(p) - np.asarray(q)).sum())


def _kl(p: np.ndarray | None, q: np.ndarray | None) -> float | None:
    if p is None or q is None:
        return None
    p = np.clip(np.asarray(p, dtype=np.float64), KL_EPS, None)
    q = np.clip(np.asarray(q, dtype=np.float64), KL_EPS, None)
    p, q = p / p.sum(), q / q.sum()
    return float(np.sum(p * np.log(p / q)))


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return PSNR_CAP_DB if mse == 0 else min(PSNR_CAP_DB, 10.0 * math.log10(255.0**2 / mse))


def _mean(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def arm_frame(ref: Reference, schedule: Any, t: int) -> np.ndarray:
    """Frame t of an arm before its decorruptor: the clean frame, corrupted by the arm's seeded
    draw for frame t (``schedule``; None for the clean condition)."""
    clean = ref.rgb[t]
    return clean if schedule is None else schedule(clean, t)


def previous_action(ref: Reference, t: int) -> AtomicAction | None:
    """The true atomic action that led to frame t (None for the first frame)."""
    return ref.actions[t - 1] if t else None


def clean_fail_open(
    decorruptor: Decorruptor, frame: np.ndarray, action: AtomicAction | None, seed: int
) -> tuple[np.ndarray, bool]:
    """``(decorrupted frame, False)``, or ``(frame, True)`` when the decorruptor raised: the
    failure is logged and the decorruptor's stream starts anew (the rule of
    :class:`flowdec.stream.MultiStreamCleaner`, so batched and single replays agree)."""
    try:
        return np.asarray(decorruptor.decorrupt(frame, action)), False
    except Exception as err:  # noqa: BLE001 -- fail-open, as the closed loop's adapter
        logger.warning("fidelity replay: passing the corrupted frame through: %r", err)
        try:
            if isinstance(decorruptor, MultiStreamDecorruptor):
                decorruptor.reset_streams([SINGLE_STREAM])
            else:
                reset_decorruptor(decorruptor, seed)
        except Exception as again:  # noqa: BLE001 -- as MultiStreamCleaner's own guard
            logger.warning("fidelity replay: restarting the stream failed too: %r", again)
        return frame, True


def replay_arm(
    ctx: RunContext, unit: Unit, ref: Reference, cleaned: Cleaned | None = None
) -> dict[str, Any]:
    """Replay ``unit``'s arm along ``ref``'s trajectory and return its record (JSON-ready).

    ``cleaned``: the unit's frames already cleaned in a batch (:mod:`evaluation.harness.
    lockstep`); None cleans them here, one decorruptor call per step."""
    from evaluation import warp

    config = ctx.config
    arm = unit.arm
    agent = decision_probe(ctx.get_agent(), config.agent)
    schedule = corruption_schedule(config, unit)
    wrapped = arm.decorruptor != UNWRAPPED
    if cleaned is not None and (not wrapped or len(cleaned.seen) != len(ref.rgb)):
        raise FidelityError(
            f"{unit.key}: {len(cleaned.seen)} cleaned frames given for a "
            f"{'wrapped' if wrapped else 'unwrapped'} arm of {len(ref.rgb)} steps"
        )
    decorruptor = None
    seed = decorruptor_seed(unit)
    log = None
    if wrapped and cleaned is None:
        decorruptor = ctx.get_decorruptor(arm.decorruptor)
        reset_decorruptor(decorruptor, seed)
        log = getattr(decorruptor, "pop_history", None)
        log = log if callable(log) else None
        if log is not None:
            log()  # what earlier units left
    if hasattr(agent, "seed") and callable(agent.seed):
        agent.seed(agent_seed(unit))
    agent.reset()
    frame_stats: list[Any] = [] if cleaned is None else list(cleaned.stats)
    failures = 0 if cleaned is None else cleaned.failures
    dec_ms = 0.0 if cleaned is None else cleaned.ms_total
    agree, cmd_agree, tvs, action_tvs, kls, psnrs, warps = [], [], [], [], [], [], []
    at_decisions: list[bool] = []
    agent_ms = 0.0
    prev_seen = None
    identical = True
    warp_empty = 0
    decided: list[int] = []
    for t, clean in enumerate(ref.rgb):
        if cleaned is not None:
            seen = cleaned.seen[t]
        else:
            seen = arm_frame(ref, schedule, t)
            if decorruptor is not None:
                start = now_ms()
                seen, failed = clean_fail_open(decorruptor, seen, previous_action(ref, t), seed)
                dec_ms += now_ms() - start
                failures += failed
                if log is not None:
                    frame_stats += log()
        seen = np.asarray(seen)
        start = now_ms()
        agent.observe({"rgb": seen, "instruction": dict(ref.instruction)})
        d = agent.decide()
        agent_ms += now_ms() - start
        r = ref.decisions[t]
        decided.append(int(d["action"]))
        agree.append(int(d["action"]) == int(r["action"]))
        cmd_agree.append(str(d["command"]) == str(r["command"]))
        if ref.decided[t]:
            at_decisions.append(agree[-1])
        tvs.append(_tv(d.get("probs"), r.get("probs")))
        action_tvs.append(_tv(d.get("action_probs"), r.get("action_probs")))
        kls.append(_kl(r.get("probs"), d.get("probs")))
        identical = identical and np.array_equal(seen, clean)
        psnrs.append(_psnr(seen, clean))
        if ref.flows[t] is not None and prev_seen is not None:
            value = warp.warp_error(prev_seen, seen, *ref.flows[t])
            if math.isfinite(value):
                warps.append(value)
            else:
                warp_empty += 1
        prev_seen = seen
    steps = len(ref.rgb)
    metrics: dict[str, float] = {
        "agreement": float(np.mean(agree)),
        "command_agreement": float(np.mean(cmd_agree)),
    }
    if at_decisions:
        metrics["decision_point_agreement"] = float(np.mean(at_decisions))
    for name, values in (("tv", tvs), ("action_tv", action_tvs), ("kl", kls)):
        value = _mean(values)
        if value is not None:
            metrics[name] = value
    # an unwrapped arm that saw exactly the clean frames has no PSNR to report; a wrapped arm
    # always has one (capped, per frame, at PSNR_CAP_DB), even where a filter handed a frame
    # back unchanged, so every episode of an arm carries the metric alike
    if wrapped or not identical:
        metrics["psnr"] = float(np.mean(psnrs))
    return {
        "kind": "fidelity",
        "arm": arm.key,
        "scene_id": unit.scene_id,
        "episode_id": unit.episode_id,
        "episode_index": unit.episode_index,
        "agent": arm.agent,
        "decorruptor": arm.decorruptor,
        "corruption": arm.corruption,
        "severity": arm.severity,
        "seed": arm.seed,
        "agent_seed": agent_seed(unit),
        "decorruptor_seed": seed if wrapped else None,
        "metrics": metrics,
        "steps": steps,
        "decision_points": len(at_decisions),
        "agree_steps": "".join("1" if a else "0" for a in agree),
        "actions": decided,
        "warp_error": _mean(warps),
        "warp_pairs": len(warps),
        "warp_pairs_without_overlap": warp_empty,
        "frames": steps,
        "agent_calls": steps,
        "agent_ms_total": agent_ms,
        "decorruptor_calls": steps if wrapped else 0,
        "decorruptor_ms_total": dec_ms,
        "decorruptor_failures": failures,
        "decorruptor_batch": (cleaned.batch if cleaned is not None else 1) if wrapped else None,
        "filter": filter_summary(frame_stats),
        "reference_actions": [a.habitat_id for a in ref.actions],
        "reference_called_stop": ref.called_stop,
    }


def _with_warp(config: EvalConfig, unit: Unit) -> bool:
    return config.warp_error and (
        config.warp_episodes is None or unit.episode_index < config.warp_episodes
    )


def check_batch_streams(batch_streams: Any) -> int:
    """``batch_streams`` as a positive int; :class:`ConfigError` otherwise."""
    if not isinstance(batch_streams, int) or isinstance(batch_streams, bool) or batch_streams < 1:
        raise ConfigError(f"batch_streams must be a positive integer, got {batch_streams!r}")
    return batch_streams


def _batch_key(ctx: RunContext, unit: Unit) -> Any:
    """Which batch ``unit`` may join (None: it runs alone); see :func:`lockstep.batch_key`."""
    if unit.arm.decorruptor == UNWRAPPED:
        return None
    decorruptor = ctx.get_decorruptor(unit.arm.decorruptor)
    if not can_batch(decorruptor):
        return None
    return batch_key(decorruptor, unit, decorruptor_seed(unit))


def _episodes_per_window(ctx: RunContext, units: list[Unit], batch_streams: int) -> int:
    """How many episodes' references are held at once: 1, unless a batching decorruptor can fill
    its batches across episodes (seeds of its own per stream, or no seed: then
    ``batch_streams``)."""
    if batch_streams <= 1:
        return 1
    for name in dict.fromkeys(u.arm.decorruptor for u in units if u.arm.decorruptor != UNWRAPPED):
        decorruptor = ctx.get_decorruptor(name)
        if can_batch(decorruptor) and not one_seed_per_instance(decorruptor):
            return batch_streams
    return 1


def clean_batch(ctx: RunContext, batch: list[Unit], refs: dict[int, Reference]) -> list[Cleaned]:
    """The frames of ``batch`` (units of one batching arm and seed) cleaned in lockstep."""
    decorruptor = ctx.get_decorruptor(batch[0].arm.decorruptor)
    sequences = []
    for unit in batch:
        ref = refs[unit.episode_index]
        schedule = corruption_schedule(ctx.config, unit)
        sequences.append(
            FrameSequence(
                len(ref.rgb),
                frame=lambda t, ref=ref, schedule=schedule: arm_frame(ref, schedule, t),
                action=lambda t, ref=ref: previous_action(ref, t),
            )
        )
    return clean_in_lockstep(decorruptor, sequences, [decorruptor_seed(u) for u in batch])


def replay_units(
    config: EvalConfig,
    run_dir: Path,
    unit_keys: list[tuple[str, str, str]],
    part: str,
    options: FidelityOptions,
    progress: bool = True,
    position: int = 0,
    context: RunContext | None = None,
    episodes: list[Any] | None = None,
    batch_streams: int = 1,
) -> int:
    """Worker entry point: replay the given units, one clean reference per episode, appending
    each arm's record to ``fidelity/results/part-<part>.jsonl`` as it finishes; with
    ``batch_streams`` > 1, up to that many units of one batching arm are cleaned together
    (module docstring)."""
    batch_streams = check_batch_streams(batch_streams)
    if config.torch_threads is not None:
        import torch

        torch.set_num_threads(config.torch_threads)
    ctx = context or RunContext(config, episodes=episodes)
    ctx.setup()
    wanted = set(unit_keys)
    units = [u for u in plan_units(config, ctx.episodes) if u.key in wanted]
    by_episode: dict[int, list[Unit]] = {}
    for u in units:
        by_episode.setdefault(u.episode_index, []).append(u)
    groups = list(by_episode.values())
    store = ResultStore(fidelity_dir(run_dir))
    bar = tqdm(total=len(units), desc=f"fidelity {part}", position=position, disable=not progress)
    try:
        window = _episodes_per_window(ctx, units, batch_streams)
        for first in range(0, len(groups), window):
            chunk = groups[first : first + window]
            refs = {
                g[0].episode_index: clean_reference(
                    ctx, g[0], any(_with_warp(config, u) for u in g), options.max_steps
                )
                for g in chunk
            }
            todo = [u for g in chunk for u in g]
            key = (lambda u: _batch_key(ctx, u)) if batch_streams > 1 else (lambda u: None)
            for batch in plan_batches(todo, batch_streams, key):
                bar.set_postfix_str(
                    f"{batch[0].arm.decorruptor}/{batch[0].arm.corruption}"
                    + (f" +{len(batch) - 1}" if len(batch) > 1 else "")
                )
                for record in _replay_batch(ctx, batch, refs):
                    store.append(record, part=part)
                    bar.update(1)
    finally:
        bar.close()
        if context is None:
            ctx.close()
    return len(units)


def _replay_batch(ctx: RunContext, batch: list[Unit], refs: dict[int, Reference]) -> Any:
    """Yield the record of each unit of ``batch`` (cleaned together when it holds more
    than one); an error that is no FlowDecError becomes a :class:`FidelityError` naming it."""
    unit = batch[0]
    try:
        cleaned: list[Cleaned | None] = [None]
        if len(batch) > 1:
            cleaned = clean_batch(ctx, batch, refs)
        for unit, done in zip(batch, cleaned, strict=True):
            yield replay_arm(ctx, unit, refs[unit.episode_index], done)
    except FlowDecError:
        raise
    except Exception as err:
        what = unit.key if len(batch) == 1 else f"{unit.key} (in a batch of {len(batch)})"
        raise FidelityError(
            f"replay of {what} failed: {type(err).__name__}: {err} (finished replays are "
            "kept; rerun the same command to resume)"
        ) from err


def shard_by_episode(units: list[Unit], workers: int) -> list[list[Unit]]:
    """Disjoint shards, every arm of one episode in the same shard (one reference each)."""
    episodes = sorted({u.episode_index for u in units})
    owner = {e: i % workers for i, e in enumerate(episodes)}
    shards: list[list[Unit]] = [[] for _ in range(workers)]
    for u in units:
        shards[owner[u.episode_index]].append(u)
    return [s for s in shards if s]


def run_fidelity(
    config: EvalConfig,
    run_dir: str | Path,
    options: FidelityOptions | None = None,
    workers: int = 1,
    progress: bool = True,
    context: RunContext | None = None,
    batch_streams: int = 1,
) -> RunSummary:
    """Replay (or resume) every arm and episode of ``config`` into ``run_dir/fidelity``.

    ``batch_streams``: clean up to this many units of one batching decorruptor arm together
    (module docstring); recorded in the manifest's invocation, free to change on a resume."""
    options = options or FidelityOptions()
    batch_streams = check_batch_streams(batch_streams)
    run_dir = Path(run_dir)
    folder = fidelity_dir(run_dir)
    start = time.perf_counter()
    own = context is None
    ctx = (context or RunContext(config)).setup()
    episodes = ctx.episodes
    units = plan_units(config, episodes)
    try:
        decision_probe(ctx.get_agent(), config.agent)  # refuse before writing anything
    except FidelityError:
        if own:
            ctx.close()
        raise
    manifest = build_manifest(config, episodes, units) | {"fidelity": options.to_dict()}
    if (folder / "manifest.json").exists():
        old = read_manifest(folder).get("fidelity")
        if old != options.to_dict():
            raise ConfigError(
                f"{folder} was replayed with {old}, not {options.to_dict()}; use a new folder"
            )
    written = write_or_check_manifest(folder, manifest, workers=workers)
    written["invocations"][-1]["batch_streams"] = batch_streams
    write_json(folder / MANIFEST, written, indent=1)
    finished = ResultStore(folder).finished_keys()
    todo = [u for u in units if u.key not in finished]
    tag = time.strftime("%Y%m%dT%H%M%S") + f"-{os.getpid()}"
    if not todo:
        ran = 0
        if own:
            ctx.close()
    elif workers <= 1:
        keys = [u.key for u in todo]
        try:
            ran = replay_units(
                config, run_dir, keys, f"{tag}-0", options, progress, 0, ctx, None, batch_streams
            )
        finally:
            if own:
                ctx.close()
    else:
        if own:
            ctx.close()
        shards = shard_by_episode(todo, workers)
        with ProcessPoolExecutor(len(shards), mp_context=get_context("spawn")) as pool:
            futures = [
                pool.submit(
                    replay_units,
                    config,
                    run_dir,
                    [u.key for u in s],
                    f"{tag}-{i}",
                    options,
                    progress,
                    i,
                    None,
                    episodes,
                    batch_streams,
                )
                for i, s in enumerate(shards)
            ]
            ran = sum(f.result() for f in futures)
    return RunSummary(folder, len(units), len(units) - len(todo), ran, time.perf_counter() - start)


def has_fidelity(run_dir: str | Path) -> bool:
    return (fidelity_dir(run_dir) / "manifest.json").is_file()


def load_fidelity(run_dir: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The replay's manifest and records, checked complete (missing, duplicated or non-finite
    replays are errors, as for the closed loop)."""
    from evaluation.harness.aggregate import check_records

    folder = fidelity_dir(run_dir)
    manifest = read_manifest(folder)
    records = ResultStore(folder).records()
    check_records(records, [tuple(k) for k in manifest["units"]])
    return manifest, records


def clean_condition_present(records: list[dict[str, Any]]) -> bool:
    return any(r["corruption"] == CLEAN for r in records)
