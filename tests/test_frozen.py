"""Frozen TorchScript graphs give the eager networks' answers, per shape, with the same checks."""

import numpy as np
import pytest
import torch

from flowdec.actions import AtomicAction as A
from flowdec.baselines.dpm import DecDPM, DPMConfig, DPMModel
from flowdec.centroids import ActionCentroids
from flowdec.codec import CodecConfig, LatentCodec, frames_to_tensor
from flowdec.errors import ConfigError, FrameError
from flowdec.filter import FlowDec, FlowDecConfig
from flowdec.frozen import FrozenCodec, FrozenGraphs, FrozenVelocity, freezable
from flowdec.velocity import VelocityNet, VelocityNetConfig

C = 4
NET = VelocityNetConfig(
    latent_channels=C, block_out_channels=(8, 16), norm_num_groups=8, attention=True,
    attention_head_dim=8,
)  # fmt: skip


def tiny_codec() -> LatentCodec:
    cfg = CodecConfig(
        frame_size=16, block_out_channels=(8, 16), latent_channels=C, norm_num_groups=8,
        scaling_factor=4.0, shift=0.1,
    )  # fmt: skip
    return LatentCodec.from_config(cfg, seed=0).eval()


def frames(n: int, seed: int = 0, side: int = 16) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, side, side, 3), dtype=np.uint8)


def test_frozen_velocity_matches_eager_for_each_shape_and_prediction():
    g = torch.Generator().manual_seed(0)
    for prediction in ("velocity", "x1_residual"):
        net = VelocityNet(NET.__class__(**{**NET.to_dict(), "prediction": prediction}), seed=0)
        net.eval()
        frozen = FrozenVelocity(net)
        for b, side in ((1, 8), (3, 8), (2, 12)):
            z_t, z_cur, diff = (torch.randn(b, C, side, side, generator=g) for _ in range(3))
            t = torch.rand(b, generator=g)
            ids = torch.randint(0, NET.num_action_ids, (b,), generator=g)
            with torch.no_grad():
                want = net(z_t, t, z_cur, diff, ids)
                got = frozen(z_t, t, z_cur, diff, ids)
                want_c1, got_c1 = (
                    net(z_t, 0.5, z_cur, None, ids),
                    frozen(z_t, 0.5, z_cur, None, ids),
                )
            torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)
            torch.testing.assert_close(got_c1, want_c1, rtol=1e-4, atol=1e-4)
        assert len(frozen.graphs) == 3  # one graph per input signature


def test_frozen_velocity_checks_inputs_like_the_eager_net():
    frozen = FrozenVelocity(VelocityNet(NET, seed=0).eval())
    z = torch.zeros(1, C, 8, 8)
    with pytest.raises(ConfigError, match="action ids"):
        frozen(z, 0.5, z, None, torch.tensor([99]))
    with pytest.raises(ConfigError, match="z_cur"):
        frozen(z, 0.5, torch.zeros(1, C, 4, 4), None, torch.tensor([0]))
    with pytest.raises(ConfigError, match="divisible"):
        frozen(torch.zeros(1, C, 7, 7), 0.5, torch.zeros(1, C, 7, 7), None, torch.tensor([0]))


def test_frozen_codec_matches_eager_and_checks_inputs():
    codec = tiny_codec()
    frozen = FrozenCodec(codec)
    x = frames_to_tensor(frames(2))
    with torch.no_grad():
        torch.testing.assert_close(frozen.encode(x), codec.encode(x), rtol=1e-4, atol=1e-4)
        z = codec.encode(x)
        torch.testing.assert_close(frozen.decode(z), codec.decode(z), rtol=1e-4, atol=1e-4)
        assert float(frozen.decode(z * 100).abs().max()) <= 1.0  # clipped like decode
    with pytest.raises(FrameError, match="images of shape"):
        frozen.encode(torch.zeros(1, 1, 16, 16))
    with pytest.raises(FrameError, match="latents of shape"):
        frozen.decode(torch.zeros(1, C + 1, 8, 8))


def test_graph_cache_keeps_the_most_recent_signatures():
    graphs = FrozenGraphs(torch.nn.Conv2d(3, 2, 3, padding=1), max_graphs=2)
    for side in (4, 6, 4, 8):
        graphs(torch.ones(1, 3, side, side))
    assert len(graphs) == 2
    assert [k[0][0][2] for k in graphs._graphs] == [4, 8]  # 6 was the least recently used
    with pytest.raises(ValueError, match="max_graphs"):
        FrozenGraphs(torch.nn.Identity(), max_graphs=0)


def test_freezable_only_on_cpu_float32():
    assert freezable("cpu", torch.float32)
    assert not freezable("cpu", torch.bfloat16)
    assert not freezable("cuda", torch.float32)


def unit_centroids(side: int) -> ActionCentroids:
    c = ActionCentroids()
    ones = np.ones((1, C, side, side))
    c.update(A.FORWARD_25, np.concatenate([ones, -ones]))
    return c


def test_flowdec_outputs_do_not_depend_on_frozen_graphs():
    f = frames(3)
    outs = {}
    for frozen in (False, True):
        fd = FlowDec(
            tiny_codec(),
            VelocityNet(NET, seed=0),
            unit_centroids(8),
            FlowDecConfig(steps=3, w_theta=0.0, frozen_graphs=frozen),
        )
        assert isinstance(fd.velocity, FrozenVelocity) == frozen
        seq = [fd.decorrupt(f[0]), fd.decorrupt(f[1], A.FORWARD_25)]
        assert fd.last_stats.c3_ran
        seq.append(fd.decorrupt_batch(f, [None, None, None]))
        outs[frozen] = seq
    for eager, frozen in zip(outs[False], outs[True], strict=True):
        assert np.abs(eager.astype(int) - frozen.astype(int)).max() <= 1


def test_a_stub_velocity_field_stays_eager():
    def stub(z_t, t, z_cur, diff, action_ids):
        return z_cur - z_t

    cfg = FlowDecConfig(steps=2, temporal_filter=False, frozen_graphs=True)
    fd = FlowDec(tiny_codec(), stub, None, cfg)
    assert fd.velocity is stub and isinstance(fd._codec, FrozenCodec)


def test_dec_dpm_outputs_do_not_depend_on_frozen_graphs():
    unet = VelocityNetConfig(
        latent_channels=C, block_out_channels=(16, 32), attention=False, norm_num_groups=8
    )
    outs = []
    for frozen in (False, True):
        model = DPMModel(DPMConfig(unet=unet, num_train_timesteps=100), seed=0)
        dec = DecDPM(model, tiny_codec(), frozen_graphs=frozen)
        outs.append(dec.decorrupt_batch(frames(2)))
    assert np.abs(outs[0].astype(int) - outs[1].astype(int)).max() <= 1
