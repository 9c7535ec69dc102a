"""Checkpoint files: JSON configs and safetensors tensors, read defensively. No pickle anywhere.

Every reader raises :class:`flowdec.CheckpointError` naming the file when it is missing, truncated
(a bad safetensors header or short data), not valid JSON, or when its tensors do not match what the
config says (names, shapes). Optimizer states are flattened into tensors plus a JSON skeleton so
that training checkpoints need no pickle either.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path

import torch

from flowdec.errors import CheckpointError

#: Version of the FlowDec model folder layout (``flowdec_config.json``'s ``format_version``).
FORMAT_VERSION = 1


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file, read in chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def write_json(path: str | Path, data: dict) -> None:
    """Write ``data`` as indented JSON, atomically (temp file then rename)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)


def read_json(path: str | Path) -> dict:
    """Read a JSON object; a missing or malformed file raises CheckpointError."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"missing checkpoint file {path}")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{path} is not valid JSON: {err}") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{path} must hold a JSON object, got {type(data).__name__}")
    return data


def read_versioned_json(
    path: str | Path, version: int, format_name: str | None = None, what: str = "checkpoint"
) -> dict:
    """:func:`read_json`, then check its ``format`` (when given) and ``format_version`` fields."""
    meta = read_json(path)
    if format_name is not None and meta.get("format") != format_name:
        raise CheckpointError(f"{path} is not a FlowDec {what} config (format != {format_name!r})")
    if meta.get("format_version") != version:
        raise CheckpointError(
            f"{path}: {what} format_version {meta.get('format_version')!r}, this FlowDec reads "
            f"{version}"
        )
    return meta


def save_tensors(
    path: str | Path, tensors: Mapping[str, torch.Tensor], metadata: dict[str, str] | None = None
) -> None:
    """Write ``tensors`` (contiguous CPU copies) to a safetensors file, atomically."""
    from safetensors.torch import save_file

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    clean = {k: v.detach().to("cpu").contiguous().clone() for k, v in tensors.items()}
    save_file(clean, str(tmp), metadata=metadata)
    os.replace(tmp, path)


def load_tensors(
    path: str | Path,
    expected: Mapping[str, tuple[int, ...]] | None = None,
    device: str | torch.device = "cpu",
) -> dict[str, torch.Tensor]:
    """Read a safetensors file; with ``expected`` (name -> shape) check names and shapes.

    Raises:
        CheckpointError: the file is missing, truncated or corrupt, or does not match ``expected``.
    """
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"missing checkpoint file {path}")
    try:
        tensors = load_file(str(path), device=str(device))
    except Exception as err:  # safetensors raises SafetensorError / OSError on bad files
        raise CheckpointError(
            f"{path} is not a readable safetensors file (truncated or corrupt?): {err}"
        ) from None
    if expected is not None:
        check_tensors(path, tensors, expected)
    return tensors


def check_tensors(
    path: str | Path, tensors: Mapping[str, torch.Tensor], expected: Mapping[str, tuple[int, ...]]
) -> None:
    """Raise CheckpointError unless ``tensors`` has exactly ``expected``'s names and shapes."""
    missing = sorted(set(expected) - set(tensors))
    extra = sorted(set(tensors) - set(expected))
    if missing or extra:
        raise CheckpointError(
            f"{path} does not match its config: missing tensors {missing[:5]}"
            f"{'...' if len(missing) > 5 else ''}, unexpected tensors {extra[:5]}"
            f"{'...' if len(extra) > 5 else ''}"
        )
    for name, shape in expected.items():
        if tuple(tensors[name].shape) != tuple(shape):
            raise CheckpointError(
                f"{path}: tensor {name!r} has shape {tuple(tensors[name].shape)}, "
                f"the config expects {tuple(shape)}"
            )


def load_module_state(
    module: torch.nn.Module, path: str | Path, device: str | torch.device = "cpu"
) -> None:
    """Load a module's weights from safetensors, checking names and shapes against the module."""
    expected = {k: tuple(v.shape) for k, v in module.state_dict().items()}
    tensors = load_tensors(path, expected, device=device)
    ref = module.state_dict()
    cast = {k: v.to(ref[k].dtype) for k, v in tensors.items()}
    module.load_state_dict(cast, strict=True)


def save_module_state(module: torch.nn.Module, path: str | Path) -> None:
    """Write a module's state dict to safetensors (shared tensors are copied apart)."""
    save_tensors(path, module.state_dict())


# ---- optimizer state without pickle --------------------------------------------------------


def flatten_optimizer_state(state: dict) -> tuple[dict[str, torch.Tensor], dict]:
    """Split ``optimizer.state_dict()`` into tensors and a JSON-able skeleton."""
    tensors: dict[str, torch.Tensor] = {}
    skeleton: dict = {"param_groups": state["param_groups"], "state": {}}
    for idx, entry in state["state"].items():
        entry_skel = {}
        for key, value in entry.items():
            if isinstance(value, torch.Tensor):
                name = f"state.{idx}.{key}"
                tensors[name] = value
                entry_skel[key] = {"tensor": name}
            else:
                entry_skel[key] = {"value": value}
        skeleton["state"][str(idx)] = entry_skel
    return tensors, skeleton


def unflatten_optimizer_state(tensors: Mapping[str, torch.Tensor], skeleton: dict) -> dict:
    """Inverse of :func:`flatten_optimizer_state`."""
    state: dict = {}
    try:
        for idx, entry_skel in skeleton["state"].items():
            entry = {}
            for key, ref in entry_skel.items():
                entry[key] = tensors[ref["tensor"]] if "tensor" in ref else ref["value"]
            state[int(idx)] = entry
        return {"state": state, "param_groups": skeleton["param_groups"]}
    except (KeyError, TypeError) as err:
        raise CheckpointError(f"optimizer state does not match its skeleton: {err}") from None
