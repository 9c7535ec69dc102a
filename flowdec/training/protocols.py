"""Training protocols: which synthetic corruptions a FlowDec model may learn from.

- ``held-out`` (the paper's): :class:`flowdec.augment.TrainingCorruptor` only (PixMix,
  SimSiam-style, Gaussian noise). No implementation of any evaluation family (noise, shot noise,
  snow, fog, JPEG, contrast) is trained on.
- ``family-aware`` (what a robot owner deploys): :class:`flowdec.augment_family.FamilyCorruptor`,
  the project's own physical models of haze, snow, photometric loss, sensor noise, compression and
  blur, with the held-out recipe as one of its branches. None of it is the evaluation code.

Neither protocol imports ``evaluation.corruptions`` or ``imagecorruptions``
(``tests/test_augment_family.py`` checks it).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from flowdec.augment import CorruptionConfig, TrainingCorruptor
from flowdec.augment_family import FAMILY_BRANCHES, FamilyCorruptionConfig, FamilyCorruptor
from flowdec.errors import ConfigError

#: the protocols by name
PROTOCOLS: tuple[str, ...] = ("held-out", "family-aware")

#: (current (B,3,H,W), previous (B,3,H,W), generator) in [0, 1] -> corrupted pair, same draw.
PairCorruptor = Callable[[torch.Tensor, torch.Tensor, torch.Generator], tuple]


def parse_family_settings(items: list[str] | None) -> dict:
    """``["p_snow=0.2", "snow_veil=0,0.8"]`` -> ``{"p_snow": 0.2, "snow_veil": (0.0, 0.8)}``.

    Keys are fields of :class:`FamilyCorruptionConfig` (not ``held_out``); a field holding a
    (low, high) range takes two comma-separated numbers, any other a single number. The values
    themselves are checked when the config is built.
    """
    names = {f.name for f in dataclasses.fields(FamilyCorruptionConfig)} - {"held_out"}
    defaults = FamilyCorruptionConfig()
    out: dict = {}
    for item in items or []:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not text.strip():
            raise ConfigError(f"family setting {item!r} is not KEY=VALUE")
        if key not in names:
            raise ConfigError(f"unknown family setting {key!r}; known: {sorted(names)}")
        default = getattr(defaults, key)
        first = default[0] if isinstance(default, tuple) else default
        kind = int if isinstance(first, int) else float
        try:
            numbers = tuple(kind(v) for v in text.split(","))
        except ValueError:
            raise ConfigError(f"family setting {key}: {text!r} is not {kind.__name__}") from None
        want = len(default) if isinstance(default, tuple) else 1
        if len(numbers) != want:
            raise ConfigError(f"family setting {key} takes {want} number(s), got {text!r}")
        out[key] = numbers if isinstance(default, tuple) else numbers[0]
    return out


def make_corruptor(
    protocol: str,
    seed: int = 0,
    held_out: CorruptionConfig | None = None,
    family: dict | None = None,
) -> tuple[PairCorruptor, dict]:
    """The pair corruptor of ``protocol`` and a JSON description of it (for model cards).

    Args:
        protocol: one of :data:`PROTOCOLS`.
        seed: seed of the fractal bank (PixMix's mixing pictures).
        held_out: settings of the held-out recipe (its defaults when None).
        family: fields of :class:`FamilyCorruptionConfig` that differ from its defaults
            (family-aware only; see :func:`parse_family_settings`).
    """
    corruptor, description = protocol_corruptor(protocol, seed, held_out, family)

    def corrupt_pair(cur: torch.Tensor, prev: torch.Tensor, gen: torch.Generator):
        return corruptor.corrupt_pair(cur, prev, gen)

    corrupt_pair.runs_on_device = True  # torch ops on the frames' device (train_flow.encode_pairs)
    return corrupt_pair, description


def model_protocol(model: str | Path) -> str:
    """The training protocol of a FlowDec model folder's flow, from its ``training.json``
    (cards written before protocols existed trained on the held-out recipe). The veil and the
    blend are fitted under it."""
    from flowdec.checkpoint import read_json

    card = Path(model) / "training.json"
    if not card.is_file():
        raise ConfigError(
            f"{model} has no training.json: its veil and blend are fitted under the protocol "
            "the flow was trained with, and this folder does not say which"
        )
    corruptions = read_json(card).get("corruptions") or {}
    return corruptions.get("protocol", "held-out")


def protocol_corruptor(
    protocol: str,
    seed: int = 0,
    held_out: CorruptionConfig | None = None,
    family: dict | None = None,
) -> tuple[TrainingCorruptor | FamilyCorruptor, dict]:
    """:func:`make_corruptor`'s corruptor object itself (its ``corrupt_pair_with_info`` gives
    each sample's branch, an index into ``description["branches"]``) and the description."""
    held_out = held_out or CorruptionConfig()
    if family and protocol != "family-aware":
        raise ConfigError(f"family settings {sorted(family)} need the family-aware protocol")
    if protocol == "held-out":
        corruptor = TrainingCorruptor(held_out, seed=seed)
        description = {
            "protocol": protocol,
            "branches": ["clean", "gaussian_noise", "pixmix", "simsiam"],
            "config": held_out.to_dict(),
        }
    elif protocol == "family-aware":
        config = FamilyCorruptionConfig(held_out=held_out, **(family or {}))
        corruptor = FamilyCorruptor(config, seed=seed)
        description = {
            "protocol": protocol,
            "branches": list(FAMILY_BRANCHES),
            "config": config.to_dict(),
        }
    else:
        raise ConfigError(f"unknown training protocol {protocol!r}; known: {list(PROTOCOLS)}")
    return corruptor, description


def with_canonicalisation(corruptor: PairCorruptor, mode: str) -> PairCorruptor:
    """``corruptor`` followed by the inference-time canonicalisation ``mode`` of both frames.

    A model deployed with ``FlowDecConfig.canonicalise`` sees canonicalised frames, so it is
    trained on them too (:mod:`flowdec.canonical`; ``"none"`` returns ``corruptor`` itself).
    """
    from flowdec.canonical import canonicalise_tensor, make_canonicaliser

    canon = make_canonicaliser(mode)
    if canon is None:
        return corruptor

    def corrupt_pair(cur: torch.Tensor, prev: torch.Tensor, gen: torch.Generator):
        c, p = corruptor(cur, prev, gen)
        return canonicalise_tensor(canon, c), canonicalise_tensor(canon, p)

    corrupt_pair.runs_on_device = getattr(corruptor, "runs_on_device", False)
    return corrupt_pair


def corrupt_frames(
    corruptor: TrainingCorruptor | FamilyCorruptor, clean: np.ndarray, gen: torch.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """(N, H, W, 3) uint8 clean frames -> (corrupted uint8 frames, branch per frame (N,) int64)
    through a protocol corruptor's ``corrupt_pair_with_info`` (the frame as its own previous
    frame), rounded to uint8 as a camera would deliver it."""
    x = torch.from_numpy(clean).permute(0, 3, 1, 2).float() / 255.0
    y = corruptor.corrupt_pair_with_info(x, x, gen)
    seen = (y.current.permute(0, 2, 3, 1).numpy() * 255.0 + 0.5).astype(np.uint8)
    return seen, y.branch.numpy().astype(np.int64)
