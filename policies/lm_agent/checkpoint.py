"""Checkpoints of the LM agent: ``model.safetensors`` + ``config.json`` + ``tokenizer.json``.

No pickle anywhere: weights load with ``safetensors`` (tied LM-head weights handled by
``save_model`` / ``load_model``), the config is JSON, the tokenizer is the ``tokenizers`` JSON.
An optional ``training.json`` records how the weights were made (command, wall time, data).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import load_model, save_model

from flowdec.errors import CheckpointError
from policies.lm_agent.config import LMAgentConfig
from policies.lm_agent.model import LMNavModel
from policies.lm_agent.tokenizer import load_tokenizer, save_tokenizer

WEIGHTS, CONFIG, TOKENIZER, TRAINING = (
    "model.safetensors",
    "config.json",
    "tokenizer.json",
    "training.json",
)


def save_checkpoint(model: LMNavModel, folder: str | Path, training: dict | None = None) -> Path:
    """Write the model's weights, config and tokenizer (and ``training`` info) into ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    model.config.save(folder / CONFIG)
    save_tokenizer(model.tokenizer, folder / TOKENIZER)
    save_model(model, str(folder / WEIGHTS))
    if training is not None:
        (folder / TRAINING).write_text(json.dumps(training, indent=2, default=str) + "\n")
    return folder


def load_checkpoint(folder: str | Path, device: str | torch.device = "cpu") -> LMNavModel:
    """Build an :class:`LMNavModel` from ``folder`` (in eval mode on ``device``).

    Raises:
        CheckpointError: a file is missing or the weights do not match the config.
    """
    folder = Path(folder)
    for name in (WEIGHTS, CONFIG, TOKENIZER):
        if not (folder / name).is_file():
            raise CheckpointError(f"LM agent checkpoint {folder} has no {name}")
    config = LMAgentConfig.load(folder / CONFIG)
    tokenizer = load_tokenizer(folder / TOKENIZER)
    model = LMNavModel(config, tokenizer)
    try:
        missing, unexpected = load_model(model, str(folder / WEIGHTS), strict=False)
    except Exception as exc:  # safetensors raises several kinds on bad files / shapes
        raise CheckpointError(f"cannot load weights from {folder / WEIGHTS}: {exc}") from exc
    if missing or unexpected:
        raise CheckpointError(
            f"weights in {folder} do not match the config: missing {sorted(missing)[:5]}, "
            f"unexpected {sorted(unexpected)[:5]}"
        )
    return model.to(device).eval()


def training_info(folder: str | Path) -> dict:
    """The checkpoint's ``training.json`` ({} if there is none)."""
    path = Path(folder) / TRAINING
    return json.loads(path.read_text()) if path.is_file() else {}
