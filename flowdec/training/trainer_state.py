"""Resumable training state without pickle: optimizer tensors in safetensors, scalars in JSON.

Shared by the training scripts: :func:`save_training_state` / :func:`load_training_state` store a
``torch.optim.Optimizer``'s state, an optional LR scheduler's state, a numpy ``Generator``'s and a
``torch.Generator``'s state and any JSON-able ``extra`` (step, epoch, log).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from flowdec.checkpoint import (
    flatten_optimizer_state,
    load_tensors,
    read_json,
    save_tensors,
    unflatten_optimizer_state,
)
from flowdec.errors import CheckpointError

STATE_TENSORS = "optimizer.safetensors"
STATE_JSON = "trainer.json"
FORMAT = "flowdec-trainer-state-v2"


def save_training_state(
    folder: str | Path,
    optimizer: torch.optim.Optimizer,
    extra: dict[str, Any],
    np_rng: np.random.Generator | None = None,
    torch_gen: torch.Generator | None = None,
    scheduler: Any = None,
) -> None:
    """Write ``optimizer.safetensors`` and ``trainer.json`` into ``folder`` (atomically each)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tensors, skeleton = flatten_optimizer_state(optimizer.state_dict())
    if torch_gen is not None:
        tensors["__torch_generator__"] = torch_gen.get_state().clone()
    meta = {
        "format": FORMAT,
        "optimizer": skeleton,
        "np_rng": np_rng.bit_generator.state if np_rng is not None else None,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "extra": extra,
    }
    save_tensors(folder / STATE_TENSORS, tensors)
    tmp = folder / (STATE_JSON + ".tmp")
    tmp.write_text(json.dumps(meta, default=_json_default) + "\n")
    tmp.replace(folder / STATE_JSON)


def load_training_state(
    folder: str | Path,
    optimizer: torch.optim.Optimizer,
    np_rng: np.random.Generator | None = None,
    torch_gen: torch.Generator | None = None,
    scheduler: Any = None,
) -> dict[str, Any]:
    """Restore what :func:`save_training_state` wrote; returns its ``extra`` dict."""
    folder = Path(folder)
    js, st = folder / STATE_JSON, folder / STATE_TENSORS
    if not js.is_file() or not st.is_file():
        raise CheckpointError(
            f"training state in {folder} is incomplete ({STATE_JSON}, {STATE_TENSORS})"
        )
    meta = read_json(js)
    tensors = load_tensors(st)
    if meta.get("format") != FORMAT or "optimizer" not in meta:
        raise CheckpointError(
            f"{js} is not a FlowDec trainer state of format {FORMAT!r} "
            f"(found {meta.get('format')!r}; states of older versions cannot be resumed)"
        )
    sd = unflatten_optimizer_state(tensors, meta["optimizer"])
    for g in sd["param_groups"]:
        if "betas" in g and isinstance(g["betas"], list):
            g["betas"] = tuple(g["betas"])
    _check_shapes(js, optimizer, sd)
    try:
        optimizer.load_state_dict(sd)
    except (ValueError, KeyError, RuntimeError) as exc:
        raise CheckpointError(f"optimizer state in {folder} does not fit the model: {exc}") from exc
    if np_rng is not None and meta.get("np_rng") is not None:
        np_rng.bit_generator.state = meta["np_rng"]
    if torch_gen is not None and "__torch_generator__" in tensors:
        torch_gen.set_state(tensors["__torch_generator__"])
    if scheduler is not None and meta.get("scheduler") is not None:
        scheduler.load_state_dict(meta["scheduler"])
    return meta.get("extra", {})


def _check_shapes(path: Path, optimizer: torch.optim.Optimizer, sd: dict) -> None:
    """torch only compares parameter counts: refuse per-parameter tensors of the wrong shape."""
    params = [p for g in optimizer.param_groups for p in g["params"]]
    for idx, entry in sd["state"].items():
        if idx >= len(params):
            raise CheckpointError(f"{path}: optimizer state does not fit the model (param {idx})")
        for name, value in entry.items():
            if isinstance(value, torch.Tensor) and value.ndim and value.shape != params[idx].shape:
                raise CheckpointError(
                    f"{path}: optimizer state does not fit the model: {name} of parameter "
                    f"{idx} has shape {tuple(value.shape)}, the parameter "
                    f"{tuple(params[idx].shape)}"
                )


def _json_default(v: Any) -> Any:
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating,)):
        return float(v)
    if isinstance(v, torch.Tensor):
        return v.tolist()
    raise TypeError(f"not JSON-serialisable: {type(v).__name__}")
