"""Baseline decorruptors a user would try first; importing this package registers them in
:data:`flowdec.decorruptor.DECORRUPTORS` as "nlm", "bilateral" and "median"."""

from flowdec.baselines.classical import (
    BilateralConfig,
    BilateralDecorruptor,
    MedianConfig,
    MedianDecorruptor,
    NLMConfig,
    NLMDecorruptor,
)

__all__ = [
    "BilateralConfig",
    "BilateralDecorruptor",
    "MedianConfig",
    "MedianDecorruptor",
    "NLMConfig",
    "NLMDecorruptor",
]
