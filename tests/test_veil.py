"""The veil correction: features, the gated map, its files, its fit, and FlowDec using it."""

import json

import numpy as np
import pytest
import torch

from flowdec.actions import AtomicAction as A
from flowdec.centroids import ActionCentroids
from flowdec.codec import CodecConfig, LatentCodec
from flowdec.errors import CheckpointError, ConfigError, FrameError
from flowdec.filter import CONFIG_FILE, FlowDec, FlowDecConfig
from flowdec.training.fit_veil import fit_veil, veil_training_set
from flowdec.veil import (
    NUM_FEATURES,
    VEIL_SUBDIR,
    WEIGHTS_NAME,
    VeilConfig,
    VeilCorrector,
    VeilNet,
    frame_features,
)
from flowdec.velocity import VelocityNet, VelocityNetConfig


def smooth_frames(n: int, side: int = 32, seed: int = 0) -> np.ndarray:
    """Coloured gradients with a few blocks: frames with dark and bright parts."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:side, 0:side] / side
    out = np.empty((n, side, side, 3), np.uint8)
    for i in range(n):
        base = rng.uniform(0, 1, 3) * xx[..., None] + rng.uniform(0, 1, 3) * yy[..., None]
        img = base / base.max() * 0.8
        r, c = rng.integers(0, side // 2, 2)
        img[r : r + side // 4, c : c + side // 4] = rng.uniform(0, 0.2, 3)
        out[i] = np.clip(img * 255, 0, 255).astype(np.uint8)
    return out


def veil_of(frames: np.ndarray) -> np.ndarray:
    """A strong synthetic veil: half the contrast, lifted towards white."""
    return (frames.astype(np.float32) * 0.5 + 110).clip(0, 255).astype(np.uint8)


def crafted(offset: float, logit: float, low: float = 0.0, high: float = 2.0) -> VeilCorrector:
    """A corrector whose map is ``y + offset`` on every frame, with a fixed gate logit."""
    net = VeilNet(8)
    with torch.no_grad():
        net.mlp[-1].bias.copy_(torch.tensor([0.0] * 9 + [offset] * 3 + [logit]))
    return VeilCorrector(net, VeilConfig(hidden=8, gate_low=low, gate_high=high))


def test_features_have_one_row_per_frame_and_read_any_size_alike():
    f = smooth_frames(3, side=128)
    feats = frame_features(f)
    assert feats.shape == (3, NUM_FEATURES) and feats.dtype == np.float32
    assert np.isfinite(feats).all()
    big = np.repeat(np.repeat(f, 2, axis=1), 2, axis=2)  # the same frames at 256x256
    np.testing.assert_allclose(frame_features(big), feats, atol=0.02)
    assert not np.allclose(frame_features(veil_of(f)), feats, atol=0.02)
    with pytest.raises(FrameError, match="uint8"):
        frame_features(f.astype(np.float32))
    with pytest.raises(FrameError, match=r"\(B, H, W, 3\)"):
        frame_features(f[0])


def test_a_closed_gate_returns_the_frames_untouched_and_an_open_one_applies_the_map():
    f = smooth_frames(2)
    out, gates = VeilCorrector(VeilNet(8), VeilConfig(hidden=8))(f)  # fresh net: logit 0
    assert out is f and np.all(gates == 0.0)
    out, gates = crafted(offset=0.2, logit=1.0)(f)  # halfway up the ramp
    np.testing.assert_allclose(gates, 0.5)
    y = f.astype(np.float64) / 255
    want = y + 0.5 * (np.clip(y + 0.2, 0, 1) - y)
    assert np.abs(out / 255 - want).max() <= 1 / 255 + 1e-9
    out, gates = crafted(offset=-0.3, logit=5.0)(f)
    assert np.all(gates == 1.0) and out.mean() < f.mean() - 40


def test_veil_files_round_trip_and_bad_ones_are_checkpoint_errors(tmp_path):
    corrector = crafted(offset=0.1, logit=3.0, low=0.5, high=1.5)
    corrector.record = {"protocol": "family-aware"}
    corrector.save(tmp_path / "v")
    again = VeilCorrector.load(tmp_path / "v")
    f = smooth_frames(2)
    assert np.array_equal(again(f)[0], corrector(f)[0])
    assert again.config == corrector.config and again.record == {"protocol": "family-aware"}
    cfg = json.loads((tmp_path / "v" / "veil.json").read_text())
    cfg["config"]["gate_high"] = 0.0
    (tmp_path / "v" / "veil.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="gate_high > gate_low"):
        VeilCorrector.load(tmp_path / "v")
    corrector.save(tmp_path / "w")
    (tmp_path / "w" / WEIGHTS_NAME).write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="safetensors"):
        VeilCorrector.load(tmp_path / "w")
    with pytest.raises(CheckpointError, match="outside"):
        VeilCorrector.load(tmp_path / "v", root=tmp_path / "w")
    with pytest.raises(ConfigError, match="gate_high > gate_low"):
        VeilConfig(gate_low=1.0, gate_high=1.0)


def test_the_fit_learns_to_lift_a_veil_and_to_leave_clean_frames_alone():
    clean = smooth_frames(96, seed=1)
    veiled = veil_of(clean)
    frames = np.concatenate([veiled, clean])
    rng = np.random.default_rng(0)
    idx = rng.integers(0, 32 * 32, (len(frames), 128))[..., None]
    pix = lambda f: np.take_along_axis(f.reshape(len(f), -1, 3), idx, axis=1)  # noqa: E731
    data = {
        "features": frame_features(frames),
        "inputs": pix(frames),
        "targets": pix(np.concatenate([clean, clean])),
        "branches": np.array([3] * 96 + [0] * 96),  # snow, then clean
        "veiled": np.array([True] * 96 + [False] * 96),
        "protocol": "family-aware",
        "veil_branches": ("snow",),
    }
    corrector = fit_veil(data, hidden=16, epochs=150, batch_size=32, lr=3e-3, progress=False)
    rec = corrector.record
    assert rec["val_mse"] < 0.25 * rec["val_identity_mse"]
    assert (
        rec["gate_opens_on"]["clean"] <= 1 / 96 + 1e-9
        and rec["gate_opens_on"]["veil_branches"] > 0.9
    )
    test_clean = smooth_frames(16, seed=2)
    restored, gates = corrector(veil_of(test_clean))
    err = lambda a: np.abs(a.astype(float) - test_clean).mean()  # noqa: E731
    assert gates.mean() > 0.5 and err(restored) < 0.5 * err(veil_of(test_clean))


def test_the_training_set_targets_clean_frames_only_for_veil_branches():
    clean = smooth_frames(24, side=32, seed=3)
    data = veil_training_set(clean, variants=2, seed=0, pixels=64, progress=False)
    assert data["features"].shape == (72, NUM_FEATURES)
    assert data["inputs"].shape == data["targets"].shape == (72, 64, 3)
    b = data["branches"]
    veiled = np.isin(b, [2, 3, 4])
    same = np.all(data["inputs"] == data["targets"], axis=(1, 2))
    assert np.all(same[~veiled]) and np.all(b[-24:] == 0)
    assert veiled.any() and not np.all(same[veiled])  # a veil branch's target is the clean frame
    assert np.array_equal(data["veiled"], veiled) and list(data["branch_names"])[0] == "clean"
    again = veil_training_set(clean, variants=2, seed=0, pixels=64, progress=False)
    assert all(np.array_equal(data[k], again[k]) for k in data)
    with pytest.raises(ConfigError, match="uint8"):
        veil_training_set(clean.astype(np.float32), progress=False)
    held = veil_training_set(clean, variants=2, seed=0, pixels=64, progress=False,
                             protocol="held-out", veil_branches=("simsiam", "pixmix"))  # fmt: skip
    names = list(held["branch_names"])
    assert names == ["clean", "gaussian_noise", "pixmix", "simsiam"]
    assert np.array_equal(held["veiled"], np.isin(held["branches"], [2, 3]))
    same = np.all(held["inputs"] == held["targets"], axis=(1, 2))
    assert np.all(same[~held["veiled"]]) and not np.all(same[held["veiled"]])
    with pytest.raises(ConfigError, match="not held-out corruption branches"):
        veil_training_set(clean, protocol="held-out", veil_branches=("snow",), progress=False)


# ---- FlowDec with a veil correction -------------------------------------------------------


def tiny_parts():
    codec = LatentCodec.from_config(
        CodecConfig(frame_size=32, block_out_channels=(8, 16), latent_channels=4,
                    norm_num_groups=8, scaling_factor=4.0),
        seed=0,
    )  # fmt: skip
    net = VelocityNet(
        VelocityNetConfig(latent_channels=4, block_out_channels=(8, 16), norm_num_groups=8,
                          attention=False),
        seed=0,
    )  # fmt: skip
    cents = ActionCentroids()
    for a in A:
        cents.update(a, np.random.default_rng(0).normal(size=(4, 4, 16, 16)))
    return codec, net, cents


def test_flowdec_applies_the_veil_before_encoding_and_saves_and_loads_it(tmp_path):
    codec, net, cents = tiny_parts()
    cfg = FlowDecConfig(steps=2, w_theta=1.0, veil_correction=True)
    with pytest.raises(ConfigError, match="veil_correction needs a fitted VeilCorrector"):
        FlowDec(codec, net, cents, cfg)
    fd = FlowDec(codec, net, cents, cfg, veil=crafted(offset=-0.3, logit=5.0))
    plain = FlowDec(codec, net, cents, cfg.replace(veil_correction=False))
    f = smooth_frames(2)
    seen, _, gates = fd.canonicalise(f)
    assert np.all(gates == 1.0) and seen.mean() < f.mean() - 40
    out = fd.decorrupt(f[0])
    assert fd.last_stats.veil_gate == 1.0 and plain.decorrupt(f[0]) is not None
    assert plain.last_stats.veil_gate == 0.0
    assert np.abs(out.astype(int) - plain.decorrupt(f[0])).mean() > 5  # the veil moved it
    assert "veil_correction=True" in repr(fd)
    fd.save_pretrained(tmp_path / "m")
    loaded = FlowDec.from_pretrained(tmp_path / "m")
    assert loaded.veil is not None and any(VEIL_SUBDIR in p for p in loaded.checkpoint_files)
    loaded.reset()
    fd.reset()
    assert np.abs(loaded.decorrupt(f[0]).astype(int) - fd.decorrupt(f[0])).max() <= 1
    assert FlowDec.from_pretrained(tmp_path / "m", veil_correction=False).veil is None
    plain.save_pretrained(tmp_path / "p")
    assert (
        json.loads((tmp_path / "p" / CONFIG_FILE).read_text())["flowdec"]["veil_correction"]
        is False
    )
    with pytest.raises(CheckpointError, match="veil"):
        FlowDec.from_pretrained(tmp_path / "p", veil_correction=True)


def test_fit_veil_command_writes_into_a_model_folder_and_switches_it_on(
    tmp_path, monkeypatch, capsys
):
    from flowdec import cli
    from flowdec.training import frames as frame_sources

    codec, net, cents = tiny_parts()
    FlowDec(codec, net, cents, FlowDecConfig(steps=2, w_theta=1.0)).save_pretrained(tmp_path / "m")
    seen = {}
    argv = ["fit-veil", "--data", str(tmp_path), "--model", str(tmp_path / "m"), "--frames",
            "32", "--variants", "1", "--epochs", "2", "--pixels", "16",
            "--threads", "1"]  # fmt: skip
    assert cli.main(argv) != 0  # no training.json: its protocol is not known
    assert "has no training.json" in capsys.readouterr().err
    assert not (tmp_path / "m" / VEIL_SUBDIR).exists() and not seen
    card = {"corruptions": {"protocol": "family-aware"}}
    (tmp_path / "m" / "training.json").write_text(json.dumps(card))
    assert cli.main([*argv, "--protocol", "held-out"]) != 0
    assert "its veil is fitted under its own protocol" in capsys.readouterr().err

    def fake_frames(directory, max_frames=None, seed=0, progress=True):
        seen.update(directory=directory, max_frames=max_frames)
        return smooth_frames(max_frames, seed=seed)

    monkeypatch.setattr(frame_sources, "collected_frames", fake_frames)
    assert cli.main(argv) == 0
    assert seen == {"directory": str(tmp_path), "max_frames": 32}
    meta = json.loads((tmp_path / "m" / CONFIG_FILE).read_text())
    assert meta["flowdec"]["veil_correction"] is True
    assert meta["extra"]["veil"]["frames"] == 32 and meta["extra"]["veil"]["variants"] == 1
    assert FlowDec.from_pretrained(tmp_path / "m").veil is not None
    assert meta["extra"]["veil"]["protocol"] == "family-aware"
    (tmp_path / "m" / "training.json").write_text(json.dumps({"corruptions": {}}))  # held-out
    assert cli.main(argv) == 0
    record = json.loads((tmp_path / "m" / CONFIG_FILE).read_text())["extra"]["veil"]
    assert record["protocol"] == "held-out" and record["veil_branches"] == ["pixmix", "simsiam"]
