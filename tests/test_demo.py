"""`flowdec demo`: a smoke-sized run that falls back honestly when models are missing."""

from __future__ import annotations

import re

import pytest

from evaluation import demo


def run_demo(argv: list[str]) -> int:
    return demo.main(argv)


@pytest.fixture
def fake_world(monkeypatch):
    monkeypatch.setattr(demo, "DEMO_ENV", "test_harness_fakes:FakeEnv")
    monkeypatch.setattr(demo, "DEMO_EPISODE_SOURCE", "test_harness_fakes:fake_episodes")
    monkeypatch.setattr(
        demo, "DEMO_AGENTS", ("test_harness_fakes:missing_agent", "test_harness_fakes:fake_agent")
    )
    monkeypatch.setattr(
        demo,
        "DEMO_DECORRUPTORS",
        ("test_harness_fakes:missing_weights", "test_harness_fakes:Darken"),
    )


def test_demo_falls_back_and_says_so(fake_world, tmp_path, capsys):
    argv = [
        "--out",
        str(tmp_path),
        "--episodes",
        "2",
        "--corruptions",
        "clean,fog",
        "--frame-size",
        "16",
        "--workers",
        "1",
        "--no-progress",
    ]
    assert run_demo(argv) == 0
    out = capsys.readouterr().out
    assert "agent 'test_harness_fakes:missing_agent' is not available" in out
    assert "decorruptor 'test_harness_fakes:missing_weights' is not available" in out
    assert "FlowDec's trained weights are missing" in out
    assert "| unwrapped | SR |" in out and "Darken" in out and "Recovery" in out
    assert "no decision-fidelity replay" in out  # the fake agent has no decision probe
    assert "flowdec demo: significance: " in out
    report = re.search(r"Full report: (\S+)", out).group(1)
    text = open(report).read()
    assert "## 2. Methods x corruptions" in text
    # a second run reuses the finished episodes
    assert run_demo(argv) == 0
    assert "0 episode(s) run, 8 reused" in capsys.readouterr().out


def test_demo_on_the_real_world_smoke(tmp_path, capsys):
    """One val_unseen episode in the MiniWorld world: oracle text agent (or the LM agent when
    its checkpoint ships), unwrapped vs the classical NLM baseline, 32 px frames."""
    argv = [
        "--out",
        str(tmp_path),
        "--episodes",
        "1",
        "--corruptions",
        "clean,fog",
        "--frame-size",
        "32",
        "--max-steps",
        "12",
        "--workers",
        "1",
        "--no-progress",
        "--decorruptors",
        "nlm",
        "--fidelity-episodes",
        "1",
        "--fidelity-steps",
        "4",
    ]
    assert run_demo(argv) == 0
    out = capsys.readouterr().out
    assert "| nlm | SR |" in out and "Full report:" in out
    # the shipped LM agent has a decision probe: the paired replay and its PSNR are shown
    assert "Paired decision fidelity" in out and "| nlm | Decision fidelity |" in out
    assert "| nlm | PSNR |" in out and "flowdec demo: significance: " in out
    assert "val_unseen-near episodes" in out


def test_demo_runs_flowdec_on_onnx_runtime_only_where_it_is_installed(monkeypatch):
    import importlib.util

    real_find_spec = importlib.util.find_spec
    kwargs = demo.demo_decorruptor_kwargs()
    assert kwargs["flowdec"]["steps"] == demo.DEMO_DECORRUPTOR_KWARGS["flowdec"]["steps"]
    expected = demo.DEMO_FAST_BACKEND if real_find_spec(demo.DEMO_FAST_BACKEND) else None
    assert kwargs["flowdec"].get("backend") == expected

    def without_ort(name, *a, **kw):
        return None if name == demo.DEMO_FAST_BACKEND else real_find_spec(name, *a, **kw)

    monkeypatch.setattr(importlib.util, "find_spec", without_ort)
    assert "backend" not in demo.demo_decorruptor_kwargs()["flowdec"]
    # the module's own table is never changed by a call
    assert "backend" not in demo.DEMO_DECORRUPTOR_KWARGS["flowdec"]
