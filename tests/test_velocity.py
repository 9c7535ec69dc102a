"""The velocity network: shapes, conditioning inputs, time scaling, typed errors."""

import pytest
import torch

from flowdec.actions import NUM_IDS
from flowdec.errors import ConfigError
from flowdec.velocity import VelocityNet, VelocityNetConfig, count_parameters


def tiny(**kw) -> VelocityNet:
    cfg = dict(
        latent_channels=4, block_out_channels=(16, 32), norm_num_groups=8, attention_head_dim=8
    )
    cfg.update(kw)
    return VelocityNet(VelocityNetConfig(**cfg), seed=0).eval()


def inputs(b=2, c=4, s=8):
    g = torch.Generator().manual_seed(0)
    return [torch.randn(b, c, s, s, generator=g) for _ in range(3)]


def test_shapes_and_input_channels():
    net = tiny()
    z_t, z_cur, diff = inputs()
    v = net(z_t, torch.tensor([0.1, 0.9]), z_cur, diff, torch.tensor([0, 3]))
    assert v.shape == z_t.shape
    assert net.unet.config.in_channels == 12 and net.unet.config.out_channels == 4
    assert net.unet.class_embedding.num_embeddings == NUM_IDS
    assert count_parameters(net) > 0


def test_conditioning_inputs_change_the_output():
    net = tiny()
    z_t, z_cur, diff = inputs()
    ids = torch.tensor([1, 2])
    with torch.no_grad():
        base = net(z_t, 0.5, z_cur, diff, ids)
        assert not torch.allclose(base, net(z_t, 0.5, z_cur, diff, torch.tensor([3, 4])))
        assert not torch.allclose(base, net(z_t, 0.3, z_cur, diff, ids))
        assert not torch.allclose(base, net(z_t, 0.5, z_cur + 1, diff, ids))
        assert not torch.allclose(base, net(z_t, 0.5, z_cur, diff + 1, ids))
        # diff None is condition c1: zeros
        assert torch.allclose(
            net(z_t, 0.5, z_cur, None, ids), net(z_t, 0.5, z_cur, torch.zeros_like(diff), ids)
        )


def test_time_is_scaled_before_the_sinusoidal_embedding():
    net = tiny(time_scale=1000.0)
    z_t, z_cur, diff = inputs(b=1)
    ids = torch.tensor([2])
    with torch.no_grad():
        ours = net(z_t, 0.25, z_cur, diff, ids)
        direct = net.unet(torch.cat([z_t, z_cur, diff], 1), torch.tensor([250.0]), class_labels=ids)
    assert torch.allclose(ours, direct.sample, atol=1e-6)


def test_seeded_init_is_reproducible_and_leaves_global_rng():
    state = torch.random.get_rng_state()
    a, b = tiny(), tiny()
    assert torch.equal(torch.random.get_rng_state(), state)
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(pa, pb)


def test_bad_inputs_raise_config_error():
    net = tiny()
    z_t, z_cur, diff = inputs()
    ids = torch.tensor([0, 1])
    with pytest.raises(ConfigError):
        net(z_t[:, :3], 0.5, z_cur[:, :3], None, ids)  # wrong channels
    with pytest.raises(ConfigError):
        net(torch.randn(2, 4, 7, 7), 0.5, torch.randn(2, 4, 7, 7), None, ids)  # not divisible
    with pytest.raises(ConfigError):
        net(z_t, 0.5, z_cur, None, torch.tensor([0, NUM_IDS]))  # id out of range
    with pytest.raises(ConfigError):
        net(z_t, torch.tensor([0.1, 0.2, 0.3]), z_cur, None, ids)  # t length
    with pytest.raises(ConfigError):
        net(z_t, 0.5, z_cur[:1], None, ids)


def test_config_round_trip_and_validation():
    cfg = VelocityNetConfig(latent_channels=8, block_out_channels=(32, 64))
    assert VelocityNetConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.downsample_factor == 2
    with pytest.raises(ConfigError):
        VelocityNetConfig.from_dict({**cfg.to_dict(), "bogus": 1})
    with pytest.raises(ConfigError):
        VelocityNetConfig(block_out_channels=(20, 40), norm_num_groups=16)
    with pytest.raises(ConfigError):
        VelocityNetConfig(time_scale=0)


def test_x1_residual_zero_output_reproduces_the_input_under_euler():
    """With r = 0 the velocity points at z_cur: Euler from any start lands exactly on it."""
    from flowdec.solver import EulerSolver

    net = tiny(prediction="x1_residual")
    torch.nn.init.zeros_(net.unet.conv_out.weight)
    torch.nn.init.zeros_(net.unet.conv_out.bias)
    z_t, z_cur, _ = inputs()
    ids = torch.tensor([0, 2])
    with torch.no_grad():
        for steps in (1, 5, 20):
            out = EulerSolver(steps).sample(z_t, lambda x, t: net(x, t, z_cur, None, ids))
            assert torch.allclose(out, z_cur, atol=1e-5), steps


def test_x1_residual_velocity_is_the_straight_line_to_the_estimate():
    plain = tiny()
    resid = tiny(prediction="x1_residual", t_clip=0.1)
    resid.load_state_dict(plain.state_dict())
    z_t, z_cur, diff = inputs()
    ids = torch.tensor([1, 3])
    t = torch.tensor([0.25, 0.95])  # the second is clipped: 1 - t -> 0.1
    with torch.no_grad():
        r = plain(z_t, t, z_cur, diff, ids)
        v = resid(z_t, t, z_cur, diff, ids)
    expected = (z_cur + r - z_t) / torch.tensor([0.75, 0.1]).view(-1, 1, 1, 1)
    assert torch.allclose(v, expected, atol=1e-5)


def test_prediction_field_validation_and_old_configs():
    old = VelocityNetConfig().to_dict()
    del old["prediction"], old["t_clip"]  # a config saved before the field existed
    assert VelocityNetConfig.from_dict(old).prediction == "velocity"
    with pytest.raises(ConfigError, match="prediction"):
        VelocityNetConfig(prediction="epsilon")
    with pytest.raises(ConfigError, match="t_clip"):
        VelocityNetConfig(t_clip=0.0)
