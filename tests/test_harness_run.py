"""End-to-end harness runs on the fake env: resume, workers, identity == unwrapped, counting."""

from __future__ import annotations

import json

import numpy as np
import pytest

from evaluation.harness.aggregate import load_run
from evaluation.harness.config import EvalConfig
from evaluation.harness.manifest import read_manifest
from evaluation.harness.results import ResultStore
from evaluation.harness.shard import check_cover, run_eval, shard_units
from evaluation.harness.units import plan_units
from flowdec.decorruptor import DECORRUPTORS
from flowdec.errors import ConfigError

TIMING = ("_ms_total", "_ms_median", "_peak_mb")


def fake_config(**changes) -> EvalConfig:
    base = dict(
        agent="test_harness_fakes:fake_agent",
        decorruptors=("none", "identity", "test_harness_fakes:Darken"),
        corruptions=("clean", "gaussian_noise", "fog"),
        severities=(3,),
        num_episodes=3,
        clean_num_episodes=4,
        episode_source="test_harness_fakes:fake_episodes",
        env="test_harness_fakes:FakeEnv",
        frame_size=16,
        warp_error=True,
    )
    base.update(changes)
    return EvalConfig(**base)


def comparable(records: list[dict]) -> dict:
    """Records by key without timing, memory and file fields (they differ run to run)."""
    out = {}
    for r in records:
        r = {k: v for k, v in r.items() if not k.endswith(TIMING)}
        r.pop("memory_probe", None)
        r.pop("frames_file", None)
        out[(r["arm"], r["scene_id"], r["episode_id"])] = r
    return out


def totals(run_dir) -> dict:
    return {
        cond: {k: e.mean for k, e in s.metrics.items()} | {"unparsable": s.unparsable}
        for cond, s in load_run(run_dir).items()
    }


def test_resume_skips_finished_episodes_and_matches_an_uninterrupted_run(tmp_path):
    cfg = fake_config()
    full = run_eval(cfg, tmp_path / "full", progress=False)
    assert full.planned == 3 * (4 + 3 + 3) and full.ran == full.planned

    part = tmp_path / "part"
    first = run_eval(cfg, part, limit=7, progress=False)
    assert first.ran == 7
    done = ResultStore(part).finished_keys()
    assert len(done) == 7
    second = run_eval(cfg, part, progress=False)
    assert second.skipped == 7 and second.ran == full.planned - 7
    third = run_eval(cfg, part, progress=False)
    assert third.ran == 0 and third.skipped == full.planned

    assert comparable(ResultStore(part).records()) == comparable(
        ResultStore(tmp_path / "full").records()
    )
    assert totals(part) == totals(tmp_path / "full")


def test_resume_refuses_a_different_config(tmp_path):
    run_eval(fake_config(), tmp_path, limit=2, progress=False)
    with pytest.raises(ConfigError, match="different config"):
        run_eval(fake_config(num_episodes=2), tmp_path, progress=False)


def test_resume_with_more_episodes_of_the_same_list_keeps_the_finished_ones(tmp_path):
    import json

    small = fake_config(num_episodes=2, clean_num_episodes=2)
    run_eval(small, tmp_path / "grown", progress=False)
    more = fake_config(num_episodes=3, clean_num_episodes=4)
    grown = run_eval(more, tmp_path / "grown", progress=False)
    assert grown.skipped == 3 * (2 + 2 + 2) and grown.ran == grown.planned - grown.skipped
    full = run_eval(more, tmp_path / "full", progress=False)
    assert comparable(ResultStore(tmp_path / "grown").records()) == comparable(
        ResultStore(tmp_path / "full").records()
    )
    manifest = json.loads((tmp_path / "grown" / "manifest.json").read_text())
    assert manifest["config"]["num_episodes"] == 3 and len(manifest["units"]) == full.planned
    assert manifest["invocations"][-1]["episodes_grown"] == [
        "num_episodes: 2 -> 3",
        "clean_num_episodes: 2 -> 4",
    ]
    # growing is no way round the other checks
    with pytest.raises(ConfigError, match="different config"):
        run_eval(fake_config(num_episodes=4, severities=(2,)), tmp_path / "grown", progress=False)


def test_two_workers_give_the_same_results_as_one(tmp_path):
    cfg = fake_config(decorruptors=("none", "test_harness_fakes:Darken"))
    run_eval(cfg, tmp_path / "one", workers=1, progress=False)
    two = run_eval(cfg, tmp_path / "two", workers=2, progress=False)
    assert two.ran == two.planned
    parts = ResultStore(tmp_path / "two").files()
    assert len(parts) == 2
    assert comparable(ResultStore(tmp_path / "two").records()) == comparable(
        ResultStore(tmp_path / "one").records()
    )


def test_records_carry_the_filter_stats_of_each_episode_alone(tmp_path):
    cfg = fake_config(decorruptors=("none", "test_harness_fakes:FakeFilter"))
    run_eval(cfg, tmp_path, progress=False)
    records = ResultStore(tmp_path).records()
    for r in records:
        if r["decorruptor"] == "none":
            assert r["filter"] is None
            continue
        n = r["frames"]
        # only this episode's frames: the first has no action, the others ran the "c3 pass"
        assert r["filter"] == {
            "frames": n, "c3_ran": n - 1, "fused": 0, "w_mean": (n / 2 if n > 1 else None),
            "veiled": 0, "blend_mean": None,
        }  # fmt: skip
    assert {r["decorruptor"] for r in records} == {"none", "test_harness_fakes:FakeFilter"}


def test_the_filter_summary_counts_the_veiled_frames_and_averages_the_blend_weights():
    from types import SimpleNamespace

    from evaluation.harness.runner import filter_summary

    stats = [SimpleNamespace(w=None, c3_ran=False, fused=False, veil_gate=g) for g in (0, 0.3, 1)]
    summary = filter_summary(stats + [SimpleNamespace(w=1.0, c3_ran=True, fused=True)])
    assert summary == {
        "frames": 4, "c3_ran": 1, "fused": 1, "w_mean": 1.0, "veiled": 2, "blend_mean": None
    }  # fmt: skip
    blended = [
        SimpleNamespace(w=None, c3_ran=False, fused=False, blend_weights=(0.2, 1, 0, 0.5)),
        SimpleNamespace(w=None, c3_ran=False, fused=False, blend_weights=(0.4, 0, 0, 0.5)),
    ]
    assert filter_summary(blended)["blend_mean"] == [0.3, 0.5, 0.0, 0.5]
    assert filter_summary([]) is None


def test_shards_cover_every_unit_exactly_once():
    from test_harness_fakes import fake_episodes

    units = plan_units(fake_config(), fake_episodes("val_unseen", 4))
    for n in (1, 2, 3, 7, len(units) + 3):
        shards = shard_units(units, n)
        check_cover(units, shards)
        assert sorted(len(s) for s in shards)[-1] - sorted(len(s) for s in shards)[0] <= 1
        # every decorruptor's units spread evenly too (the plan alternates decorruptors, so a
        # plain round-robin over 2 shards would give each shard one decorruptor only)
        for name in {u.arm.decorruptor for u in units}:
            per_shard = [sum(u.arm.decorruptor == name for u in s) for s in shards]
            assert max(per_shard) - min(per_shard) <= 1, (n, name, per_shard)
    with pytest.raises(ConfigError, match="exactly once"):
        check_cover(units, [units[:-1]])
    with pytest.raises(ConfigError, match="exactly once"):
        check_cover(units, [units, units[:1]])


def test_identity_through_the_adapter_equals_the_plain_agent(tmp_path):
    cfg = fake_config()
    run_eval(cfg, tmp_path, progress=False)
    records = comparable(ResultStore(tmp_path).records())
    by_arm: dict[str, dict] = {}
    for (_arm, scene, ep), r in records.items():
        by_arm.setdefault(r["decorruptor"] + "|" + r["corruption"], {})[(scene, ep)] = r
    ignore = ("arm", "decorruptor", "decorruptor_calls", "decorruptor_failures", "decorruptor_seed")
    darken_differs = False
    for corruption in cfg.corruptions:
        plain = by_arm[f"none|{corruption}"]
        ident = by_arm[f"identity|{corruption}"]
        dark = by_arm[f"test_harness_fakes:Darken|{corruption}"]
        assert plain.keys() == ident.keys() == dark.keys()
        for key in plain:
            a = {k: v for k, v in plain[key].items() if k not in ignore}
            b = {k: v for k, v in ident[key].items() if k not in ignore}
            assert a == b
            assert ident[key]["decorruptor_calls"] == ident[key]["frames"]
            darken_differs |= dark[key]["actions"] != plain[key]["actions"]
    assert darken_differs, "a decorruptor that changes frames must change what the agent does"


def test_records_hold_seeds_metrics_counts_and_latency(tmp_path):
    cfg = fake_config(decorruptors=("none", "identity"), save_frames=("100",))
    run_eval(cfg, tmp_path, progress=False)
    records = ResultStore(tmp_path).records()
    manifest = read_manifest(tmp_path)
    assert manifest["seeds"] == [0] and len(manifest["episodes"]) == 4
    assert manifest["config"] == json.loads(json.dumps(cfg.to_dict()))
    assert len(manifest["units"]) == len(records)
    seeds = {}
    for r in records:
        assert set(r["metrics"]) >= {"success", "spl", "navigation_error", "ndtw"}
        assert r["agent_calls"] == r["frames"] == len(r["actions"]) == len(r["path"]) - 1
        if r["corruption"] == "clean":
            assert r["corruption_seed"] is None
        else:
            seeds.setdefault((r["corruption"], r["episode_id"]), set()).add(r["corruption_seed"])
        if r["decorruptor"] == "identity":
            assert r["decorruptor_calls"] == r["frames"] and r["decorruptor_ms_total"] >= 0
        else:
            assert r["decorruptor_calls"] == 0
    # the same corruption draw for every arm of an episode, different across episodes
    assert all(len(s) == 1 for s in seeds.values())
    assert len({next(iter(s)) for s in seeds.values()}) == len(seeds)
    # the fake agent flags some outputs as unparsable; the harness counts them
    assert sum(r["unparsable"] for r in records) > 0
    # warp error of what the agent saw: noise makes consecutive frames inconsistent
    warp = {
        c: np.mean([r["warp_error"] for r in records if r["corruption"] == c])
        for c in cfg.corruptions
    }
    assert all(
        r["warp_pairs"] + r["warp_pairs_without_overlap"] == r["frames"] - 1 for r in records
    )
    assert warp["gaussian_noise"] > 2 * warp["clean"]
    saved = [r for r in records if r.get("frames_file")]
    assert {r["episode_id"] for r in saved} == {"100"}
    with np.load(tmp_path / saved[0]["frames_file"]) as z:
        assert z["seen"].shape[1:] == (16, 16, 3) and z["seen"].shape == z["corrupted"].shape


def test_unknown_agent_and_decorruptor_names_are_clear_errors(tmp_path):
    from flowdec.errors import RegistryError

    with pytest.raises(RegistryError, match="known"):
        run_eval(fake_config(agent="no-such-agent"), tmp_path / "a", progress=False)
    with pytest.raises(RegistryError, match="known"):
        run_eval(fake_config(decorruptors=("none", "no-such")), tmp_path / "b", progress=False)
    assert "identity" in DECORRUPTORS


def test_ray_without_ray_gives_an_install_hint(tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_ray(name, *args, **kwargs):
        if name == "ray":
            raise ImportError("No module named 'ray'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(ConfigError, match=r"pip install 'flowdec-vln\[ray\]'"):
        run_eval(fake_config(), tmp_path, use_ray=True, progress=False)


def test_time_varying_corruption_switches_mid_episode(tmp_path):
    from test_harness_fakes import FakeEnv, fake_episodes

    from evaluation.harness.runner import corruption_schedule

    cfg = fake_config(
        decorruptors=("none",),
        corruptions=("gaussian_noise",),
        num_episodes=2,
        time_varying=True,
        time_varying_to="fog",
        switch_step=3,
    )
    run_eval(cfg, tmp_path, progress=False)
    records = ResultStore(tmp_path).records()
    assert all(
        r["corruption_schedule"] == [[0, "gaussian_noise", 3], [3, "fog", 3]] for r in records
    )
    unit = plan_units(cfg, fake_episodes("val_unseen", 2))[0]
    varying = corruption_schedule(cfg, unit)
    constant = corruption_schedule(cfg.replace(time_varying=False), unit)
    frame = FakeEnv().reset(fake_episodes("val_unseen", 1)[0])["rgb"]
    for step in range(3):  # before the switch: the same noise draw as the constant schedule
        assert np.array_equal(varying(frame, step), constant(frame, step))
    assert not np.array_equal(varying(frame, 3), constant(frame, 3))


def test_manifest_hashes_checkpoints_given_to_arms(tmp_path):
    from flowdec.checkpoint import sha256_file

    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "model.safetensors").write_bytes(b"\x00weights")
    (ckpt / "config.json").write_text("{}")
    cfg = fake_config(
        decorruptors=("none",),
        corruptions=("clean",),
        clean_num_episodes=1,
        agent_kwargs={"checkpoint": str(ckpt)},
    )
    from evaluation.harness.runner import EpisodeError

    with pytest.raises(EpisodeError, match="TypeError.*checkpoint"):  # the fake takes none
        run_eval(cfg, tmp_path / "run", progress=False)
    manifest = read_manifest(tmp_path / "run")
    hashes = manifest["checkpoints"]
    model = str((ckpt / "model.safetensors").resolve())
    assert hashes[model] == sha256_file(ckpt / "model.safetensors")
    assert str((ckpt / "config.json").resolve()) in hashes and manifest["code"]["commit"]


def test_resume_refuses_changed_checkpoints(tmp_path):
    ckpt = tmp_path / "ckpt.safetensors"
    ckpt.write_bytes(b"one")
    cfg = fake_config(
        decorruptors=("none",),
        corruptions=("clean",),
        clean_num_episodes=2,
        decorruptor_kwargs={"nlm": {"checkpoint": str(ckpt)}},  # an arm not run here
    )
    run_eval(cfg, tmp_path / "run", limit=1, progress=False)
    ckpt.write_bytes(b"two")
    with pytest.raises(ConfigError, match="different checkpoints"):
        run_eval(cfg, tmp_path / "run", progress=False)
    ckpt.write_bytes(b"one")
    run_eval(cfg, tmp_path / "run", workers=1, progress=False)
    invocations = read_manifest(tmp_path / "run")["invocations"]
    assert len(invocations) == 2 and invocations[0]["workers"] == 1


def test_warp_error_on_the_first_episodes_only(tmp_path):
    cfg = fake_config(
        decorruptors=("none",), corruptions=("clean",), clean_num_episodes=3, warp_episodes=1
    )
    run_eval(cfg, tmp_path, progress=False)
    by_index = {r["episode_index"]: r for r in ResultStore(tmp_path).records()}
    assert by_index[0]["warp_error"] is not None and by_index[0]["warp_pairs"] > 0
    assert by_index[1]["warp_error"] is None and by_index[2]["warp_pairs"] == 0
    assert load_run(tmp_path)[next(iter(load_run(tmp_path)))].warp_error.n == 1
