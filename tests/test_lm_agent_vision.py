"""The LM agent's frame-encoder pre-training (landmark views), the frozen-encoder feature cache,
and the teacher's early STOP labels."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from test_harness_fakes import TINY_LM_AGENT

from flowdec.actions import AtomicAction
from flowdec.errors import CheckpointError, ConfigError
from policies.lm_agent import LMAgentConfig, LMNavModel, build_tokenizer
from policies.lm_agent.dataset import ImitationDataset, load_shard, save_shard
from policies.lm_agent.pretrain import load_vision, main
from policies.lm_agent.rollout import EpisodeRecord, oracle_rollout
from policies.lm_agent.toy_env import ToyEnv, ToyOracle, toy_episodes
from policies.lm_agent.views import NUM_VIEW_CLASSES, mirror_views, view_class
from policies.lm_agent.vision import FrameEncoder

TINY = LMAgentConfig(**TINY_LM_AGENT)


def test_view_classes_bin_bearing_and_distance_and_mirror_swaps_sides():
    assert view_class(False, 0.0, 1.0) == 0
    assert view_class(True, -30.0, 1.0) == 1  # left, near
    assert view_class(True, 0.0, 3.0) == 5  # ahead, 2-4 m
    assert view_class(True, 30.0, 9.0) == NUM_VIEW_CLASSES - 1  # right, far
    v = np.array([[0, 1, 2, 3, 4, 5, 6, 7, 8, 9]], np.int8)
    assert mirror_views(v).tolist() == [[0, 3, 2, 1, 6, 5, 4, 9, 8, 7]]
    assert np.array_equal(mirror_views(mirror_views(v)), v)


def square_records(n_episodes: int, frames_per: int, seed: int = 0) -> list[EpisodeRecord]:
    """Frames with a red square in the left or right third; landmark 0 is that square."""
    rng = np.random.default_rng(seed)
    recs = []
    for _ in range(n_episodes):
        frames = np.full((frames_per, 32, 32, 3), 90, np.uint8)
        views = np.zeros((frames_per, 2), np.int8)
        for t in range(frames_per):
            side = rng.integers(2)
            x0 = 2 if side == 0 else 22
            frames[t, 12:20, x0 : x0 + 8] = (220, 30, 30)
            views[t, 0] = view_class(True, -30.0 if side == 0 else 30.0, 1.0)
        ids = np.full(frames_per, AtomicAction.FORWARD_25.embedding_id, np.int64)
        reps = np.ones(frames_per, np.int64)
        recs.append(EpisodeRecord(frames, ids, reps, "go", True, "oracle", views))
    return recs


def test_pretraining_learns_where_a_landmark_is_and_saves_a_loadable_encoder(tmp_path):
    save_shard(tmp_path / "round-00.npz", square_records(20, 10))
    out = tmp_path / "vision"
    argv = ["--data", str(tmp_path), "--out", str(out), "--steps", "120", "--batch-size", "32"]
    argv += ["--frame-size", "32", "--vision-channels", "8,16,16,32", "--val-episodes", "4"]
    assert main(argv) == 0
    info = json.loads((out / "vision.json").read_text())
    assert info["val_frames"] == 40 and info["train_frames"] == 160
    assert info["val"]["seen_exact"] > 0.9  # side of the square, on held-out episodes
    enc = FrameEncoder(TINY)
    before = enc.net[0].weight.clone()
    load_vision(enc, out)
    assert not torch.equal(before, enc.net[0].weight)
    with pytest.raises(ConfigError, match="vision_channels"):
        load_vision(
            FrameEncoder(LMAgentConfig(**(TINY_LM_AGENT | {"vision_channels": (8, 8, 8, 8)}))), out
        )
    (out / "vision.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="pre-trained frame encoder"):
        load_vision(enc, out)


def test_pretraining_refuses_data_without_view_labels(tmp_path, capsys):
    env = ToyEnv(32)
    recs = [oracle_rollout(env, ToyOracle(env), e, 32) for e in toy_episodes(2, seed=1)]
    assert all(r.views is None for r in recs)  # the toy world cannot tell
    save_shard(tmp_path / "round-00.npz", recs)
    assert main(["--data", str(tmp_path), "--out", str(tmp_path / "v"), "--frame-size", "32"]) == 2
    assert "no records with view labels" in capsys.readouterr().err


def test_views_survive_the_shard_round_trip(tmp_path):
    recs = square_records(3, 4)
    save_shard(tmp_path / "s.npz", recs)
    back = load_shard(tmp_path / "s.npz")
    assert all(np.array_equal(r.views, b.views) for r, b in zip(recs, back, strict=True))


def test_cached_features_give_the_loss_of_the_frozen_encoder():
    env = ToyEnv(32)
    recs = [oracle_rollout(env, ToyOracle(env), e, 32) for e in toy_episodes(3, seed=4)]
    torch.manual_seed(0)
    model = LMNavModel(TINY, build_tokenizer([r.instruction for r in recs])).eval()
    model.encoder.net.requires_grad_(False)
    plain, cached = ImitationDataset(recs), ImitationDataset(recs)
    cached.cache_features(model)
    assert len(cached.features) == 3 and cached.features[0].dtype == np.float16
    assert cached.features[0].shape[1:] == (32, TINY.current_grid, TINY.current_grid)
    x, steps = plain.batch(model, np.random.default_rng(0), episodes=3, per_episode=2)
    f, steps2 = cached.batch(model, np.random.default_rng(0), episodes=3, per_episode=2)
    assert steps == steps2 and f.shape[0] == x.shape[0]
    with torch.no_grad():
        assert float(model.loss_from_features(f, steps)) == pytest.approx(
            float(model.loss(x, steps)), rel=2e-3
        )
    cached.add(recs[:1])  # a new record is encoded on the next call only
    assert len(cached.features) == 3
    cached.cache_features(model)
    assert np.array_equal(cached.features[3], cached.features[0])


def test_teacher_labels_stop_everywhere_inside_the_radius_but_the_oracle_drives_on():
    env = ToyEnv(32)
    for ep in toy_episodes(4, seed=5):
        full = oracle_rollout(env, ToyOracle(env), ep, 32)
        early = oracle_rollout(env, ToyOracle(env), ep, 32, stop_within_m=1.5)
        assert len(early.frames) == len(full.frames)  # same drive, same frames
        assert np.array_equal(early.frames, full.frames)
        stops = [t for t in range(len(early.frames)) if early.label(t).action is AtomicAction.STOP]
        assert len(stops) > 1  # a zone of STOP frames, not one
        probe = ToyEnv(32)
        probe.reset(ep)
        for t in range(len(early.frames)):
            inside = probe.geodesic_distance() <= 1.5
            assert (early.label(t).action is AtomicAction.STOP) == (
                inside or t == len(early.frames) - 1
            )
            if not inside:
                assert early.label(t) == full.label(t)
            probe.step(full.label(t).action)


def test_training_with_a_frozen_pretrained_encoder_keeps_its_weights(tmp_path, capsys):
    from safetensors.torch import load_file

    from policies.lm_agent.checkpoint import load_checkpoint
    from policies.lm_agent.train import main as train_main

    save_shard(tmp_path / "round-00.npz", square_records(10, 4))
    vision = tmp_path / "vision"
    assert (
        main(
            ["--data", str(tmp_path), "--out", str(vision), "--steps", "5"] + ["--frame-size", "32"]
        )
        == 0
    )
    common = ["--world", "toy", "--episodes", "4", "--dagger-rounds", "1", "--dagger-episodes", "2"]
    common += ["--steps", "3", "--dagger-steps", "2", "--max-history", "2", "--d-model", "32"]
    common += ["--n-layer", "1", "--n-head", "2", "--batch-episodes", "2", "--per-episode", "2"]
    common += ["--dagger-max-steps", "6", "--vision-init", str(vision), "--freeze-vision"]
    assert train_main(["--out", str(tmp_path / "run"), "--frame-size", "32"] + common) == 0
    model = load_checkpoint(tmp_path / "run" / "final")
    pre = load_file(str(vision / "vision.safetensors"))
    got = model.encoder.net.state_dict()
    assert pre.keys() == got.keys() and all(torch.equal(pre[k], got[k]) for k in pre)
    info = json.loads((tmp_path / "run" / "final" / "training.json").read_text())
    assert info["frozen_vision"] is True and info["vision_init"]["path"] == str(vision)
    assert train_main(["--out", str(tmp_path / "bad"), "--frame-size", "40"] + common) == 2
    assert "frame_size" in capsys.readouterr().err


def test_goal_index_finds_the_last_named_landmark():
    from policies.lm_agent.views import goal_index, object_names

    text = "Leave the room, turn left at the red box and stop in front of the blue ball."
    assert object_names()[goal_index(text)] == "blue ball"
    assert object_names()[goal_index("Walk to the small tree.")] == "small tree"
    assert goal_index("Walk to the window.") is None


def test_goal_head_gets_the_goal_landmarks_view_and_survives_save_load(tmp_path):
    from policies.lm_agent.checkpoint import load_checkpoint, save_checkpoint
    from policies.lm_agent.views import object_names

    red = object_names().index("red box")
    recs = square_records(6, 5)
    for r in recs:  # 27 landmark columns; the square is the red box the instruction names
        v = np.zeros((len(r.frames), len(object_names())), np.int8)
        v[:, red] = r.views[:, 0]
        r.views, r.instruction = v, "walk to the red box"
    torch.manual_seed(0)
    cfg = LMAgentConfig(**(TINY_LM_AGENT | {"goal_loss_weight": 1.0}))
    model = LMNavModel(cfg, build_tokenizer([r.instruction for r in recs])).train()
    ds = ImitationDataset(recs)
    x, steps = ds.batch(model, np.random.default_rng(0), episodes=3, per_episode=2)
    assert {s.goal_view for s in steps} <= {1, 3}  # left or right, near: the square's classes
    loss = model.loss(x, steps)
    loss.backward()
    assert model.goal_head.weight.grad.abs().sum() > 0
    no_goal = LMNavModel(TINY, model.tokenizer)
    assert no_goal.goal_head is None  # weight 0: no head, old checkpoints load unchanged
    save_checkpoint(model, tmp_path / "ck")
    back = load_checkpoint(tmp_path / "ck")
    assert torch.equal(back.goal_head.weight, model.goal_head.weight)
