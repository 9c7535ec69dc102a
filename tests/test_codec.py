"""The latent codec: shapes, determinism, checkpoints (and refusing bad ones), diffusers VAEs,
and that the codec trainer reduces the reconstruction error and resumes."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import torch

from flowdec.codec import (
    CONFIG_NAME,
    WEIGHTS_NAME,
    CodecConfig,
    LatentCodec,
    default_codec_config,
    frames_to_tensor,
    tensor_to_frames,
)
from flowdec.errors import CheckpointError, ConfigError, FrameError

TINY = CodecConfig(frame_size=16, block_out_channels=(8, 16), latent_channels=4, norm_num_groups=4)


@pytest.fixture()
def codec() -> LatentCodec:
    c = LatentCodec.from_config(TINY, seed=0).eval()
    c.scaling_factor, c.shift = 2.0, 0.1
    c.config.scaling_factor, c.config.shift = 2.0, 0.1
    return c


def _images(b: int = 2, size: int = 16, seed: int = 0) -> torch.Tensor:
    return torch.rand(b, 3, size, size, generator=torch.Generator().manual_seed(seed)) * 2 - 1


def test_frame_helpers_round_trip():
    frames = np.random.default_rng(0).integers(0, 256, (2, 8, 12, 3), dtype=np.uint8)
    x = frames_to_tensor(frames)
    assert x.shape == (2, 3, 8, 12) and x.dtype == torch.float32
    assert float(x.min()) >= -1 and float(x.max()) <= 1
    assert np.array_equal(tensor_to_frames(x), frames)
    assert frames_to_tensor(frames[0]).shape == (1, 3, 8, 12)
    with pytest.raises(FrameError):
        frames_to_tensor(frames.astype(np.float32))
    with pytest.raises(FrameError):
        frames_to_tensor(frames[..., :2])


@torch.no_grad()
def test_encode_decode_shapes_and_scaling(codec):
    x = _images()
    z = codec.encode(x)
    assert z.shape == (2, *codec.latent_shape((16, 16))) == (2, 4, 8, 8)
    assert codec.downsample_factor == 2 and codec.latent_channels == 4
    mean = codec.vae.encode(x).latent_dist.mean
    assert torch.allclose(z, (mean - 0.1) * 2.0, atol=1e-5)
    assert torch.equal(codec.encode(x), z)  # deterministic: the posterior mean
    y = codec.decode(z)
    assert y.shape == x.shape and float(y.abs().max()) <= 1.0
    ref = codec.vae.decode(z / 2.0 + 0.1).sample.clamp(-1, 1)
    assert torch.allclose(y, ref, atol=1e-5)


def test_bad_inputs_raise(codec):
    with pytest.raises(FrameError):
        codec.encode(torch.zeros(1, 3, 15, 16))  # not a multiple of the factor
    with pytest.raises(FrameError):
        codec.encode(torch.zeros(3, 16, 16))
    with pytest.raises(FrameError):
        codec.decode(torch.zeros(1, 3, 8, 8))  # wrong latent channels
    with pytest.raises(ConfigError):
        CodecConfig(block_out_channels=(12, 16), norm_num_groups=8)


def test_save_load_round_trip(codec, tmp_path):
    codec.save_pretrained(tmp_path)
    loaded = LatentCodec.from_pretrained(tmp_path)
    assert loaded.scaling_factor == 2.0 and loaded.shift == 0.1
    x = _images(seed=3)
    with torch.no_grad():
        assert torch.equal(loaded(x), codec(x))
    meta = json.loads((tmp_path / CONFIG_NAME).read_text())
    assert meta["config"]["latent_channels"] == 4


def test_bad_checkpoints_refused(codec, tmp_path):
    with pytest.raises(CheckpointError, match="missing"):
        LatentCodec.from_pretrained(tmp_path / "nowhere")
    codec.save_pretrained(tmp_path)
    weights = tmp_path / WEIGHTS_NAME
    blob = weights.read_bytes()
    weights.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(CheckpointError, match="truncated"):
        LatentCodec.from_pretrained(tmp_path)
    weights.write_bytes(blob)
    meta = json.loads((tmp_path / CONFIG_NAME).read_text())
    meta["config"]["latent_channels"] = 8
    (tmp_path / CONFIG_NAME).write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="shape"):
        LatentCodec.from_pretrained(tmp_path)
    (tmp_path / CONFIG_NAME).write_text("{not json")
    with pytest.raises(CheckpointError, match="JSON"):
        LatentCodec.from_pretrained(tmp_path)
    weights.unlink()
    codec.save_pretrained(tmp_path)
    weights.unlink()
    with pytest.raises(CheckpointError, match="missing"):
        LatentCodec.from_pretrained(tmp_path)


def test_from_diffusers_folder(tmp_path):
    from diffusers import AutoencoderKL

    torch.manual_seed(0)
    vae = AutoencoderKL(**TINY.vae_kwargs())
    vae.save_pretrained(tmp_path / "vae", safe_serialization=True)
    codec = LatentCodec.from_diffusers(tmp_path / "vae")
    assert codec.scaling_factor == pytest.approx(0.18215)
    x = _images(seed=4)
    with torch.no_grad():
        z = codec.encode(x)
        assert torch.allclose(z, vae.encode(x).latent_dist.mean * 0.18215, atol=1e-5)
        # a wrapped outside VAE saves and reloads as a FlowDec codec
        codec.save_pretrained(tmp_path / "flowdec")
        again = LatentCodec.from_pretrained(tmp_path / "flowdec")
        assert torch.equal(again.encode(x), z)
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "config.json").write_text("{}")
    with pytest.raises(CheckpointError, match="safetensors"):
        LatentCodec.from_diffusers(tmp_path / "empty")


def test_default_config_is_compact():
    cfg = default_codec_config()
    assert cfg.downsample_factor == 4 and cfg.latent_channels == 4
    codec = LatentCodec.from_config(cfg)
    assert codec.latent_shape((128, 128)) == (4, 32, 32)  # the paper's 4x28x28 grid, near enough
    assert codec.latent_shape((224, 224)) == (4, 56, 56)
    assert codec.num_parameters() < 5_000_000


def _train_args(tmp_path, images, steps: int, resume: bool = False) -> argparse.Namespace:
    from flowdec.training import train_codec

    p = argparse.ArgumentParser()
    train_codec.add_arguments(p)
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps({k: v for k, v in TINY.to_dict().items() if k != "extra"}))
    argv = [
        "--images",
        str(images),
        "--out",
        str(tmp_path / "run"),
        "--config",
        str(cfg),
        "--frame-size",
        "16",
        "--steps",
        str(steps),
        "--batch-size",
        "8",
        "--lr",
        "3e-3",
        "--min-lr",
        "1e-3",
        "--warmup",
        "5",
        "--val-frames",
        "16",
        "--no-miniworld-val",
        "--eval-every",
        "1000",
        "--save-every",
        "10",
        "--corrupt-share",
        "0.25",
        "--no-progress",
        "--seed",
        "0",
    ]
    return p.parse_args(argv + (["--resume"] if resume else []))


@pytest.fixture()
def one_thread():
    """Training tests run on one thread: on a loaded 2-core machine two threads crawl."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_trainer_reduces_error_and_resumes(tmp_path, one_thread):
    import cv2

    from flowdec.training import train_codec

    rng = np.random.default_rng(0)
    images = tmp_path / "images"
    images.mkdir()
    yy, xx = np.mgrid[0:16, 0:16]
    for i in range(24):  # smooth coloured gradients: learnable in a few dozen steps
        c0, c1 = rng.integers(0, 256, 3), rng.integers(0, 256, 3)
        t = ((xx + yy * rng.uniform(0, 1)) / 32.0)[..., None]
        img = (c0 * (1 - t) + c1 * t).astype(np.uint8)
        cv2.imwrite(str(images / f"{i:02d}.png"), img)
    frames = np.stack([cv2.imread(str(p))[..., ::-1] for p in sorted(images.glob("*.png"))])
    before = LatentCodec.from_config(TINY, seed=0).eval()
    with torch.no_grad():
        x = frames_to_tensor(frames)
        err_before = float(((before(x) - x) ** 2).mean())
    assert train_codec.run(_train_args(tmp_path, images, steps=80)) == 0
    out = tmp_path / "run"
    trained = LatentCodec.from_pretrained(out)
    with torch.no_grad():
        err_after = float(((trained(x) - x) ** 2).mean())
        z = trained.encode(x)
    assert err_after < 0.5 * err_before
    assert abs(float(z.std()) - 1.0) < 0.3  # scaling factor estimated from the data
    card = json.loads((out / "training.json").read_text())
    assert card["steps"] == 80 and card["num_train_frames"] == 24
    assert (out / "README.md").is_file()
    assert train_codec.run(_train_args(tmp_path, images, steps=85, resume=True)) == 0
    card = json.loads((out / "training.json").read_text())
    assert card["log"][-1]["step"] == 85


def test_frame_sources(tmp_path):
    import cv2

    from flowdec.training import frames as sources

    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"{i}.png"), rng.integers(0, 256, (20, 30, 3), dtype=np.uint8))
    f = sources.folder_frames(tmp_path, frame_size=16)
    assert f.shape == (3, 16, 16, 3) and f.dtype == np.uint8
    with pytest.raises(FrameError):
        sources.folder_frames(tmp_path / "missing")
    kw = dict(frame_size=32, envs=("MiniWorld-OneRoom-v0",), progress=False)
    a = sources.miniworld_frames(6, seed=1, textures=("concrete", "wood"), **kw)
    b = sources.miniworld_frames(6, seed=1, textures=("concrete", "wood"), **kw)
    assert a.shape == (6, 32, 32, 3) and a.dtype == np.uint8 and a.std() > 1
    assert np.array_equal(a, b)  # seeded
    assert not set(sources.HELDOUT_TEXTURES) - set(sources.texture_names())


def test_frames_to_tensor_takes_read_only_frames_without_a_warning():
    import warnings

    from flowdec.codec import frames_to_tensor

    frame = np.full((8, 8, 3), 255, np.uint8)
    frame.flags.writeable = False  # env frames and memory-mapped data are often read-only
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        x = frames_to_tensor(frame)
    assert x.shape == (1, 3, 8, 8) and float(x.max()) == 1.0
