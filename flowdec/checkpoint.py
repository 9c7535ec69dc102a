"""Checkpoint files: JSON configs and safetensors tensors, read defensively. No pickle anywhere.

Every reader raises :class:`flowdec.CheckpointError` naming the file when it is missing, truncated
(a bad safetensors header or short data), not valid JSON, or when its tensors do not match what the
config says (names, shapes) or hold NaN or infinite values. JSON files must be UTF-8, at most
:data:`MAX_JSON_BYTES` long and nested at most :data:`MAX_JSON_DEPTH` deep. A model folder's files
must lie inside it: names read from its JSON are relative paths (no absolute path, no ``..``), and
no file may resolve, through a symlink, to a place outside the folder (:func:`member`).
Optimizer states are flattened into tensors plus a JSON skeleton so that training checkpoints need
no pickle either.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any

import torch

from flowdec.errors import CheckpointError

#: Version of the FlowDec model folder layout (``flowdec_config.json``'s ``format_version``).
FORMAT_VERSION = 1
#: Largest JSON file a reader accepts (configs are a few kB; a run manifest can be a few MB).
MAX_JSON_BYTES = 64 * 1024 * 1024
#: Deepest nesting of arrays and objects a JSON reader accepts.
MAX_JSON_DEPTH = 32


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file, read in chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def write_json(path: str | Path, data: dict, indent: int = 2) -> None:
    """Write ``data`` as JSON, atomically: a temp file, flushed and fsynced, then renamed over
    ``path`` (a crash leaves the old file or the new one, never a torn one)."""
    write_text_atomic(path, json.dumps(data, indent=indent, sort_keys=True) + "\n")


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` through a temp file and ``os.replace``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def json_depth(value: object) -> int:
    """Nesting depth of a parsed JSON value (a scalar is 0, ``[]`` and ``{}`` are 1)."""
    depth, level = 0, [(value, 1)]
    while level:
        item, d = level.pop()
        if isinstance(item, dict):
            depth = max(depth, d)
            level.extend((v, d + 1) for v in item.values())
        elif isinstance(item, list):
            depth = max(depth, d)
            level.extend((v, d + 1) for v in item)
    return depth


def parse_json(raw: bytes, where: str | Path, error: Callable[[str], Exception]) -> object:
    """Parse JSON bytes with the readers' limits; ``error(message)`` builds what is raised.

    Refuses more than :data:`MAX_JSON_BYTES`, non-UTF-8 bytes, malformed JSON and nesting deeper
    than :data:`MAX_JSON_DEPTH` (checked on the text first, so a hostile file never reaches the
    recursive parser).
    """
    if len(raw) > MAX_JSON_BYTES:
        raise error(f"{where} is {len(raw)} bytes, more than a JSON file may be ({MAX_JSON_BYTES})")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise error(f"{where} is not UTF-8 text: {err}") from None
    if _bracket_depth(text) > MAX_JSON_DEPTH:
        raise error(f"{where} nests JSON deeper than {MAX_JSON_DEPTH} levels")
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as err:
        raise error(f"{where} is not valid JSON: {err}") from None
    if json_depth(data) > MAX_JSON_DEPTH:
        raise error(f"{where} nests JSON deeper than {MAX_JSON_DEPTH} levels")
    return data


def _bracket_depth(text: str) -> int:
    """Upper bound of the nesting depth: brackets outside strings."""
    depth = deepest = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth -= 1
    return deepest


def read_json(path: str | Path) -> dict:
    """Read a JSON object; a missing, malformed, non-UTF-8 or too deep file raises
    CheckpointError."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"missing checkpoint file {path}")
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise CheckpointError(f"cannot read {path}: {err}") from None
    data = parse_json(raw, path, CheckpointError)
    if not isinstance(data, dict):
        raise CheckpointError(f"{path} must hold a JSON object, got {type(data).__name__}")
    return data


def member(root: str | Path, name: object, what: str = "file") -> Path:
    """``root / name`` for a file name read from a model folder's JSON, resolved.

    Raises:
        CheckpointError: ``name`` is not a non-empty string, is absolute, climbs out with
            ``..``, or resolves (through symlinks) to a place outside ``root``.
    """
    if not isinstance(name, str) or not name.strip():
        raise CheckpointError(f"{what} in {root} must be a relative path string, got {name!r}")
    parts = PurePosixPath(name.replace("\\", "/"))
    if parts.is_absolute() or PureWindowsPath(name).is_absolute() or PureWindowsPath(name).drive:
        raise CheckpointError(
            f"{what} {name!r} in {root} is an absolute path: a model folder's files must lie "
            "inside it"
        )
    if ".." in parts.parts:
        raise CheckpointError(f"{what} {name!r} in {root} leaves the model folder ('..')")
    return contained(root, Path(root) / name, what)


def contained(root: str | Path, path: str | Path, what: str = "file") -> Path:
    """``path`` resolved (symlinks followed), if it lies inside ``root`` (resolved); else
    :class:`CheckpointError`."""
    base = Path(root).resolve()
    target = Path(path).resolve()
    if target != base and base not in target.parents:
        raise CheckpointError(
            f"{what} {path} resolves to {target}, outside the model folder {base} (a symlink?): "
            "a model folder's files must lie inside it"
        )
    return target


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
    finite: bool = True,
) -> dict[str, torch.Tensor]:
    """Read a safetensors file; with ``expected`` (name -> shape) check names and shapes first
    (from the file's header, before any tensor is read).

    Raises:
        CheckpointError: the file is missing, truncated or corrupt, does not match ``expected``,
            or (with ``finite``) a floating-point tensor holds NaN or infinite values.
    """
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"missing checkpoint file {path}")
    if expected is not None:
        check_tensors(path, tensor_shapes(path), expected)
    try:
        tensors = load_file(str(path), device=str(device))
    except Exception as err:  # safetensors raises SafetensorError / OSError on bad files
        raise CheckpointError(
            f"{path} is not a readable safetensors file (truncated or corrupt?): {err}"
        ) from None
    if finite:
        check_finite(path, tensors)
    return tensors


def tensor_shapes(path: str | Path) -> dict[str, tuple[int, ...]]:
    """Names and shapes of a safetensors file's tensors, from its header only."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as fh:
            return {k: tuple(fh.get_slice(k).get_shape()) for k in fh.keys()}
    except Exception as err:  # SafetensorError / OSError on bad files
        raise CheckpointError(
            f"{path} is not a readable safetensors file (truncated or corrupt?): {err}"
        ) from None


def meta_shapes(build: Callable[[], torch.nn.Module]) -> dict[str, tuple[int, ...]]:
    """State-dict names and shapes of the module ``build()`` makes, built on the meta device
    (no memory, no initialisation): what a weights file must hold, known before building."""
    with torch.device("meta"):
        module = build()
    return {k: tuple(v.shape) for k, v in module.state_dict().items()}


def check_finite(path: str | Path, tensors: Mapping[str, torch.Tensor]) -> None:
    """Raise CheckpointError naming the first floating-point tensor with NaN or inf values."""
    for name, tensor in tensors.items():
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise CheckpointError(f"{path}: tensor {name!r} holds NaN or infinite values")


def check_tensors(
    path: str | Path,
    tensors: Mapping[str, torch.Tensor | tuple[int, ...]],
    expected: Mapping[str, tuple[int, ...]],
) -> None:
    """Raise CheckpointError unless ``tensors`` (tensors or shapes) has exactly ``expected``'s
    names and shapes."""
    missing = sorted(set(expected) - set(tensors))
    extra = sorted(set(tensors) - set(expected))
    if missing or extra:
        raise CheckpointError(
            f"{path} does not match its config: missing tensors {missing[:5]}"
            f"{'...' if len(missing) > 5 else ''}, unexpected tensors {extra[:5]}"
            f"{'...' if len(extra) > 5 else ''}"
        )
    for name, shape in expected.items():
        got = tensors[name]
        got = tuple(got) if isinstance(got, tuple) else tuple(got.shape)
        if got != tuple(shape):
            raise CheckpointError(
                f"{path}: tensor {name!r} has shape {got}, the config expects {tuple(shape)}"
            )


def load_module_state(
    module: torch.nn.Module, path: str | Path, device: str | torch.device = "cpu"
) -> None:
    """Load a module's weights from safetensors, checking names and shapes against the module
    (from the header, before reading) and that every weight is finite."""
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


# ---- small learned heads (veil correction, input blend): one JSON and one safetensors ---------


@dataclass(frozen=True)
class HeadFiles:
    """File names and format tag of a small learned head's folder (:func:`save_head`)."""

    config_name: str
    weights_name: str
    format_name: str
    format_version: int
    what: str


class LearnedHead:
    """A small fitted network with a typed config and a fitting record, saved as one JSON and
    one safetensors file (the veil correction, the input blend). Subclasses set ``FILES``,
    ``config_type`` (a :class:`~flowdec.config.ConfigBase` with a ``hidden`` width) and
    ``net_type`` (built by :meth:`build_net`, from that width by default)."""

    FILES: HeadFiles
    config_type: type
    net_type: type

    def __init__(self, net: torch.nn.Module, config: Any, record: dict | None = None) -> None:
        self.net = net.eval()
        self.config = config
        self.record = dict(record or {})

    @classmethod
    def build_net(cls, config: Any) -> torch.nn.Module:
        """An unfitted network of the shape ``config`` describes."""
        return cls.net_type(config.hidden)

    def save(self, folder: str | Path) -> Path:
        """Write the config file and the weights file into ``folder``."""
        return save_head(folder, self.FILES, self.net, self.config.to_dict(), self.record)

    @classmethod
    def load(cls, folder: str | Path, root: str | Path | None = None):
        """Read a folder written by :meth:`save`; every file must lie inside ``root`` (default
        ``folder``).

        Raises:
            CheckpointError: a file is missing, corrupt, mismatched or non-finite, or the config
                is invalid (the message names it).
        """

        def build(entry: dict) -> tuple[Any, torch.nn.Module]:
            config = cls.config_type.from_dict(entry, saved=True)
            return config, cls.build_net(config)

        config, net, record = read_head(folder, cls.FILES, build, root)
        return cls(net, config, record)


def save_head(
    folder: str | Path, files: HeadFiles, net: torch.nn.Module, config: dict, record: dict
) -> Path:
    """Write ``files.config_name`` (format, ``config``, ``record``) and ``files.weights_name``
    (``net``'s state) into ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    save_module_state(net, folder / files.weights_name)
    write_json(
        folder / files.config_name,
        {
            "format": files.format_name,
            "format_version": files.format_version,
            "config": config,
            "record": record,
        },
    )
    return folder


def read_head(
    folder: str | Path,
    files: HeadFiles,
    build: Callable[[dict], tuple[Any, torch.nn.Module]],
    root: str | Path | None = None,
) -> tuple[Any, torch.nn.Module, dict]:
    """Read a folder written by :func:`save_head`; every file must lie inside ``root`` (default
    ``folder``). ``build(config_dict)`` returns (typed config, empty net), raising
    :class:`ConfigError` on a bad config. Returns (config, loaded net, record).

    Raises:
        CheckpointError: a file is missing, corrupt, mismatched or non-finite, or the config
            is invalid (the message names it).
    """
    from flowdec.errors import ConfigError

    folder = Path(folder)
    root = Path(root) if root is not None else folder
    try:
        rel = folder.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        raise CheckpointError(f"{files.what} folder {folder} lies outside {root}") from None
    prefix = "" if rel == "." else f"{rel}/"
    config_path = member(root, prefix + files.config_name, f"{files.what} config")
    meta = read_versioned_json(config_path, files.format_version, files.format_name, files.what)
    if not isinstance(meta.get("config"), dict):
        raise CheckpointError(f"{config_path} has no 'config' entry")
    try:
        config, net = build(meta["config"])
    except ConfigError as err:
        raise CheckpointError(f"{config_path} is invalid: {err}") from None
    load_module_state(net, member(root, prefix + files.weights_name, f"{files.what} weights"))
    std = getattr(net, "feature_std", None)
    if std is not None and not bool((std > 0).all()):
        raise CheckpointError(f"{folder / files.weights_name}: feature_std must be positive")
    record = meta.get("record", {})
    return config, net.eval(), record if isinstance(record, dict) else {}
