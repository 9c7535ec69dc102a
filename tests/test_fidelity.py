"""Paired decision fidelity: every arm replayed along the clean agent's own trajectory.

A fake agent with a decision probe (its action a function of the latest frame's brightness,
queued two steps at a time, so its executed actions differ from its fresh decisions) runs on the
fake env; the replay's records are checked against a direct computation by hand, and the LM
agent's probe against its own generation and a full forward pass.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_harness_fakes import FakeEnv, fake_episodes

from evaluation.harness.config import EvalConfig
from evaluation.harness.fidelity import (
    FidelityError,
    FidelityOptions,
    load_fidelity,
    run_fidelity,
)
from evaluation.harness.results import ResultStore
from flowdec.actions import AtomicAction


class ProbeAgent:
    """Decides from the latest frame's mean red level (a pattern that moves with the pose);
    executes each decision twice."""

    def __init__(self, turn_unit: int = 15, seed: int = 0):
        self.turn_unit = turn_unit
        self.stats = {"decisions": 0}
        self.reset()

    def reset(self) -> None:
        self.frames: list[np.ndarray] = []
        self.queue: list[int] = []

    @staticmethod
    def probs_of(frame: np.ndarray) -> np.ndarray:
        r = float(frame[..., 0].mean()) / 255.0
        logits = np.array([-3.0, 4 * np.sin(25 * r), 4 * np.cos(25 * r), -4 * np.sin(25 * r)])
        p = np.exp(logits - logits.max())
        return p / p.sum()

    def observe(self, observations: dict) -> None:
        self.frames.append(np.asarray(observations["rgb"]))

    def decide(self) -> dict:
        p = self.probs_of(self.frames[-1])
        a = int(np.argmax(p))
        return {"action": a, "command": f"{a}x{1 if a == 0 else 2}", "probs": p,
                "action_probs": p}  # fmt: skip

    def act(self, observations: dict, info=None, episode_id=None) -> dict:
        self.observe(observations)
        if not self.queue:
            self.stats["decisions"] += 1
            d = self.decide()
            self.queue = [d["action"]] * (1 if d["action"] == 0 else 2)
        return {"action": self.queue.pop(0)}


def probe_agent(env, turn_unit: int = 15, seed: int = 0) -> ProbeAgent:
    return ProbeAgent(turn_unit, seed)


class NoProbe:
    def reset(self) -> None:
        pass

    def act(self, observations, info=None, episode_id=None) -> dict:
        return {"action": 1}


def no_probe(env, turn_unit: int = 15, seed: int = 0) -> NoProbe:
    return NoProbe()


def config(**changes) -> EvalConfig:
    base = dict(
        agent="test_fidelity:probe_agent",
        decorruptors=("none", "test_harness_fakes:Darken", "test_harness_fakes:RecordActions"),
        corruptions=("clean", "gaussian_noise"),
        severities=(3,),
        num_episodes=2,
        clean_num_episodes=3,
        episode_source="test_harness_fakes:fake_episodes",
        env="test_harness_fakes:FakeEnv",
        frame_size=16,
        max_steps=12,
    )
    base.update(changes)
    return EvalConfig(**base)


def by_arm(records: list[dict]) -> dict:
    return {(r["decorruptor"], r["corruption"], r["episode_id"]): r for r in records}


def reference_by_hand(index: int, cfg: EvalConfig):
    """The clean agent's trajectory, frames and fresh decisions, computed here."""
    env = FakeEnv(cfg.frame_size, cfg.turn_unit, cfg.max_steps)
    ep = fake_episodes("x")[index]
    agent = ProbeAgent()
    obs = env.reset(ep)
    frames, actions, decisions = [], [], []
    while not env.episode_over:
        frames.append(obs["rgb"])
        a = agent.act(obs)["action"]
        decisions.append(agent.decide())
        actions.append(a)
        obs = env.step(AtomicAction.from_habitat_id(a, 15))
    return frames, actions, decisions


def test_replay_matches_a_direct_computation(tmp_path):
    cfg = config()
    run_fidelity(cfg, tmp_path, progress=False)
    _, records = load_fidelity(tmp_path)
    assert len(records) == 3 * (3 + 2)  # 3 arms x (3 clean + 2 corrupted episodes)
    recs = by_arm(records)
    frames, actions, decisions = reference_by_hand(0, cfg)
    ep = fake_episodes("x")[0].episode_id
    unwrapped = recs[("none", "clean", ep)]
    assert unwrapped["reference_actions"] == actions
    assert unwrapped["metrics"]["agreement"] == 1.0 and unwrapped["metrics"]["tv"] == 0.0
    assert "psnr" not in unwrapped["metrics"]  # the agent saw exactly the clean frames
    # a filter that hands clean frames back unchanged still reports PSNR (capped), so that the
    # episodes of one arm all carry it (the input blend returns some clean frames exactly)
    identity = recs[("test_harness_fakes:RecordActions", "clean", ep)]
    assert identity["metrics"]["psnr"] == 100.0
    # the decisions differ from the executed actions (queued steps): a real teacher forcing
    assert [d["action"] for d in decisions] != actions
    dark = recs[("test_harness_fakes:Darken", "clean", ep)]
    want = [
        int(np.argmax(ProbeAgent.probs_of(f // 2))) == d["action"]
        for f, d in zip(frames, decisions, strict=True)
    ]
    assert dark["metrics"]["agreement"] == pytest.approx(np.mean(want))
    assert dark["agree_steps"] == "".join("1" if w else "0" for w in want)
    tv = [
        0.5 * np.abs(ProbeAgent.probs_of(f // 2) - d["probs"]).sum()
        for f, d in zip(frames, decisions, strict=True)
    ]
    assert dark["metrics"]["tv"] == pytest.approx(np.mean(tv))
    assert dark["metrics"]["agreement"] < 1.0  # darkening changes some decisions
    mse = [np.mean((f // 2 - f.astype(float)) ** 2) for f in frames]
    assert dark["metrics"]["psnr"] == pytest.approx(
        np.mean([10 * np.log10(255**2 / m) for m in mse])
    )


def test_every_arm_replays_the_same_trajectory_with_the_true_actions(tmp_path, monkeypatch):
    from test_harness_fakes import RecordActions

    seen: list = []
    orig = RecordActions._decorrupt

    def spy(self, frame, action):
        seen.append(action)
        return orig(self, frame, action)

    monkeypatch.setattr(RecordActions, "_decorrupt", spy)
    cfg = config(decorruptors=("none", "test_harness_fakes:RecordActions"), corruptions=("fog",))
    run_fidelity(cfg, tmp_path, progress=False)
    _, records = load_fidelity(tmp_path)
    for r in records:
        assert r["steps"] == len(r["reference_actions"])
    ref = [r for r in records if r["decorruptor"] != "none"]
    expected = []
    for r in sorted(ref, key=lambda r: r["episode_index"]):
        acts = [AtomicAction.from_habitat_id(a, 15) for a in r["reference_actions"]]
        expected += [None, *acts[:-1]]
    assert seen == expected
    # identical frames and motion: the warp error of both arms comes from the same pairs
    assert {r["warp_pairs"] for r in records if r["episode_index"] == 0} == {
        records[0]["warp_pairs"]
    }


def test_resume_skips_finished_replays_and_options_cannot_change(tmp_path):
    cfg = config(corruptions=("clean",), decorruptors=("none",))
    first = run_fidelity(cfg, tmp_path, FidelityOptions(max_steps=5), progress=False)
    again = run_fidelity(cfg, tmp_path, FidelityOptions(max_steps=5), progress=False)
    assert first.ran == 3 and again.ran == 0 and again.skipped == 3
    assert len(ResultStore(tmp_path / "fidelity").records()) == 3
    assert all(r["steps"] <= 5 for r in ResultStore(tmp_path / "fidelity").records())
    with pytest.raises(Exception, match="replayed with"):
        run_fidelity(cfg, tmp_path, FidelityOptions(max_steps=7), progress=False)


def test_an_agent_without_a_decision_probe_is_refused(tmp_path):
    cfg = config(agent="test_fidelity:no_probe", corruptions=("clean",), decorruptors=("none",))
    with pytest.raises(FidelityError, match="observe"):
        run_fidelity(cfg, tmp_path, progress=False)


def test_lm_agent_probe_matches_generation_and_a_full_forward_pass():
    from policies.lm_agent import LMNavAgent

    torch.set_num_threads(1)
    agent = LMNavAgent.from_pretrained(device="cpu")
    rng = np.random.default_rng(0)
    text = {"text": "leave the wooden room and stop next to the blue ball"}
    for t in range(12):
        frame = (rng.integers(0, 255, (64, 64, 3)) // (1 + t % 3)).astype(np.uint8)
        agent.observe({"rgb": frame, "instruction": text})
        d = agent.decide()
        assert d["text"] == agent.generate_text()
        assert d["probs"].sum() == pytest.approx(1.0) and d["action_probs"].shape == (4,)
    # the cached, batched scoring against one plain forward pass per answer
    feats, step = agent._step_input()
    model = agent.model
    prefix = model.prefix_embeddings(feats, step)
    scores = []
    from policies.lm_agent.tokenizer import encode

    with torch.no_grad():
        for c in agent.commands:
            ids = tuple(encode(model.tokenizer, c.text())) + (model.eos_id,)
            emb = torch.cat([prefix, model.embed_tokens(ids)], 0)[None]
            logits = model.lm(inputs_embeds=emb).logits[0, len(prefix) - 1 : -1].double()
            logits[:, model.stop_id] -= agent.stop_margin
            logp = torch.log_softmax(logits, -1)
            scores.append(float(logp[torch.arange(len(ids)), torch.as_tensor(ids)].sum()))
    direct = np.exp(np.array(scores) - max(scores))
    np.testing.assert_allclose(agent.command_distribution(), direct / direct.sum(), atol=1e-4)


def test_cli_measures_both_and_the_report_shows_fidelity(tmp_path, capsys):
    from evaluation.harness.cli import main

    argv = [
        "--agent", "test_fidelity:probe_agent",
        "--decorruptors", "none,test_harness_fakes:Darken",
        "--corruptions", "clean,gaussian_noise",
        "--episodes", "2", "--clean-episodes", "3", "--frame-size", "16", "--max-steps", "10",
        "--config", str(tmp_path / "cfg.json"),
        "--measure", "closed-loop,fidelity", "--fidelity-steps", "8",
        "--no-progress", "--no-estimate", "--out", str(tmp_path / "run"),
    ]  # fmt: skip
    EvalConfig(
        episode_source="test_harness_fakes:fake_episodes", env="test_harness_fakes:FakeEnv"
    ).save(tmp_path / "cfg.json")
    assert main(argv) == 0
    report = (tmp_path / "run" / "report" / "report.md").read_text()
    assert "Paired decision fidelity" in report and "Decision fidelity" in report
    assert "What is and is not significant (fidelity)" in report
    # a replay alone, resumed without repeating its options
    assert (
        main(["--resume", "--measure", "fidelity", "--no-progress", "--out", str(tmp_path / "run")])
        == 0
    )
    solo = tmp_path / "solo"
    argv2 = [a if a != str(tmp_path / "run") else str(solo) for a in argv]
    argv2[argv2.index("closed-loop,fidelity")] = "fidelity"
    assert main(argv2) == 0
    text = (solo / "report" / "report.md").read_text()
    assert "decision fidelity only" in text
