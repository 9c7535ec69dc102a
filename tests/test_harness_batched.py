"""Batched streams in the decision-fidelity replay (issue 21, item 3: the harness's workers).

Several units of one batching decorruptor arm are cleaned in lockstep, one ``decorrupt_batch``
call per step, then each unit's agent is replayed alone on its own frames. The records of a
batched replay must equal the unbatched replay's (timings aside) for any batch size, including
one that does not divide the units, with episodes of different lengths, and with rows that fail
(fail-open, counted in their own unit's record only). Fakes here: a batching decorruptor with a
temporal state per stream that logs its calls (with and without a seed), and an agent that stops
after an episode-dependent number of steps; a tiny random FlowDec for the real code path.
"""

from __future__ import annotations

import zlib
from types import SimpleNamespace

import numpy as np
import pytest
from test_fidelity import ProbeAgent

from evaluation.harness.config import EvalConfig
from evaluation.harness.fidelity import (
    check_batch_streams,
    fidelity_dir,
    load_fidelity,
    run_fidelity,
)
from evaluation.harness.lockstep import FrameSequence, clean_in_lockstep, plan_batches
from evaluation.harness.manifest import read_manifest
from evaluation.harness.runner import RunContext
from evaluation.harness.units import Arm, Unit
from flowdec.actions import AtomicAction
from flowdec.decorruptor import MultiStreamDecorruptor
from flowdec.errors import ConfigError

COUNTING = "test_harness_batched:CountingBatch"
SEEDED = "test_harness_batched:SeededCountingBatch"
OWN_SEEDS = "test_harness_batched:OwnSeedsCountingBatch"
TINY_FLOWDEC = "test_batched_streams:tiny_flowdec"
#: record fields that are timings or say how the replay ran, not what it measured
HOW_IT_RAN = ("agent_ms_total", "decorruptor_ms_total", "decorruptor_batch")


# --- fakes ---------------------------------------------------------------------------------


class CountingBatch(MultiStreamDecorruptor):
    """Batching fake: row = 3/4 of the frame plus a bump from its stream's frame count and the
    action, so a row depends on its own stream's past only. No seed. ``log`` holds
    ``("reset", [])``, ``("call", ids)`` and ``("failed", ids)`` in order. With ``fail_mod``, a row
    whose stream has seen a frame fails when the crc32 of its frame is a multiple of it (the
    whole call raises before any state changes, as the interface requires)."""

    name = "counting-batch"

    def __init__(self, device: str = "cpu", fail_mod: int = 0):
        self.fail_mod = fail_mod
        self.counts: dict = {}
        self.log: list[tuple] = []
        self.extra = 0

    def reset(self) -> None:
        self.counts.clear()
        self.log.append(("reset", []))

    def reset_streams(self, stream_ids) -> None:
        for s in stream_ids:
            self.counts.pop(s, None)

    def end_stream(self, stream_id) -> bool:
        return self.counts.pop(stream_id, None) is not None

    def _fails(self, frame: np.ndarray, stream) -> bool:
        return bool(
            self.fail_mod
            and self.counts.get(stream, 0) >= 1
            and zlib.crc32(frame.tobytes()) % self.fail_mod == 0
        )

    def _decorrupt_batch(self, frames, actions, stream_ids):
        if any(self._fails(f, s) for f, s in zip(frames, stream_ids, strict=True)):
            self.log.append(("failed", list(stream_ids)))
            raise RuntimeError("a bad row")
        self.log.append(("call", list(stream_ids)))
        out = []
        for f, a, s in zip(frames, actions, stream_ids, strict=True):
            n = self.counts.get(s, 0)
            bump = 5 * n + (0 if a is None else 2 * a.habitat_id) + self.extra
            out.append(((f.astype(np.int32) * 3) // 4 + bump).clip(0, 255).astype(np.uint8))
        for s in stream_ids:
            self.counts[s] = self.counts.get(s, 0) + 1
        return np.stack(out)


class SeededCountingBatch(CountingBatch):
    """The same with a seed in its output: rows of two seeds in one batch would show."""

    name = "seeded-counting-batch"

    def reset(self, seed: int | None = None) -> None:
        self.extra = 0 if seed is None else seed % 7
        super().reset()


class OwnSeedsCountingBatch(CountingBatch):
    """The same with seeds per stream (``reset_streams(ids, seeds)``, as FlowDec and Dec-DPM):
    a row's bump is its stream's own seed, else the episode seed, as a decorruptor of its own
    reset to that seed would give."""

    name = "own-seeds-counting-batch"

    def reset(self, seed: int | None = None) -> None:
        self.seed = 0 if seed is None else seed
        self.forget_stream_seeds()
        super().reset()

    def reset_streams(self, stream_ids, seeds=None) -> None:
        MultiStreamDecorruptor.reset_streams(self, stream_ids, seeds)
        super().reset_streams(stream_ids)

    def end_stream(self, stream_id) -> bool:
        MultiStreamDecorruptor.end_stream(self, stream_id)
        return super().end_stream(stream_id)

    def _decorrupt_batch(self, frames, actions, stream_ids):
        out = []
        for row, s in enumerate(stream_ids):  # one row at a time, each with its own seed
            self.extra = self.stream_seed(s, self.seed) % 7
            out.append(super()._decorrupt_batch(frames[row : row + 1], [actions[row]], [s]))
        self.log[-len(stream_ids) :] = [("call", list(stream_ids))]
        return np.concatenate(out)


class StoppingProbeAgent(ProbeAgent):
    """The fidelity tests' probe agent, stopping after 4 + (the instruction's last digit) steps:
    episodes of different lengths."""

    def reset(self) -> None:
        super().reset()
        self.steps = 0

    def act(self, observations: dict, info=None, episode_id=None) -> dict:
        self.steps += 1
        out = super().act(observations, info, episode_id)
        limit = 4 + int(observations["instruction"]["text"][-1])
        return {"action": 0} if self.steps >= limit else out


def stopping_agent(env, turn_unit: int = 15, seed: int = 0) -> StoppingProbeAgent:
    return StoppingProbeAgent(turn_unit, seed)


# --- helpers -------------------------------------------------------------------------------


def config(**changes) -> EvalConfig:
    base = dict(
        agent="test_harness_batched:stopping_agent",
        decorruptors=("none", COUNTING, SEEDED, OWN_SEEDS),
        corruptions=("clean", "gaussian_noise", "fog", "contrast"),
        severities=(3,),
        num_episodes=3,
        clean_num_episodes=4,
        episode_source="test_harness_fakes:fake_episodes",
        env="test_harness_fakes:FakeEnv",
        frame_size=16,
        max_steps=12,
    )
    return EvalConfig(**(base | changes))


def replay(cfg: EvalConfig, folder, k: int) -> tuple[dict, RunContext]:
    """Records by (arm, scene, episode), and the context (its decorruptors)."""
    ctx = RunContext(cfg)
    try:
        run_fidelity(cfg, folder, progress=False, context=ctx, batch_streams=k)
    finally:
        ctx.close()
    _, records = load_fidelity(folder)
    return {(r["arm"], r["scene_id"], r["episode_id"]): r for r in records}, ctx


def what_it_measured(record: dict) -> dict:
    return {k: v for k, v in record.items() if k not in HOW_IT_RAN}


def segments(log: list[tuple]) -> list[list[tuple]]:
    """A decorruptor's log cut at each reset: one segment per batch (or single unit)."""
    out: list[list[tuple]] = []
    for entry in log:
        if entry[0] == "reset":
            out.append([])
        else:
            out[-1].append(entry)
    return [s for s in out if s]


def spy_frames(monkeypatch) -> dict:
    """Record, per unit, the frames its agent observes (through the replay's own calls)."""
    import evaluation.harness.fidelity as fidelity

    seen: dict = {}
    real = fidelity.replay_arm

    def spy(ctx, unit, ref, cleaned=None):
        agent = ctx.get_agent()
        frames: list = []
        observe = agent.observe
        agent.observe = lambda obs: (frames.append(np.array(obs["rgb"])), observe(obs))[1]
        try:
            return real(ctx, unit, ref, cleaned)
        finally:
            del agent.observe
            seen[unit.key] = frames

    monkeypatch.setattr(fidelity, "replay_arm", spy)
    return seen


# --- the lockstep pieces -------------------------------------------------------------------


def unit(decorruptor: str, corruption: str, episode: int) -> Unit:
    return Unit(Arm("a", decorruptor, corruption, 3, 0), "s", str(episode), episode)


def test_plan_batches_fills_batches_by_key_in_order_and_keeps_loners_alone():
    units = [unit(d, c, e) for e in range(2) for c in ("x", "y", "z") for d in ("none", "f")]
    key = {"none": lambda u: None, "f": lambda u: ("f", u.episode_index)}
    batches = plan_batches(units, 2, lambda u: key[u.arm.decorruptor](u))
    shape = [[(u.arm.decorruptor, u.arm.corruption, u.episode_index) for u in b] for b in batches]
    assert shape == [
        [("none", "x", 0)],
        [("f", "x", 0), ("f", "y", 0)],
        [("none", "y", 0)],
        [("none", "z", 0)],
        [("f", "z", 0)],  # 3 units of episode 0 in batches of 2: the last one alone
        [("none", "x", 1)],
        [("f", "x", 1), ("f", "y", 1)],
        [("none", "y", 1)],
        [("none", "z", 1)],
        [("f", "z", 1)],
    ]
    assert sorted(u.key for b in batches for u in b) == sorted(u.key for u in units)
    assert plan_batches(units, 1, lambda u: ("f",)) == [[u] for u in units]
    with pytest.raises(ConfigError, match="positive"):
        plan_batches(units, 0, lambda u: None)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ConfigError, match="batch_streams"):
            check_batch_streams(bad)


def test_lockstep_makes_one_call_per_step_and_sequences_of_any_length_drop_out():
    rng = np.random.default_rng(0)
    lengths = [5, 2, 4]
    frames = [rng.integers(0, 256, (n, 8, 8, 3), dtype=np.uint8) for n in lengths]
    acts = [[None] + [AtomicAction.FORWARD_25] * (n - 1) for n in lengths]
    sequences = [
        FrameSequence(n, frame=lambda t, f=f: f[t], action=lambda t, a=a: a[t])
        for n, f, a in zip(lengths, frames, acts, strict=True)
    ]
    dec = CountingBatch()
    out = clean_in_lockstep(dec, sequences, seeds=[0, 0, 0])
    calls = [ids for kind, ids in dec.log if kind == "call"]
    assert calls == [[0, 1, 2], [0, 1, 2], [0, 2], [0, 2], [0]]
    assert dec.counts == {}  # every stream ended after its last frame
    for i, n in enumerate(lengths):  # each row is what the stream gives alone
        alone = CountingBatch()
        want = [alone.decorrupt(frames[i][t], acts[i][t]) for t in range(n)]
        assert len(out[i].seen) == n and out[i].batch == 3 and out[i].failures == 0
        assert all(np.array_equal(a, b) for a, b in zip(out[i].seen, want, strict=True))
    with pytest.raises(ConfigError, match="one seed per instance"):
        clean_in_lockstep(SeededCountingBatch(), sequences, seeds=[1, 2, 1])
    with pytest.raises(ConfigError, match="need one seed each"):
        clean_in_lockstep(dec, sequences, seeds=[1])
    dec.config = SimpleNamespace(max_streams=2)  # FlowDec's bound on stream states
    with pytest.raises(ConfigError, match="max_streams=2"):
        clean_in_lockstep(dec, sequences, seeds=[0, 0, 0])


# --- the replay ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def unbatched(tmp_path_factory):
    folder = tmp_path_factory.mktemp("k1")
    records, ctx = replay(config(), folder, 1)
    return records, ctx


@pytest.mark.parametrize("k", [2, 3])
def test_batched_replay_gives_the_unbatched_records_with_one_call_per_step(tmp_path, k, unbatched):
    base, base_ctx = unbatched
    records, ctx = replay(config(), tmp_path, k)
    assert records.keys() == base.keys()
    for key, record in records.items():
        assert what_it_measured(record) == what_it_measured(base[key]), key
    steps = {r["steps"] for r in records.values()}
    assert len(steps) > 1  # episodes of different lengths
    # the unbatched replay: one single-stream call per frame
    for name in (COUNTING, SEEDED, OWN_SEEDS):
        assert all(len(ids) == 1 for _, ids in base_ctx.decorruptors[name].log if _ == "call")
    for name in (COUNTING, SEEDED, OWN_SEEDS):
        mine = [r for r in records.values() if r["decorruptor"] == name]
        assert max(r["decorruptor_batch"] for r in mine) == k
        batches = segments(ctx.decorruptors[name].log)
        assert len(batches) < len(mine)  # some units did share calls
        lengths = []
        for batch in batches:
            rows = [ids for _, ids in batch]
            assert len(rows[0]) <= k and all(kind == "call" for kind, _ in batch)
            # one call per step: a stream is in every call until its last frame
            for a, b in zip(rows, rows[1:], strict=False):
                assert set(b) <= set(a)
            lengths += [sum(i in r for r in rows) for i in rows[0]]
            assert len(rows) == max(lengths[-len(rows[0]) :])
        assert sorted(lengths) == sorted(r["steps"] for r in mine)

    # the decorruptor with one seed per instance never batches two episodes; with k = 3 (4 units
    # per episode) the seedless one and the one with seeds per stream fill their batches across
    # episodes, so streams of different lengths share calls and the shorter ones drop out
    def lengths_in(batch: list[tuple]) -> set[int]:
        return {sum(i in ids for _, ids in batch) for i in batch[0][1]}

    assert all(len(lengths_in(b)) == 1 for b in segments(ctx.decorruptors[SEEDED].log))
    for name in (COUNTING, OWN_SEEDS):
        mixed = [len(lengths_in(b)) > 1 for b in segments(ctx.decorruptors[name].log)]
        assert any(mixed) == (k == 3)


def test_a_failing_row_fails_open_in_its_own_record_only(tmp_path):
    failing = f"{COUNTING}#failing"
    cfg = config(
        decorruptors=(COUNTING, failing),
        decorruptor_kwargs={failing: {"fail_mod": 4}},
        num_episodes=2,
        clean_num_episodes=2,
    )
    single, _ = replay(cfg, tmp_path / "k1", 1)
    batched, ctx = replay(cfg, tmp_path / "k3", 3)
    assert batched.keys() == single.keys()
    for key, record in batched.items():
        assert what_it_measured(record) == what_it_measured(single[key]), key
    bad = [r for r in batched.values() if r["decorruptor"] == failing]
    hit = [r for r in bad if r["decorruptor_failures"]]
    spared = [r for r in bad if not r["decorruptor_failures"]]
    assert hit and spared
    assert all(r["decorruptor_failures"] == 0 for r in batched.values() if r not in bad)
    # a batch call failed with good rows in it, which were cleaned one by one
    log = ctx.decorruptors[failing].log
    failed_at = [i for i, e in enumerate(log) if e[0] == "failed" and len(e[1]) > 1]
    assert failed_at and log[failed_at[0] + 1][0] != "reset"
    # the units that never failed got exactly what the arm that never fails gives them; the
    # others saw the corrupted frame where their row failed
    by_unit = {(r["decorruptor"], r["episode_id"], r["corruption"]): r for r in batched.values()}

    def measured(r: dict) -> dict:
        return {k: v for k, v in what_it_measured(r).items() if k not in ("arm", "decorruptor")}

    for r in spared:
        assert measured(r) == measured(by_unit[(COUNTING, r["episode_id"], r["corruption"])])
    for r in hit:
        twin = by_unit[(COUNTING, r["episode_id"], r["corruption"])]
        assert r["metrics"]["psnr"] != twin["metrics"]["psnr"]


def assert_same_measures(a: dict, b: dict, key) -> None:
    """Two records of one unit: equal decisions and counts, floats within tolerances that hold
    when a frame moves by one uint8 level (PSNR 0.05 dB, others 1e-3 relative)."""
    for field in ("actions", "agree_steps", "steps", "decision_points", "reference_actions"):
        assert a[field] == b[field], (key, field)
    for field in ("decorruptor_calls", "decorruptor_failures", "warp_pairs"):
        assert a[field] == b[field], (key, field)
    assert a["metrics"].keys() == b["metrics"].keys(), key
    for name, value in a["metrics"].items():
        tol = dict(abs=0.05) if name == "psnr" else dict(rel=1e-3, abs=1e-6)
        assert value == pytest.approx(b["metrics"][name], **tol), (key, name)
    assert a["warp_error"] == pytest.approx(b["warp_error"], rel=1e-3, abs=1e-6), key
    fa, fb = a["filter"], b["filter"]
    assert (fa["frames"], fa["c3_ran"], fa["fused"]) == (fb["frames"], fb["c3_ran"], fb["fused"])
    assert fa["w_mean"] == pytest.approx(fb["w_mean"], rel=1e-4), key


def test_flowdec_batched_replay_matches_the_unbatched_one(tmp_path, monkeypatch):
    """A tiny random FlowDec (c3 on every later frame, a seed per stream): K = 1, 2 and 3 (which
    does not divide the 8 units, and makes batches of two episodes) give the same records, and
    the agents the same frames within one uint8 level."""
    import torch

    torch.set_num_threads(1)
    cfg = config(decorruptors=(TINY_FLOWDEC,), num_episodes=2, clean_num_episodes=2)
    frames = spy_frames(monkeypatch)
    runs = {}
    seen = {}
    for k in (1, 2, 3):
        runs[k], _ = replay(cfg, tmp_path / f"k{k}", k)
        seen[k] = dict(frames)
        frames.clear()
        sizes = {1: {1}, 2: {2}, 3: {3, 2}}[k]  # 2 episodes x 4 units in batches of at most k
        assert {r["decorruptor_batch"] for r in runs[k].values()} == sizes
    for key, record in runs[1].items():
        assert record["filter"]["frames"] == record["steps"] and record["filter"]["c3_ran"]
        for k in (2, 3):
            assert_same_measures(runs[k][key], record, (k, key))
    for unit_key, want in seen[1].items():
        for k in (2, 3):
            got = seen[k][unit_key]
            assert len(got) == len(want)
            worst = max(
                int(np.abs(a.astype(np.int16) - b.astype(np.int16)).max())
                for a, b in zip(got, want, strict=True)
            )
            assert worst <= 1, (k, unit_key, worst)


def test_cli_records_k_per_invocation_and_a_resume_may_change_it(tmp_path, unbatched):
    from evaluation.harness.cli import main

    cfg = config(decorruptors=("none", SEEDED))
    cfg.save(tmp_path / "cfg.json")
    out = tmp_path / "run"
    common = ["--measure", "fidelity", "--no-progress", "--out", str(out)]
    assert main(["--config", str(tmp_path / "cfg.json"), "--batch-streams", "3", *common]) == 0
    parts = sorted((fidelity_dir(out) / "results").glob("part-*.jsonl"))
    lines = parts[0].read_text().splitlines()
    parts[0].write_text("\n".join(lines[:5]) + "\n")  # as if stopped after 5 replays
    assert main(["--resume", "--batch-streams", "2", *common]) == 0
    manifest = read_manifest(fidelity_dir(out))
    assert [i["batch_streams"] for i in manifest["invocations"]] == [3, 2]
    assert "batch_streams" not in manifest["config"]
    _, records = load_fidelity(out)
    base, _ = unbatched  # the same arms replayed one unit at a time
    assert len(records) == len(lines)
    for r in records:
        want = base[(r["arm"], r["scene_id"], r["episode_id"])]
        assert what_it_measured(r) == what_it_measured(want)
    with pytest.raises(SystemExit):
        main(["--batch-streams", "0", *common])
