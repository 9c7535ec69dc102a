"""The linear probability path and the conditional flow-matching loss (paper eqs. 5-9).

Paper convention (not the release's reversed time): t = 0 is noise, t = 1 is data,
``z_t = t z1 + (1 - t) z0`` with ``z0 ~ N(0, I)`` and ``z1`` the clean current latent, and the
target velocity is the constant ``z1 - z0``. The loss of eq. 9 is
``|| z1 - z0 - v_theta(z_t, c_i, t) ||^2``, averaged over elements and batch.

The path never sees the model: :meth:`LinearPath.sample` returns a :class:`PathSample` and
:func:`cfm_loss` compares a predicted velocity with its target.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from flowdec.errors import ConfigError


@dataclass(frozen=True)
class PathSample:
    """One draw from the path. All latents (B, C, h, w); ``t`` is (B,).

    Attributes:
        z0: the noise end point.
        z1: the data end point (clean current latent).
        t: flow times in [0, 1].
        z_t: the point on the path, ``t z1 + (1 - t) z0``.
        target: the velocity to regress, ``z1 - z0``.
    """

    z0: torch.Tensor
    z1: torch.Tensor
    t: torch.Tensor
    z_t: torch.Tensor
    target: torch.Tensor


class LinearPath:
    """The straight (optimal-transport, sigma -> 0) path between noise and data."""

    def sample(self, z0: torch.Tensor, z1: torch.Tensor, t: torch.Tensor) -> PathSample:
        """Point and target velocity at times ``t`` (B,) between ``z0`` and ``z1`` (B, C, h, w)."""
        if z0.shape != z1.shape:
            raise ConfigError(f"z0 {tuple(z0.shape)} and z1 {tuple(z1.shape)} differ in shape")
        t = torch.as_tensor(t, dtype=z1.dtype, device=z1.device).reshape(-1)
        if t.shape[0] != z1.shape[0]:
            raise ConfigError(f"t has {t.shape[0]} entries for a batch of {z1.shape[0]}")
        tb = t.view(-1, *([1] * (z1.ndim - 1)))
        return PathSample(z0=z0, z1=z1, t=t, z_t=tb * z1 + (1 - tb) * z0, target=z1 - z0)


def sample_times(
    batch: int, generator: torch.Generator | None = None, device: torch.device | str = "cpu"
) -> torch.Tensor:
    """(batch,) flow times drawn uniformly from [0, 1) with ``generator`` (drawn on the CPU)."""
    return torch.rand(batch, generator=generator).to(device)


def cfm_loss(velocity: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Eq. 9: mean squared error between predicted ``velocity`` and ``target`` (scalar)."""
    if velocity.shape != target.shape:
        raise ConfigError(
            f"velocity {tuple(velocity.shape)} and target {tuple(target.shape)} differ in shape"
        )
    return torch.mean((velocity.float() - target.float()) ** 2)
