"""``flowdec calibrate``: w_theta as a quantile of the eq. 12 distances of clean pairs."""

import numpy as np
import pytest
import torch
from test_filter import C, StubField, tiny_codec, unit_centroids

from flowdec.actions import AtomicAction as A
from flowdec.codec import frames_to_tensor
from flowdec.data import FramePair
from flowdec.errors import ConfigError
from flowdec.filter import FlowDec, FlowDecConfig
from flowdec.training.calibrate import (
    calibration_record,
    clean_pair_distances,
    write_calibration,
)
from flowdec.velocity import VelocityNet, VelocityNetConfig


def pairs(n: int, seed: int = 0, action=A.FORWARD_25) -> list[FramePair]:
    rng = np.random.default_rng(seed)
    return [
        FramePair(
            action=action,
            current=rng.integers(0, 256, (16, 16, 3), dtype=np.uint8),
            previous=rng.integers(0, 256, (16, 16, 3), dtype=np.uint8),
        )
        for _ in range(n)
    ]


def test_distances_are_eq12_of_the_c1_outputs():
    # the stub's c1 reproduces its input latent, and the centroid is mean 0 / variance 1, so
    # w is the RMS of z_prev - z_cur of the codec's own latents
    codec = tiny_codec()
    fd = FlowDec(codec, StubField(), unit_centroids(), FlowDecConfig(steps=4, w_theta=np.inf))
    data = pairs(5)
    got = clean_pair_distances(fd, data, max_pairs=5, batch=2, progress=False)
    with torch.no_grad():
        cur = codec.encode(frames_to_tensor(np.stack([p.current for p in data])))
        prev = codec.encode(frames_to_tensor(np.stack([p.previous for p in data])))
    want = ((prev - cur) ** 2).flatten(1).mean(1).sqrt().numpy()
    np.testing.assert_allclose(got, want, rtol=1e-4)


def test_stop_pairs_are_skipped_and_the_cap_holds():
    fd = FlowDec(tiny_codec(), StubField(), unit_centroids(), FlowDecConfig(steps=2))
    data = pairs(3, action=A.STOP) + pairs(6, seed=1)
    assert clean_pair_distances(fd, data, max_pairs=4, batch=3, progress=False).shape == (4,)
    with pytest.raises(ConfigError, match="no non-STOP"):
        clean_pair_distances(fd, pairs(2, action=A.STOP), max_pairs=4, progress=False)


def test_a_model_without_the_temporal_filter_is_refused():
    cfg = FlowDecConfig(steps=2, temporal_filter=False)
    fd = FlowDec(tiny_codec(), StubField(), None, cfg)
    with pytest.raises(ConfigError, match="centroids"):
        clean_pair_distances(fd, pairs(2), max_pairs=2, progress=False)


def test_record_takes_the_quantile_and_rejects_bad_ones():
    d = np.arange(1, 101, dtype=np.float64)
    rec = calibration_record(d, 0.9, "somewhere")
    assert rec["w_theta"] == pytest.approx(np.quantile(d, 0.9))
    assert rec["pairs"] == 100 and rec["w_quantiles"]["0.5"] == pytest.approx(50.5)
    for q in (0.0, 1.0, 1.5):
        with pytest.raises(ConfigError, match="quantile"):
            calibration_record(d, q, "x")


def test_written_threshold_is_what_the_model_loads(tmp_path):
    net = VelocityNet(
        VelocityNetConfig(
            latent_channels=C, block_out_channels=(16,), attention=False, norm_num_groups=8
        ),
        seed=0,
    )
    FlowDec(tiny_codec(), net, unit_centroids(), FlowDecConfig(steps=2)).save_pretrained(tmp_path)
    rec = calibration_record(np.array([0.5, 1.0, 2.0, 4.0]), 0.5, "d")
    write_calibration(tmp_path, rec)
    loaded = FlowDec.from_pretrained(tmp_path)
    assert loaded.config.w_theta == pytest.approx(1.5)
    assert FlowDec.from_pretrained(tmp_path, w_theta=0.25).config.w_theta == 0.25
