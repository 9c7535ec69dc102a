"""Euler ODE solver over a velocity callable, and the eq. 14 start point.

The solver never sees the path or the network: it integrates ``dx/dt = velocity(x, t)`` with ``N``
equal Euler steps over [t0, t1] (default the whole of [0, 1], as the paper says: t_theta only moves
the start point). ``velocity`` receives ``x`` (B, ...) and ``t`` as a (B,) tensor and returns a
tensor shaped like ``x``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from flowdec.errors import ConfigError

Velocity = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

#: Euler step counts the paper reports (20 default; 5 and 10 faster settings).
STEP_SETTINGS: tuple[int, ...] = (5, 10, 20)


def start_point(z_cor: torch.Tensor, noise: torch.Tensor, t_theta: float = 0.95) -> torch.Tensor:
    """Eq. 14: ``z0' = t_theta z0 + (1 - t_theta) z_cor`` (shapes (B, C, h, w))."""
    if not 0.0 <= t_theta <= 1.0:
        raise ConfigError(f"t_theta must lie in [0, 1], got {t_theta}")
    if noise.shape != z_cor.shape:
        raise ConfigError(f"noise {tuple(noise.shape)} must match z_cor {tuple(z_cor.shape)}")
    return t_theta * noise + (1.0 - t_theta) * z_cor


@dataclass(frozen=True)
class EulerSolver:
    """Explicit Euler with ``steps`` equal steps from ``t0`` to ``t1``."""

    steps: int = 20
    t0: float = 0.0
    t1: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.steps, int) or self.steps < 1:
            raise ConfigError(f"steps must be a positive integer, got {self.steps!r}")
        if not self.t1 > self.t0:
            raise ConfigError(f"need t1 > t0, got t0={self.t0}, t1={self.t1}")

    def sample(self, x_init: torch.Tensor, velocity: Velocity) -> torch.Tensor:
        """Integrate from ``x_init`` (B, ...) at t0 to t1; returns x(t1), shaped like x_init."""
        x = x_init
        h = (self.t1 - self.t0) / self.steps
        b = x.shape[0]
        for i in range(self.steps):
            t = torch.full((b,), self.t0 + i * h, dtype=torch.float32, device=x.device)
            v = velocity(x, t)
            if v.shape != x.shape:
                raise ConfigError(f"velocity returned {tuple(v.shape)} for x {tuple(x.shape)}")
            x = x + h * v.to(x.dtype)
        return x
