"""The conditions c1/c2/c3 of eq. 10 and the appendix's training schedule.

Each condition is a triple ``[z_cur, diff, action id]`` fed to the velocity network:

- c1 = [z_cur_aug, 0, 0]                              single frame (zeros, action id 0 = none)
- c2 = [z_cur_aug, z_prev_aug - z_prev_gt, a]          teacher forcing with the true previous frame
- c3 = [z_cur_aug, z_prev_aug - z_prev_denoised, a]    the model's own decorruption of the
                                                       *previous* augmented frame (the release
                                                       wrongly decorrupted the current one)

The diff is the corruption feature of the previous frame: its corrupted latent minus a clean
estimate of it (eq. 10's sign). At inference c3 uses ``z_prev_cor - z_prev_dec``.

Schedule (appendix B): c1 has probability 0.3 always; c2 0.7 (1 - 0.8 p) and c3 0.7 * 0.8 p with
training progress p = epoch / total_epochs in [0, 1] (or step / total_steps). Conditions are drawn
per sample (the release draws one per batch; both are fine).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import torch

from flowdec.errors import ConfigError


class Condition(enum.IntEnum):
    """Which condition of eq. 10 a sample uses."""

    C1 = 1
    C2 = 2
    C3 = 3


#: c1's fixed share and the fraction of the rest that moves from c2 to c3 over training.
C1_WEIGHT = 0.3
C3_MAX_SHARE = 0.8


def condition_weights(progress: float) -> tuple[float, float, float]:
    """(w_c1, w_c2, w_c3) at training progress ``progress`` = e / E in [0, 1]; they sum to 1."""
    if not 0.0 <= progress <= 1.0:
        raise ConfigError(f"training progress must lie in [0, 1], got {progress}")
    rest = 1.0 - C1_WEIGHT
    w3 = rest * C3_MAX_SHARE * progress
    return (C1_WEIGHT, rest - w3, w3)


def epoch_progress(epoch: int, total_epochs: int) -> float:
    """e / E for 0-based epoch ``epoch`` of ``total_epochs``."""
    if total_epochs < 1 or not 0 <= epoch < total_epochs:
        raise ConfigError(f"epoch must lie in 0..{total_epochs - 1}, got {epoch}")
    return epoch / total_epochs


def sample_conditions(
    batch: int, progress: float, generator: torch.Generator | None = None
) -> torch.Tensor:
    """(batch,) long tensor of :class:`Condition` values drawn with the schedule's weights."""
    w = torch.tensor(condition_weights(progress), dtype=torch.float64)
    draws = torch.multinomial(w, batch, replacement=True, generator=generator)
    return draws + 1


@dataclass(frozen=True)
class ConditionBatch:
    """Network inputs for a batch of conditions (latents (B, C, h, w), ids (B,))."""

    z_cur: torch.Tensor
    diff: torch.Tensor
    action_ids: torch.Tensor
    kinds: torch.Tensor


def build_conditions(
    kinds: torch.Tensor,
    z_cur_aug: torch.Tensor,
    z_prev_aug: torch.Tensor,
    z_prev_gt: torch.Tensor,
    action_ids: torch.Tensor,
    z_prev_denoised: torch.Tensor | None = None,
) -> ConditionBatch:
    """Mix c1/c2/c3 per sample.

    Args:
        kinds: (B,) :class:`Condition` values.
        z_cur_aug, z_prev_aug, z_prev_gt: (B, C, h, w) latents.
        action_ids: (B,) embedding ids of the action from the previous frame to the current.
        z_prev_denoised: (B, C, h, w) the model's own no-grad decorruption of ``z_prev_aug``;
            required where any kind is c3 (other rows are ignored).
    """
    kinds = kinds.to(z_cur_aug.device).long()
    if kinds.ndim != 1 or kinds.shape[0] != z_cur_aug.shape[0]:
        raise ConfigError(f"kinds must be ({z_cur_aug.shape[0]},), got {tuple(kinds.shape)}")
    for name, z in (("z_prev_aug", z_prev_aug), ("z_prev_gt", z_prev_gt)):
        if z.shape != z_cur_aug.shape:
            raise ConfigError(
                f"{name} {tuple(z.shape)} must match z_cur_aug {tuple(z_cur_aug.shape)}"
            )
    bad = set(kinds.unique().tolist()) - {1, 2, 3}
    if bad:
        raise ConfigError(f"condition kinds must be 1, 2 or 3, got {sorted(bad)}")
    is3 = kinds == Condition.C3
    if bool(is3.any()):
        if z_prev_denoised is None or z_prev_denoised.shape != z_cur_aug.shape:
            raise ConfigError("c3 samples need z_prev_denoised shaped like z_cur_aug")
        clean_prev = torch.where(is3.view(-1, 1, 1, 1), z_prev_denoised, z_prev_gt)
    else:
        clean_prev = z_prev_gt
    is1 = (kinds == Condition.C1).view(-1, 1, 1, 1)
    diff = torch.where(is1, torch.zeros_like(z_prev_aug), z_prev_aug - clean_prev)
    action_ids = action_ids.to(z_cur_aug.device).long()
    ids = torch.where(kinds == Condition.C1, torch.zeros_like(action_ids), action_ids)
    return ConditionBatch(z_cur=z_cur_aug, diff=diff, action_ids=ids, kinds=kinds)
