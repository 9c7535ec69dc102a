"""The harness with the LM agent (policies.lm_agent): checkpoint loading, seeding, counts."""

from __future__ import annotations

import json

import pytest
from test_harness_fakes import FakeEnv
from test_harness_run import comparable, fake_config

from evaluation.harness.agents import build_agent
from evaluation.harness.results import ResultStore
from evaluation.harness.shard import run_eval
from flowdec.errors import FlowDecError


def test_missing_lm_agent_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises((FlowDecError, OSError), match="safetensors|checkpoint|exist"):
        build_agent("lm-agent", FakeEnv(), 15, 0, {"checkpoint": str(tmp_path / "nothing")})


def test_lm_agent_from_a_checkpoint_runs_and_counts_parse_failures(tmp_path):
    from test_harness_fakes import save_tiny_lm_agent

    save_tiny_lm_agent(tmp_path / "lm")
    cfg = fake_config(
        agent="lm-agent",
        agent_kwargs={"checkpoint": str(tmp_path / "lm"), "device": "cpu"},
        decorruptors=("none", "identity"),
        corruptions=("clean",),
        clean_num_episodes=2,
        max_steps=6,
    )
    run_eval(cfg, tmp_path / "run", progress=False)
    records = comparable(ResultStore(tmp_path / "run").records())
    assert len(records) == 4
    by = {(r["decorruptor"], r["episode_id"]): r for r in records.values()}
    for ep in ("100", "101"):
        a, b = by[("none", ep)], by[("identity", ep)]
        assert a["actions"] == b["actions"] and a["unparsable"] == b["unparsable"]
    # free decoding of an untrained model: its answers do not parse, and the harness says so
    assert sum(r["unparsable"] for r in records.values()) > 0
    manifest = json.loads((tmp_path / "run" / "manifest.json").read_text())
    assert any(k.endswith("model.safetensors") for k in manifest["checkpoints"])
