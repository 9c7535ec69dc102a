"""Linear path, CFM loss, Euler solver and the eq. 14 start point, with known answers."""

import math

import pytest
import torch

from flowdec.errors import ConfigError
from flowdec.path import LinearPath, cfm_loss, loss_weights, sample_times
from flowdec.solver import EulerSolver, start_point


def test_linear_path_end_points_and_target():
    g = torch.Generator().manual_seed(0)
    z0, z1 = torch.randn(3, 2, 4, 4, generator=g), torch.randn(3, 2, 4, 4, generator=g)
    ps = LinearPath().sample(z0, z1, torch.tensor([0.0, 0.25, 1.0]))
    assert torch.allclose(ps.z_t[0], z0[0]) and torch.allclose(ps.z_t[2], z1[2])
    assert torch.allclose(ps.z_t[1], 0.25 * z1[1] + 0.75 * z0[1])
    assert torch.allclose(ps.target, z1 - z0)
    with pytest.raises(ConfigError):
        LinearPath().sample(z0, z1[:, :1], torch.zeros(3))
    with pytest.raises(ConfigError):
        LinearPath().sample(z0, z1, torch.zeros(2))


def test_cfm_loss_is_the_mean_squared_error():
    v, target = torch.tensor([[1.0, 2.0]]), torch.tensor([[0.0, 4.0]])
    assert cfm_loss(v, target).item() == pytest.approx((1 + 4) / 2)
    assert cfm_loss(target, target).item() == 0.0
    with pytest.raises(ConfigError):
        cfm_loss(v, target.T)


def test_x1_weighting_is_the_error_of_the_implied_clean_estimate():
    g = torch.Generator().manual_seed(1)
    z0, z1, v = (torch.randn(4, 2, 3, 3, generator=g) for _ in range(3))
    t = torch.tensor([0.0, 0.3, 0.7, 0.95])
    ps = LinearPath().sample(z0, z1, t)
    x1_hat = ps.z_t + (1 - t).view(-1, 1, 1, 1) * v
    expected = torch.mean((x1_hat - z1) ** 2)
    assert cfm_loss(v, ps.target, loss_weights(t, "x1")).item() == pytest.approx(expected.item())
    assert loss_weights(t, "uniform") is None
    with pytest.raises(ConfigError, match="weighting"):
        loss_weights(t, "snr")
    with pytest.raises(ConfigError, match="one per sample"):
        cfm_loss(v, ps.target, torch.ones(3))


def test_sample_times_are_seeded_and_in_range():
    a = sample_times(100, torch.Generator().manual_seed(3))
    b = sample_times(100, torch.Generator().manual_seed(3))
    assert torch.equal(a, b) and a.min() >= 0 and a.max() < 1


def test_constant_velocity_is_exact_in_one_step():
    x0 = torch.tensor([[1.0, -2.0]])
    out = EulerSolver(steps=1).sample(x0, lambda x, t: torch.full_like(x, 3.0))
    assert torch.allclose(out, x0 + 3.0)


def test_velocity_3t2_integrates_to_t3():
    x0 = torch.zeros(2, 1)
    # Euler's left Riemann sum of 3t^2 over N steps is exactly (1 - 1/N)(1 - 1/(2N))
    out4 = EulerSolver(steps=4).sample(x0, lambda x, t: 3 * t[:, None] ** 2 * torch.ones_like(x))
    assert torch.allclose(out4, torch.full_like(x0, (1 - 1 / 4) * (1 - 1 / 8)))
    out = EulerSolver(steps=2000).sample(x0, lambda x, t: 3 * t[:, None] ** 2 * torch.ones_like(x))
    assert torch.allclose(out, torch.ones_like(x0), atol=1e-3)  # t^3 at t = 1


def test_linear_ode_gives_the_euler_product():
    out = EulerSolver(steps=10).sample(torch.ones(1, 1, dtype=torch.float64), lambda x, t: x)
    assert out.item() == pytest.approx((1 + 1 / 10) ** 10, rel=1e-12)
    assert out.item() < math.e


def test_solver_passes_batch_times_on_the_grid():
    seen = []

    def v(x, t):
        seen.append(t.clone())
        return torch.zeros_like(x)

    EulerSolver(steps=5).sample(torch.zeros(3, 2), v)
    assert [s.shape for s in seen] == [torch.Size([3])] * 5
    assert torch.allclose(torch.stack(seen)[:, 0], torch.tensor([0.0, 0.2, 0.4, 0.6, 0.8]))


def test_flow_to_a_target_is_exact_for_any_step_count():
    target = torch.tensor([[2.0, -1.0]])
    for steps in (1, 5, 20):
        out = EulerSolver(steps=steps).sample(
            torch.zeros(1, 2), lambda x, t: (target - x) / (1 - t[:, None])
        )
        assert torch.allclose(out, target, atol=1e-5)


def test_start_point_eq14_and_errors():
    z_cor, noise = torch.full((1, 2), 4.0), torch.full((1, 2), -2.0)
    assert torch.allclose(start_point(z_cor, noise, 0.95), 0.95 * noise + 0.05 * z_cor)
    assert torch.allclose(start_point(z_cor, noise, 0.0), z_cor)
    with pytest.raises(ConfigError):
        start_point(z_cor, noise, 1.5)
    with pytest.raises(ConfigError):
        start_point(z_cor, noise[:, :1])
    with pytest.raises(ConfigError):
        EulerSolver(steps=0)
    with pytest.raises(ConfigError):
        EulerSolver(steps=2).sample(torch.zeros(1, 2), lambda x, t: torch.zeros(1, 3))
