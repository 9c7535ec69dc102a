"""The linear probability path and the conditional flow-matching loss (paper eqs. 5-9).

Paper convention (not the release's reversed time): t = 0 is noise, t = 1 is data,
``z_t = t z1 + (1 - t) z0`` with ``z0 ~ N(0, I)`` and ``z1`` the clean current latent, and the
target velocity is the constant ``z1 - z0``. The loss of eq. 9 is
``|| z1 - z0 - v_theta(z_t, c_i, t) ||^2``, averaged over elements and batch.

The path never sees the model: :meth:`LinearPath.sample` returns a :class:`PathSample` and
:func:`cfm_loss` compares a predicted velocity with its target.

Time weighting (:func:`loss_weights`): ``"uniform"`` is eq. 9. ``"x1"`` weights each sample by
``(1 - t)^2``, which on the straight path turns the velocity error into the error of the implied
data-point estimate: ``(1 - t)^2 |v - (z1 - z0)|^2 = |z_t + (1 - t) v - z1|^2``. Both have the
same minimiser at every ``t`` (the conditional mean velocity); they differ in which times the
network's capacity goes to (``"x1"`` gives low ``t``, where a clean estimate is hardest, the
largest share).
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


#: time weightings of the loss (see the module doc)
LOSS_WEIGHTINGS: tuple[str, ...] = ("uniform", "x1")


def loss_weights(t: torch.Tensor, weighting: str = "uniform") -> torch.Tensor | None:
    """Per-sample loss weights (B,) for flow times ``t`` (B,); None for ``"uniform"`` (eq. 9)."""
    if weighting == "uniform":
        return None
    if weighting == "x1":
        return (1.0 - t.float()) ** 2
    raise ConfigError(f"loss weighting must be one of {LOSS_WEIGHTINGS}, got {weighting!r}")


def cfm_loss(
    velocity: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None
) -> torch.Tensor:
    """Eq. 9: mean squared error between predicted ``velocity`` and ``target`` (scalar).

    ``weights`` (B,), if given, scales each sample's mean squared error (see :func:`loss_weights`).
    """
    if velocity.shape != target.shape:
        raise ConfigError(
            f"velocity {tuple(velocity.shape)} and target {tuple(target.shape)} differ in shape"
        )
    err = (velocity.float() - target.float()) ** 2
    if weights is None:
        return torch.mean(err)
    if weights.shape != (err.shape[0],):
        raise ConfigError(
            f"weights {tuple(weights.shape)} must be ({err.shape[0]},), one per sample"
        )
    return torch.mean(err.flatten(1).mean(1) * weights.to(err.device, err.dtype))
