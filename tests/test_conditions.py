"""Conditions c1/c2/c3 of eq. 10 and the appendix schedule."""

import pytest
import torch

from flowdec.conditions import (
    Condition,
    build_conditions,
    condition_weights,
    epoch_progress,
    sample_conditions,
)
from flowdec.errors import ConfigError


@pytest.mark.parametrize("epoch", [0, 5, 10, 19])
def test_schedule_gives_the_appendix_weights(epoch):
    total = 20
    w1, w2, w3 = condition_weights(epoch_progress(epoch, total))
    assert w1 == pytest.approx(0.3)
    assert w2 == pytest.approx(0.7 * (1 - 0.8 * epoch / total))
    assert w3 == pytest.approx(0.7 * 0.8 * epoch / total)
    assert w1 + w2 + w3 == pytest.approx(1.0)


def test_schedule_end_points_and_errors():
    assert condition_weights(0.0) == pytest.approx((0.3, 0.7, 0.0))
    assert condition_weights(1.0) == pytest.approx((0.3, 0.14, 0.56))
    with pytest.raises(ConfigError):
        condition_weights(1.5)
    with pytest.raises(ConfigError):
        epoch_progress(20, 20)


def test_sampled_frequencies_follow_the_weights_and_the_seed():
    kinds = sample_conditions(40000, 0.5, torch.Generator().manual_seed(0))
    freq = [(kinds == k).float().mean().item() for k in (1, 2, 3)]
    assert freq == pytest.approx(condition_weights(0.5), abs=0.01)
    again = sample_conditions(40000, 0.5, torch.Generator().manual_seed(0))
    assert torch.equal(kinds, again)


def test_build_conditions_mixes_rows():
    g = torch.Generator().manual_seed(1)
    cur, prev_aug, prev_gt, prev_den = (torch.randn(3, 2, 4, 4, generator=g) for _ in range(4))
    kinds = torch.tensor([Condition.C1, Condition.C2, Condition.C3])
    ids = torch.tensor([2, 3, 4])
    cb = build_conditions(kinds, cur, prev_aug, prev_gt, ids, prev_den)
    assert torch.equal(cb.z_cur, cur)
    assert torch.equal(cb.diff[0], torch.zeros(2, 4, 4))
    assert torch.allclose(cb.diff[1], prev_aug[1] - prev_gt[1])
    assert torch.allclose(cb.diff[2], prev_aug[2] - prev_den[2])
    assert cb.action_ids.tolist() == [0, 3, 4]


def test_build_conditions_errors():
    z = torch.zeros(2, 1, 2, 2)
    ids = torch.tensor([1, 1])
    with pytest.raises(ConfigError):
        build_conditions(torch.tensor([3, 1]), z, z, z, ids)  # c3 without z_prev_denoised
    with pytest.raises(ConfigError):
        build_conditions(torch.tensor([4, 1]), z, z, z, ids)
    with pytest.raises(ConfigError):
        build_conditions(torch.tensor([1]), z, z, z, ids)
    with pytest.raises(ConfigError):
        build_conditions(torch.tensor([1, 2]), z, z[:, :, :1], z, ids)
