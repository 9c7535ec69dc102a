"""train-flow: the loss falls, held-out noisy latents get closer to clean, resume is exact."""

import json

import numpy as np
import pytest
import torch

from flowdec.actions import AtomicAction as A
from flowdec.codec import CodecConfig, LatentCodec
from flowdec.conditions import Condition
from flowdec.data import FramePair
from flowdec.errors import ConfigError
from flowdec.filter import FlowDec
from flowdec.training import train_flow
from flowdec.training.train_flow import FlowTrainConfig, encode_pairs, train, train_step_loss
from flowdec.velocity import VelocityNetConfig

NET = VelocityNetConfig(
    latent_channels=4, block_out_channels=(16, 32), norm_num_groups=8, attention=False
)


def codec() -> LatentCodec:
    cfg = CodecConfig(
        frame_size=16,
        block_out_channels=(8, 16),
        latent_channels=4,
        norm_num_groups=8,
        scaling_factor=4.0,
    )
    return LatentCodec.from_config(cfg, seed=0)


def pairs(n=96, seed=0):
    """Flat-colour 16x16 frames: a family a tiny model learns in seconds."""
    rng = np.random.default_rng(seed)
    colours = rng.integers(0, 256, size=(n + 1, 1, 1, 3), dtype=np.uint8)
    frames = np.ascontiguousarray(np.broadcast_to(colours, (n + 1, 16, 16, 3)))
    acts = [A.FORWARD_25, A.TURN_LEFT_15, A.TURN_RIGHT_15]
    return [FramePair(acts[i % 3], frames[i + 1], frames[i]) for i in range(n)]


def noise(cur, prev, gen):
    """Stand-in training corruption on [0, 1] tensors: Gaussian noise, one std per pair."""
    s = 0.1 + 0.1 * torch.rand(cur.shape[0], 1, 1, 1, generator=gen)
    return (
        (cur + s * torch.randn(cur.shape, generator=gen)).clamp(0, 1),
        (prev + s * torch.randn(prev.shape, generator=gen)).clamp(0, 1),
    )


def test_loss_falls_and_held_out_noisy_latents_get_closer(tmp_path):
    torch.set_num_threads(1)
    c = codec()
    data = encode_pairs(pairs(), c, noise, aug_variants=2, progress=False)
    cfg = FlowTrainConfig(
        steps=200,
        batch_size=16,
        lr=3e-3,
        lr_min=3e-4,
        warmup_steps=10,
        ema_decay=0,
        val_pairs=16,
        checkpoint_every=200,
        rollout_steps=2,
        aug_variants=2,
    )
    result = train(c, data, tmp_path, cfg, NET, noise, progress=False)
    first, last = np.mean(result.losses[:10]), np.mean(result.losses[-20:])
    assert last < 0.6 * first, (first, last)
    val = result.val
    assert val["val_mse_c1"] < 0.85 * val["val_mse_input"], val
    # the output folder is a complete FlowDec model with a model card
    fd = FlowDec.from_pretrained(tmp_path)
    assert fd.centroids.count(A.FORWARD_25) == 32
    card = (tmp_path / "README.md").read_text()
    assert "steps: 200" in card and "wall time" in card


def test_resume_continues_exactly(tmp_path):
    c = codec()
    data = encode_pairs(pairs(24), c, noise, aug_variants=1, progress=False)
    kw = dict(
        batch_size=8,
        lr=1e-3,
        warmup_steps=1,
        val_pairs=0,
        rollout_steps=1,
        aug_variants=1,
        ema_decay=0.9,
    )
    full = train(
        c,
        data,
        tmp_path / "full",
        FlowTrainConfig(steps=4, checkpoint_every=4, **kw),
        NET,
        noise,
        progress=False,
    )
    # a run stopped at step 2, then resumed to step 4
    train(
        c,
        data,
        tmp_path / "part",
        FlowTrainConfig(steps=2, checkpoint_every=2, **kw),
        NET,
        noise,
        progress=False,
    )
    resumed = train(
        c,
        data,
        tmp_path / "part",
        FlowTrainConfig(steps=4, checkpoint_every=2, **kw),
        NET,
        noise,
        resume=True,
        progress=False,
    )
    assert resumed.losses == full.losses
    a = FlowDec.from_pretrained(tmp_path / "full").net.state_dict()
    b = FlowDec.from_pretrained(tmp_path / "part").net.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert (tmp_path / "part" / "train_state" / "optimizer.safetensors").is_file()
    # the model card records both invocations: how the resumed model grew
    card = json.loads((tmp_path / "part" / "training.json").read_text())
    assert [r["steps"] for r in card["runs"]] == [[0, 2], [2, 4]]
    assert [r["total_steps"] for r in card["runs"]] == [2, 4]
    assert "steps 0-2" in (tmp_path / "part" / "README.md").read_text()
    full_card = json.loads((tmp_path / "full" / "training.json").read_text())
    assert [r["steps"] for r in full_card["runs"]] == [[0, 4]]


class Recorder(torch.nn.Module):
    """Velocity stub that records the z_cur of every call (grad or not)."""

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(()))
        self.seen = []

    def forward(self, z_t, t, z_cur, diff, action_ids):
        self.seen.append((torch.is_grad_enabled(), z_cur.detach().clone()))
        return self.w * z_t


def test_c3_decorrupts_the_previous_augmented_frame(monkeypatch):
    b = 6
    z1, z_prev_gt = torch.zeros(b, 4, 8, 8), torch.ones(b, 4, 8, 8)
    z_cur_aug, z_prev_aug = torch.full((b, 4, 8, 8), 2.0), torch.full((b, 4, 8, 8), 3.0)
    kinds = torch.tensor([3, 3, 1, 2, 3, 2])
    monkeypatch.setattr(train_flow, "sample_conditions", lambda n, p, g: kinds)
    net = Recorder()
    cfg = FlowTrainConfig(rollout_steps=2)
    loss, counts = train_step_loss(
        net,
        z1,
        z_prev_gt,
        z_cur_aug,
        z_prev_aug,
        torch.full((b,), 2),
        1.0,
        torch.Generator().manual_seed(0),
        cfg,
    )
    rollout = [z for grad, z in net.seen if not grad]
    assert len(rollout) == 2 and all(z.shape[0] == 3 and torch.all(z == 3.0) for z in rollout)
    assert counts == {"c1": 1, "c2": 2, "c3": 3}
    assert int((kinds == Condition.C3).sum()) == 3 and loss.requires_grad


def test_x1_loss_weighting_scales_each_sample_by_one_minus_t_squared():
    b = 8
    z = torch.randn(b, 4, 8, 8, generator=torch.Generator().manual_seed(2))
    args = (Recorder(), z, z, z, z, torch.full((b,), 2), 0.0)

    def loss(weighting: str) -> float:
        cfg = FlowTrainConfig(rollout_steps=1, loss_weighting=weighting)
        return train_step_loss(*args, torch.Generator().manual_seed(5), cfg)[0].item()

    # the stub predicts zero velocity, so each sample's error is |z1 - z0|^2 (same draws)
    gen = torch.Generator().manual_seed(5)
    train_flow.sample_conditions(b, 0.0, gen)
    z0 = torch.randn(z.shape, generator=gen)
    t = torch.rand(b, generator=gen)
    per_sample = ((z - z0) ** 2).flatten(1).mean(1)
    assert loss("uniform") == pytest.approx(per_sample.mean().item(), rel=1e-5)
    assert loss("x1") == pytest.approx((per_sample * (1 - t) ** 2).mean().item(), rel=1e-5)
    with pytest.raises(ConfigError, match="loss_weighting"):
        FlowTrainConfig(loss_weighting="snr")


def test_cli_arguments_parse(tmp_path, monkeypatch):
    from flowdec.cli import build_parser

    monkeypatch.chdir(tmp_path)
    for folder in ("c", "d", "m"):  # input folders must exist (checked while parsing)
        (tmp_path / folder).mkdir()
    args = build_parser("train-flow").parse_args(
        ["train-flow", "--codec", "c", "--data", "d", "--out", "o", "--steps", "10", "--resume"]
    )
    assert args.steps == 10 and args.resume and args.data == ["d"] and args.lr == 5e-5
    assert args.fractal_kinds == ["ifs"] and args.num_fractals == 64  # CorruptionConfig's
    args = build_parser("train-flow").parse_args(
        ["train-flow", "--data", "d", "--out", "o", "--fractal-kinds", "ifs", "julia"]
    )
    assert args.fractal_kinds == ["ifs", "julia"]
    assert args.family_set == []
    args = build_parser("train-flow").parse_args(
        ["train-flow", "--data", "d", "--out", "o", "--protocol", "family-aware"]
        + ["--family-set", "p_snow=0.2", "--family-set", "snow_veil=0,0.8"]
    )
    assert args.family_set == ["p_snow=0.2", "snow_veil=0,0.8"]
    args = build_parser("centroids").parse_args(["centroids", "--model", "m", "--data", "d"])
    assert args.model == "m" and args.merge == []


def test_init_warm_starts_from_another_model(tmp_path):
    c = codec()
    data = encode_pairs(pairs(16), c, noise, aug_variants=1, progress=False)
    kw = dict(
        batch_size=8,
        warmup_steps=1,
        val_pairs=0,
        rollout_steps=1,
        aug_variants=1,
        ema_decay=0,
        checkpoint_every=1,
    )
    train(
        c,
        data,
        tmp_path / "a",
        FlowTrainConfig(steps=2, lr=1e-3, seed=1, **kw),
        NET,
        noise,
        progress=False,
    )
    train(
        c,
        data,
        tmp_path / "b",
        FlowTrainConfig(steps=1, lr=1e-12, lr_min=0, seed=2, **kw),
        NET,
        noise,
        progress=False,
        init=tmp_path / "a",
        corruptions={"fractal_kinds": ["julia"]},
    )
    a = FlowDec.from_pretrained(tmp_path / "a").net.state_dict()
    b = FlowDec.from_pretrained(tmp_path / "b").net.state_dict()
    assert all(torch.allclose(a[k], b[k], atol=1e-8) for k in a)
    card = json.loads((tmp_path / "b" / "training.json").read_text())
    assert card["init"] == str(tmp_path / "a")
    assert card["corruptions"] == {"fractal_kinds": ["julia"]}


def test_encoded_pool_cache_round_trips_and_checks_its_key(tmp_path):
    from flowdec.training.train_flow import load_latent_pool, save_latent_pool

    data = encode_pairs(pairs(8), codec(), noise, aug_variants=2, progress=False)
    key = {"codec_sha256": "abc", "data": ["d"], "max_pairs": 8, "aug_variants": 2, "seed": 0}
    path = tmp_path / "pool.safetensors"
    save_latent_pool(path, data, key)
    back = load_latent_pool(path, key)
    assert back is not None and back.frame_hw == data.frame_hw and back.frames_cur is None
    for name in ("action_ids", "z_cur", "z_prev", "aug_cur", "aug_prev"):
        assert torch.equal(getattr(back, name), getattr(data, name))
    assert load_latent_pool(path, {**key, "aug_variants": 3}) is None  # other settings
    assert load_latent_pool(tmp_path / "missing.safetensors", key) is None
    path.write_bytes(b"not a safetensors file")
    assert load_latent_pool(path, key) is None  # unreadable cache: encode again


def test_fresh_augmentation_trains_and_validates_on_a_fixed_draw(tmp_path):
    """aug_variants 0: corrupted afresh every step from the kept frames; val uses one fixed draw."""
    torch.set_num_threads(1)
    c = codec()
    data = encode_pairs(pairs(), c, None, aug_variants=0, keep_frames=True, progress=False)
    assert data.aug_cur is None and data.frames_cur.shape == (96, 16, 16, 3)
    cfg = FlowTrainConfig(
        steps=200,
        batch_size=16,
        lr=3e-3,
        lr_min=3e-4,
        warmup_steps=10,
        ema_decay=0,
        val_pairs=16,
        checkpoint_every=100,
        rollout_steps=2,
        aug_variants=0,
    )
    result = train(c, data, tmp_path, cfg, NET, noise, progress=False)
    first, last = np.mean(result.losses[:10]), np.mean(result.losses[-20:])
    assert last < 0.6 * first, (first, last)
    val = result.val
    assert val["val_mse_c1"] < 0.85 * val["val_mse_input"], val
    # the same fixed draw at every check: the input's error does not move between checks
    checks = [e for e in result_log(tmp_path) if "val_mse_input" in e]
    assert len(checks) == 2 and checks[0]["val_mse_input"] == checks[1]["val_mse_input"]


def result_log(out) -> list[dict]:
    return json.loads((out / "training.json").read_text())["log"]
