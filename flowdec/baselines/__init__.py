"""Baseline decorruptors; importing this package registers them in
:data:`flowdec.decorruptor.DECORRUPTORS`: the classical "nlm", "bilateral" and "median", and the
Dec-DPM-style latent diffusion baseline "dec-dpm" (imported only when it is built)."""

from flowdec.baselines.classical import (
    BilateralConfig,
    BilateralDecorruptor,
    MedianConfig,
    MedianDecorruptor,
    NLMConfig,
    NLMDecorruptor,
)
from flowdec.decorruptor import DECORRUPTORS


def _dec_dpm(**kwargs):
    from flowdec.baselines.dpm import load_dec_dpm

    return load_dec_dpm(**kwargs)


DECORRUPTORS.register("dec-dpm", _dec_dpm)

__all__ = [
    "BilateralConfig",
    "BilateralDecorruptor",
    "MedianConfig",
    "MedianDecorruptor",
    "NLMConfig",
    "NLMDecorruptor",
]
