"""The input blend: its bands, its files, its fit, FlowDec using it, and `flowdec fit-blend`."""

import json

import cv2
import numpy as np
import pytest
import torch

from flowdec.errors import CheckpointError, ConfigError, FrameError
from flowdec.filter import CONFIG_FILE, FlowDec, FlowDecConfig
from flowdec.input_blend import (
    BLEND_SUBDIR,
    BLEND_TERMS,
    FIRST_TERMS,
    NUM_BLOCK_FEATURES,
    WEIGHTS_NAME,
    BlendConfig,
    InputBlend,
    blend_features,
    blend_regressors,
    block_grid_features,
    combine,
    reapplied_jpeg,
)
from flowdec.training.fit_blend import blend_training_set, fit_blend
from flowdec.veil import frame_features
from tests.test_veil import crafted as crafted_veil
from tests.test_veil import smooth_frames, tiny_parts

#: the default config's regressors (the first five) and MLP inputs
NUM_TERMS = len(FIRST_TERMS)
NUM_FEATURES = BlendConfig().num_features


def textured(n: int, side: int = 32, seed: int = 0) -> np.ndarray:
    """Smooth frames with fine stripes: detail that a blur takes away."""
    base = smooth_frames(n, side, seed).astype(np.float32)
    stripes = 40 * (np.indices((side, side))[1] % 4 < 2)[None, ..., None]
    return np.clip(base + stripes, 0, 255).astype(np.uint8)


def blurred(frames: np.ndarray) -> np.ndarray:
    return np.stack([cv2.GaussianBlur(f, (0, 0), 1.5) for f in frames])


def crafted(logits: list[float], hidden: int = 8, band_side: int = 32, **settings) -> InputBlend:
    """A blend whose weights are sigmoid(logits) whatever the frame."""
    config = BlendConfig(hidden=hidden, band_side=band_side, **settings)
    net = InputBlend.build_net(config)
    with torch.no_grad():
        net.mlp[-1].bias.copy_(torch.tensor(logits))
    return InputBlend(net, config)


@pytest.mark.parametrize("shape", [(32, 32), (48, 80)])
def test_the_three_bands_add_up_to_the_difference_and_the_weights_span_restored_to_source(shape):
    src = textured(3, side=max(shape))[:, : shape[0], : shape[1]].copy()
    res = blurred(src)
    regs = blend_regressors(src, res, BlendConfig(band_side=32))
    assert regs.shape == (3, NUM_TERMS, *shape, 3) and regs.dtype == np.float32
    d = src.astype(np.float32) - res.astype(np.float32)
    np.testing.assert_allclose(regs[:, :3].sum(axis=1), d, atol=1e-3)
    assert np.abs(regs[:, 0]).mean() > np.abs(regs[:, 2]).mean()  # the stripes are fine detail
    back = combine(res, regs, np.tile(np.float32([1, 1, 1, 0, 0]), (3, 1)))
    assert np.abs(back.astype(int) - src).max() <= 1
    assert np.array_equal(combine(res, regs, np.zeros((3, NUM_TERMS), np.float32)), res)
    assert np.abs(regs[:, 4]).max() == 0  # no raw frame: the raw term is zero
    raw = np.clip(src.astype(int) + 30, 0, 255).astype(np.uint8)
    regs = blend_regressors(src, res, BlendConfig(band_side=32), raw=raw)
    back = combine(res, regs, np.ones((3, NUM_TERMS), np.float32) * np.float32([1, 1, 1, 0, 1]))
    assert np.abs(back.astype(int) - raw).max() <= 1  # all of the raw frame


def test_the_smooth_term_sees_block_edges_and_nothing_on_a_flat_frame():
    flat = np.full((1, 32, 32, 3), 120, np.uint8)
    blocks = np.kron(np.random.default_rng(0).integers(100, 140, (4, 4)), np.ones((8, 8)))
    blocky = np.repeat(blocks[None, ..., None], 3, axis=3).astype(np.uint8)
    cfg = BlendConfig(band_side=32)
    assert np.abs(blend_regressors(flat, flat, cfg)[:, 3]).max() < 1e-3
    assert np.abs(blend_regressors(blocky, blocky, cfg)[:, 3]).mean() > 0.3


def jpeg(frames: np.ndarray, quality: int) -> np.ndarray:
    def one(f: np.ndarray) -> np.ndarray:
        ok, buf = cv2.imencode(".jpg", f, [cv2.IMWRITE_JPEG_QUALITY, quality])
        assert ok
        return cv2.imdecode(buf, cv2.IMREAD_COLOR)

    return np.stack([one(f) for f in frames])


def camera_like(n: int, side: int, seed: int = 0) -> np.ndarray:
    """Colour gradients with soft texture and no edge that could fall on a block grid."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:side, 0:side] / side
    base = 60 + 120 * (rng.uniform(0, 1, (n, 1, 1, 3)) * xx[..., None] + 0.5 * yy[..., None])
    texture = np.stack([cv2.GaussianBlur(t, (0, 0), 1.5) for t in rng.normal(0, 30, base.shape)])
    return np.clip(base + texture, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("side", [64, 72])
def test_block_grid_features_see_a_jpeg_grid_and_not_noise_or_a_camera_frame(side):
    clean = camera_like(4, side, seed=1)
    noisy = np.clip(clean + np.random.default_rng(0).normal(0, 25, clean.shape), 0, 255)
    feats = {
        "clean": block_grid_features(clean),
        "noise": block_grid_features(noisy.astype(np.uint8)),
        "jpeg": block_grid_features(jpeg(clean, 10)),
    }
    assert all(f.shape == (4, NUM_BLOCK_FEATURES) and f.dtype == np.float32 for f in feats.values())
    assert feats["jpeg"][:, :2].min() > 1.0  # luma steps across the 8-pixel grid
    assert np.abs(feats["clean"][:, :2]).max() < 0.3 and np.abs(feats["noise"][:, :4]).max() < 0.2
    assert np.median(feats["jpeg"][:, 2:4]) > 1.0 > np.abs(feats["clean"][:, 2:4]).max()
    tiny = block_grid_features(np.zeros((2, 8, 8, 3), np.uint8))  # no grid line inside
    assert np.isfinite(tiny).all()
    with pytest.raises(FrameError, match="block grid"):
        block_grid_features(clean.astype(np.float32))


def test_terms_and_block_features_are_saved_settings_that_old_files_read_as_before(tmp_path):
    f = textured(2)
    no_raw = crafted([9.0] * 5, terms=("low", "mid", "high", "smooth"))
    _, w = no_raw(f, blurred(f), frame_features(f), raw=f // 2)
    assert np.all(w[:, 4] == 0) and np.all(w[:, :4] > 0.99)
    blocks = crafted([0.0] * 5, block_features=True)
    assert blocks.config.num_features == NUM_FEATURES + NUM_BLOCK_FEATURES
    blocks.save(tmp_path / "b")
    back = InputBlend.load(tmp_path / "b")
    assert back.config == blocks.config
    assert back.net.feature_mean.shape == (blocks.config.num_features,)
    regs = blend_regressors(f, f, blocks.config)
    with pytest.raises(FrameError, match="block features need"):
        blend_features(frame_features(f), regs, blocks.config)
    saved = json.loads((tmp_path / "b" / "blend.json").read_text())
    later = ("block_features", "terms", "regressors", "deblock_quality", "deblock_stride",
             "deblock_gate")  # fmt: skip
    for key in later:  # a blend.json written before these settings
        saved["config"].pop(key)
    old = BlendConfig.from_dict(saved["config"], saved=True)
    assert old.block_features is False and old.terms == old.regressors == FIRST_TERMS
    for bad in (("low", "low"), ("glow",), (), ("low", "veil")):
        with pytest.raises(ConfigError, match="blend terms"):
            BlendConfig(terms=bad)
    for bad in (FIRST_TERMS[:4], (*FIRST_TERMS, "deblock", "veil"), (*FIRST_TERMS, "glow")):
        with pytest.raises(ConfigError, match="blend regressors"):
            BlendConfig(regressors=bad)
    with pytest.raises(ConfigError, match="deblock_quality"):
        BlendConfig(deblock_stride=3)


def test_bad_frames_and_settings_get_typed_errors():
    f = textured(2)
    with pytest.raises(FrameError, match="differ"):
        blend_regressors(f, f[:, :16], BlendConfig())
    with pytest.raises(FrameError, match="uint8 restored"):
        blend_regressors(f, f.astype(np.float32), BlendConfig())
    with pytest.raises(FrameError, match="raw"):
        blend_regressors(f, f, BlendConfig(), raw=f[:1])
    with pytest.raises(FrameError, match="frame statistics"):
        crafted([0, 0, 0, 0, 0])(f, f, np.zeros((2, 5), np.float32))
    for bad in ({"band_sigma": 0.0}, {"bilateral_diameter": 40}, {"band_side": 4}):
        with pytest.raises(ConfigError):
            BlendConfig(**bad)


def test_blend_files_round_trip_and_bad_ones_are_checkpoint_errors(tmp_path):
    blend = crafted([1.0, -1.0, 2.0, 0.5, -0.5])
    blend.record = {"protocol": "family-aware"}
    blend.save(tmp_path / "b")
    back = InputBlend.load(tmp_path / "b")
    feats = np.random.default_rng(0).normal(size=(3, NUM_FEATURES)).astype(np.float32)
    np.testing.assert_allclose(back.weights(feats), blend.weights(feats), atol=1e-6)
    assert back.record == {"protocol": "family-aware"} and back.config == blend.config
    (tmp_path / "b" / WEIGHTS_NAME).write_bytes(b"junk")
    with pytest.raises(CheckpointError):
        InputBlend.load(tmp_path / "b")
    with pytest.raises(CheckpointError, match="outside"):
        InputBlend.load(tmp_path / "b", root=tmp_path / "elsewhere")


def synthetic_set(n: int = 96, pixels: int = 256, seed: int = 0) -> dict[str, np.ndarray]:
    """A restoration that blurs every frame; half the sources are clean (give the detail back),
    half carry heavy noise (keep the restoration)."""
    rng = np.random.default_rng(seed)
    clean = textured(n, seed=seed)
    noisy = np.clip(clean + rng.normal(0, 40, clean.shape), 0, 255).astype(np.uint8)
    branch = np.arange(n) % 2
    src = np.where(branch[:, None, None, None] == 1, noisy, clean)
    res = blurred(clean)
    cfg = BlendConfig(band_side=32)
    regs = blend_regressors(src, res, cfg)
    idx = rng.integers(0, 32 * 32, (n, pixels))
    flat = regs.reshape(n, NUM_TERMS, -1, 3)
    err = (clean.astype(np.float32) - res).reshape(n, -1, 3)
    return {
        "features": blend_features(frame_features(src), regs, cfg),
        "regressors": np.take_along_axis(flat, idx[:, None, :, None], 2).transpose(0, 2, 1, 3),
        "errors": np.take_along_axis(err, idx[..., None], 1),
        "branches": branch,
        "branch_names": np.asarray(["clean", "noise"]),
    }


def test_the_fit_gives_detail_back_to_clean_frames_and_keeps_noise_out():
    data = synthetic_set()
    blend = fit_blend(data, BlendConfig(hidden=16, band_side=32), epochs=60, lr=5e-3,
                      batch_size=32, val_share=0.25, progress=False)  # fmt: skip
    held = blend.record["held_back"]
    assert held["clean"]["psnr_blend"] > held["clean"]["psnr_restored"] + 5
    assert held["noise"]["psnr_blend"] > held["noise"]["psnr_restored"] - 0.2
    w_clean, w_noise = held["clean"]["median_weights"], held["noise"]["median_weights"]
    assert w_clean["high"] > w_noise["high"] + 0.4 and w_noise["high"] < 0.3
    with pytest.raises(ConfigError):
        fit_blend(data, epochs=0)
    with pytest.raises(ConfigError, match="features and 5 regressors per frame"):
        fit_blend(data, BlendConfig(band_side=32, block_features=True), epochs=1, progress=False)
    masked = fit_blend(data, BlendConfig(hidden=16, band_side=32, terms=("low", "mid", "high")),
                       epochs=5, batch_size=32, progress=False)  # fmt: skip
    assert all(row["median_weights"]["raw"] == 0 and row["median_weights"]["smooth"] == 0
               for row in masked.record["held_back"].values())  # fmt: skip


def test_the_training_set_pairs_each_restoration_with_its_clean_frame():
    codec, net, cents = tiny_parts()
    fd = FlowDec(codec, net, cents, FlowDecConfig(steps=2, w_theta=1.0, temporal_filter=False))
    frames = textured(6)
    data = blend_training_set(fd, frames, "held-out", variants=1, pixels=32, chunk=4,
                              config=BlendConfig(band_side=32), progress=False)  # fmt: skip
    assert data["features"].shape == (12, NUM_FEATURES)
    assert data["regressors"].shape == (12, 32, NUM_TERMS, 3)
    assert data["errors"].shape == (12, 32, 3)
    assert list(data["branch_names"]) == ["clean", "gaussian_noise", "pixmix", "simsiam"]
    assert np.all(data["branches"][6:] == 0)  # the clean copies come last
    # a clean copy's source is the frame itself (no canonicalisation in this model): the three
    # bands sum to clean - restored
    np.testing.assert_allclose(
        data["regressors"][6:, :, :3].astype(np.float32).sum(axis=2),
        data["errors"][6:].astype(np.float32), atol=0.2,
    )  # fmt: skip
    again = blend_training_set(fd, frames, "held-out", variants=1, pixels=32, chunk=4,
                               config=BlendConfig(band_side=32), progress=False)  # fmt: skip
    np.testing.assert_allclose(
        again["errors"].astype(np.float32), data["errors"].astype(np.float32), atol=1.0
    )
    with pytest.raises(ConfigError, match="family settings"):
        blend_training_set(fd, frames, "held-out", family={"p_snow": 0.5}, progress=False)


def test_flowdec_blends_after_decoding_records_the_weights_and_saves_and_loads_it(tmp_path):
    codec, net, cents = tiny_parts()
    cfg = FlowDecConfig(steps=2, w_theta=1.0, input_blend=True)
    with pytest.raises(ConfigError, match="input_blend needs a fitted InputBlend"):
        FlowDec(codec, net, cents, cfg)
    to_source = FlowDec(codec, net, cents, cfg, blend=crafted([9.0, 9.0, 9.0, -9.0, 9.0]))
    none = FlowDec(codec, net, cents, cfg, blend=crafted([-30.0] * 5))
    plain = FlowDec(codec, net, cents, cfg.replace(input_blend=False))
    f = textured(2)
    out = to_source.decorrupt(f[0])
    assert np.abs(out.astype(int) - f[0]).max() <= 1  # all of the encoded frame came back
    assert to_source.last_stats.blend_weights[0] > 0.99
    assert to_source.last_stats.blend_weights[3] < 0.01
    assert np.abs(none.decorrupt(f[0]).astype(int) - plain.decorrupt(f[0])).max() <= 1
    assert plain.last_stats.blend_weights is None and "input_blend=True" in repr(to_source)
    # a squeezed frame is stretched before encoding: the raw term decides which one comes back
    squeezed = (f[0] * 0.25 + 100).astype(np.uint8)
    for raw_logit, back_to in ((-9.0, "stretched"), (9.0, "raw")):
        fd = FlowDec(codec, net, cents, cfg.replace(canonicalise="contrast"),
                     blend=crafted([9.0, 9.0, 9.0, -9.0, raw_logit]))  # fmt: skip
        stretched = fd.canonicalise(squeezed[None])[0][0]
        assert np.abs(stretched.astype(int) - squeezed).mean() > 4
        want = stretched if back_to == "stretched" else squeezed
        assert np.abs(fd.decorrupt(squeezed).astype(int) - want).max() <= 1
    to_source.save_pretrained(tmp_path / "m")
    loaded = FlowDec.from_pretrained(tmp_path / "m")
    assert loaded.blend is not None and any(BLEND_SUBDIR in p for p in loaded.checkpoint_files)
    assert FlowDec.from_pretrained(tmp_path / "m", input_blend=False).blend is None
    plain.save_pretrained(tmp_path / "p")
    meta = json.loads((tmp_path / "p" / CONFIG_FILE).read_text())
    assert meta["flowdec"]["input_blend"] is False
    with pytest.raises(CheckpointError, match="no blend/ folder"):
        FlowDec.from_pretrained(tmp_path / "p", input_blend=True)


def test_flowdec_blends_at_a_frame_size_other_than_the_working_one():
    codec, net, cents = tiny_parts()
    cfg = FlowDecConfig(steps=2, w_theta=1.0, input_blend=True)
    fd = FlowDec(codec, net, cents, cfg, blend=crafted([9.0, 9.0, 9.0, -9.0, 9.0]))
    f = textured(1, side=48)[0]
    assert np.abs(fd.decorrupt(f).astype(int) - f).max() <= 1


def test_fit_blend_command_uses_the_folder_protocol_and_switches_the_blend_on(
    tmp_path, monkeypatch, capsys
):
    from flowdec import cli
    from flowdec.training import frames as frame_sources

    codec, net, cents = tiny_parts()
    FlowDec(codec, net, cents, FlowDecConfig(steps=2, w_theta=1.0)).save_pretrained(tmp_path / "m")
    argv = ["fit-blend", "--model", str(tmp_path / "m"), "--data", "A", "B", "--frames", "8",
            "4", "--variants", "1", "--epochs", "2", "--pixels", "16", "--threads", "1",
            "--backend", "torch", "--hidden", "8", "--no-progress"]  # fmt: skip
    assert cli.main(argv) != 0
    assert "no training.json" in capsys.readouterr().err
    (tmp_path / "m" / "training.json").write_text(json.dumps({"steps": 1}))  # before protocols
    assert cli.main([*argv, "--family-set", "p_snow=0.5"]) != 0
    assert "does not apply" in capsys.readouterr().err
    seen = []

    def fake_frames(directory, max_frames=None, seed=0, progress=True):
        seen.append((directory, max_frames))
        side = 32 if directory == "A" else 48
        return textured(max_frames, side=side, seed=seed)

    monkeypatch.setattr(frame_sources, "collected_frames", fake_frames)
    assert cli.main(argv) == 0
    assert seen == [("A", 8), ("B", 4)]
    meta = json.loads((tmp_path / "m" / CONFIG_FILE).read_text())
    record = meta["extra"]["input_blend"]
    assert meta["flowdec"]["input_blend"] is True and record["protocol"] == "held-out"
    assert record["rows"] == (8 + 4) * 2 and record["frames"] == [8, 4]
    loaded = FlowDec.from_pretrained(tmp_path / "m").blend
    assert loaded.config.regressors == loaded.config.terms == BLEND_TERMS  # all by default
    assert cli.main([*argv, "--terms", "low", "mid", "high", "veil"]) == 0
    loaded = FlowDec.from_pretrained(tmp_path / "m").blend
    assert loaded.config.regressors == (*FIRST_TERMS, "veil")
    assert loaded.config.terms == ("low", "mid", "high", "veil")


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0**2 / mse))


def test_the_deblock_term_lifts_a_jpeg_frame_and_is_zero_where_no_grid_shows():
    clean = camera_like(4, 64, seed=2)
    blocky = jpeg(clean, 10)
    cfg = BlendConfig(band_side=32, regressors=BLEND_TERMS, terms=BLEND_TERMS, deblock_quality=10)
    regs = blend_regressors(blocky, blocky, cfg)
    assert regs.shape == (4, len(BLEND_TERMS), 64, 64, 3)
    deblocked = np.clip(np.rint(blocky + regs[:, BLEND_TERMS.index("deblock")]), 0, 255)
    assert psnr(deblocked, clean) > psnr(blocky, clean) + 0.3
    assert np.abs(blend_regressors(clean, clean, cfg)[:, BLEND_TERMS.index("deblock")]).max() == 0
    # one unshifted encoding is the frame's own RGB JPEG (blocks are coded independently; the
    # chroma upsampling reads across the last block's edge, where the borders differ)
    frame = camera_like(1, 48, seed=3)[0][:, :32].copy()
    own = cv2.cvtColor(jpeg(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)[None], 30)[0], cv2.COLOR_BGR2RGB)
    once = reapplied_jpeg(frame, quality=30, stride=8)
    assert once.shape == (48, 32, 3) and once.dtype == np.float32
    assert np.abs(once - own)[:40, :24].max() <= 0.5


def test_the_veil_term_takes_back_the_veil_correction_and_keeps_the_stretch():
    codec, net, cents = tiny_parts()
    cfg = FlowDecConfig(steps=2, w_theta=1.0, input_blend=True, veil_correction=True,
                        canonicalise="contrast")  # fmt: skip
    squeezed = (textured(1)[0] * 0.25 + 100).astype(np.uint8)
    veil = crafted_veil(offset=-0.3, logit=5.0)
    regressors = (*FIRST_TERMS, "veil")

    def blended(raw: float, veil_back: float) -> FlowDec:
        blend = crafted([9.0, 9.0, 9.0, -9.0, raw, veil_back], regressors=regressors,
                        terms=regressors)  # fmt: skip
        return FlowDec(codec, net, cents, cfg, veil=veil, blend=blend)

    fd = blended(-9.0, -9.0)
    source, _, gates, _, canonical = fd.prepare(squeezed[None])
    assert gates[0] == 1.0 and np.abs(canonical.astype(int) - squeezed).mean() > 4
    assert np.abs(source.astype(int) - canonical).mean() > 20  # the veil map moved it
    for (raw, veil_back), want in (
        ((-9.0, -9.0), source[0]),
        ((-9.0, 9.0), canonical[0]),
        ((9.0, -9.0), squeezed),
    ):
        fd = blended(raw, veil_back)
        assert np.abs(fd.decorrupt(squeezed).astype(int) - want).max() <= 1
        assert len(fd.last_stats.blend_weights) == len(regressors)
