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

from flowdec.errors import CheckpointError

STATE_TENSORS = "optimizer.safetensors"
STATE_JSON = "trainer.json"
FORMAT = "flowdec-trainer-state"


def save_training_state(
    folder: str | Path,
    optimizer: torch.optim.Optimizer,
    extra: dict[str, Any],
    np_rng: np.random.Generator | None = None,
    torch_gen: torch.Generator | None = None,
    scheduler: Any = None,
) -> None:
    """Write ``optimizer.safetensors`` and ``trainer.json`` into ``folder`` (atomically each)."""
    from safetensors.torch import save_file

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    sd = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for idx, st in sd["state"].items():
        for name, value in st.items():
            if isinstance(value, torch.Tensor):
                tensors[f"{idx}.{name}"] = value.detach().cpu().reshape(-1).contiguous().clone()
                scalars.setdefault(str(idx), {})[name] = {"shape": list(value.shape)}
            else:
                scalars.setdefault(str(idx), {})[name] = {"value": value}
    if torch_gen is not None:
        tensors["__torch_generator__"] = torch_gen.get_state().clone()
    meta = {
        "format": FORMAT,
        "param_groups": sd["param_groups"],
        "state": scalars,
        "np_rng": np_rng.bit_generator.state if np_rng is not None else None,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "extra": extra,
    }
    tmp = folder / (STATE_TENSORS + ".tmp")
    save_file(tensors, str(tmp))
    tmp.replace(folder / STATE_TENSORS)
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
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    folder = Path(folder)
    js, st = folder / STATE_JSON, folder / STATE_TENSORS
    if not js.is_file() or not st.is_file():
        raise CheckpointError(
            f"training state in {folder} is incomplete ({STATE_JSON}, {STATE_TENSORS})"
        )
    try:
        meta = json.loads(js.read_text())
        tensors = load_file(str(st))
    except (OSError, ValueError, SafetensorError) as exc:
        raise CheckpointError(f"training state in {folder} is unreadable: {exc}") from exc
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{js} is not a FlowDec trainer state")
    state: dict[int, dict[str, Any]] = {}
    for idx, fields in meta["state"].items():
        entry: dict[str, Any] = {}
        for name, info in fields.items():
            if "shape" in info:
                key = f"{idx}.{name}"
                if key not in tensors:
                    raise CheckpointError(f"{st} lacks optimizer tensor {key}")
                entry[name] = tensors[key].reshape(info["shape"])
            else:
                entry[name] = info["value"]
        state[int(idx)] = entry
    groups = meta["param_groups"]
    for g in groups:
        if "betas" in g and isinstance(g["betas"], list):
            g["betas"] = tuple(g["betas"])
    try:
        optimizer.load_state_dict({"state": state, "param_groups": groups})
    except (ValueError, KeyError, RuntimeError) as exc:
        raise CheckpointError(f"optimizer state in {folder} does not fit the model: {exc}") from exc
    if np_rng is not None and meta.get("np_rng") is not None:
        np_rng.bit_generator.state = meta["np_rng"]
    if torch_gen is not None and "__torch_generator__" in tensors:
        torch_gen.set_state(tensors["__torch_generator__"])
    if scheduler is not None and meta.get("scheduler") is not None:
        scheduler.load_state_dict(meta["scheduler"])
    return meta.get("extra", {})


def _json_default(v: Any) -> Any:
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating,)):
        return float(v)
    if isinstance(v, torch.Tensor):
        return v.tolist()
    raise TypeError(f"not JSON-serialisable: {type(v).__name__}")
