"""The run manifest: code version, checkpoint hashes, config, seeds and episode list.

Written as ``manifest.json`` in the run folder before the first episode, atomically (a temp file
then ``os.replace``: a crash never leaves a torn manifest). A resumed run checks that its config,
episode list, checkpoints and code version match the manifest, so results of two different runs
never mix; a mismatch names what differs (the config keys, the files). A code change is refused
unless the resume passes ``allow_code_change`` (``--allow-code-change``), which the manifest's
``invocations`` record.
"""

from __future__ import annotations

import hashlib
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from evaluation.harness.config import EvalConfig
from evaluation.harness.units import Unit, arms
from flowdec.checkpoint import parse_json, sha256_file, write_json
from flowdec.errors import ConfigError

MANIFEST = "manifest.json"
#: Folders searched for shipped checkpoints (safetensors files are hashed).
CHECKPOINT_DIRS: tuple[str, ...] = ("flowdec/pretrained", "policies/pretrained", "checkpoints")


def repo_root() -> Path:
    return Path(__file__).resolve().parents[2]


def code_version(root: Path | None = None) -> dict[str, Any]:
    """``{"commit": sha or None, "dirty": bool or None, "diff_sha256": sha or None}`` from git:
    the diff hash (of ``git diff HEAD``, tracked files) tells two dirty trees apart."""
    root = root or repo_root()
    unknown = {"commit": None, "dirty": None, "diff_sha256": None}
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10
        )
        if commit.returncode != 0:
            return unknown
        diff = subprocess.run(
            ["git", "diff", "HEAD", "--no-color", "--no-ext-diff"],
            cwd=root,
            capture_output=True,
            timeout=30,
        )
        if diff.returncode != 0:
            return unknown
        dirty = bool(diff.stdout)
        return {
            "commit": commit.stdout.strip(),
            "dirty": dirty,
            "diff_sha256": hashlib.sha256(diff.stdout).hexdigest() if dirty else None,
        }
    except (OSError, subprocess.SubprocessError):
        return unknown


def same_code(old: dict[str, Any], new: dict[str, Any]) -> bool:
    """Whether two :func:`code_version` s are provably the same code (an unknown commit, or a
    dirty tree without a diff hash, is never the same)."""
    if not old.get("commit") or old.get("commit") != new.get("commit"):
        return False
    if old.get("dirty") or new.get("dirty"):
        return bool(old.get("diff_sha256")) and old.get("diff_sha256") == new.get("diff_sha256")
    return old.get("dirty") is False and new.get("dirty") is False


def checkpoint_hashes(
    extra: list[str | Path] | None = None, root: Path | None = None
) -> dict[str, str]:
    """sha256 of every ``*.safetensors`` file (and its JSON configs) under the checkpoint folders
    and any ``extra`` files or folders (e.g. a ``checkpoint=`` kwarg of an arm)."""
    root = root or repo_root()
    paths: list[Path] = [root / d for d in CHECKPOINT_DIRS]
    paths += [Path(p) for p in (extra or [])]
    out: dict[str, str] = {}
    for base in paths:
        if base.is_file():
            files = [base]
        elif base.is_dir():
            files = sorted(base.rglob("*.safetensors")) + sorted(base.rglob("*.json"))
        else:
            continue
        for f in files:
            out[checkpoint_name(f, root)] = sha256_file(f)
    return dict(sorted(out.items()))


def checkpoint_name(path: str | Path, root: Path | None = None) -> str:
    """A checkpoint file's name in the manifest: resolved (symlinks followed), relative to the
    repository when inside it, else absolute."""
    root = (root or repo_root()).resolve()
    resolved = Path(path).resolve()
    try:
        return str(resolved.relative_to(root))
    except ValueError:
        return str(resolved)


def check_loaded(run_dir: str | Path, loaded: dict[str, str]) -> dict[str, str]:
    """Check the files a decorruptor loaded (resolved path -> sha256, its
    ``checkpoint_files``) against the run manifest; return them by manifest name.

    Raises:
        ConfigError: a loaded file's hash differs from the one the manifest recorded (it
            changed since the run started): the results would not be what the manifest says.
    """
    known = read_manifest(run_dir).get("checkpoints") or {}
    named = {checkpoint_name(p): sha for p, sha in loaded.items()}
    changed = [n for n, sha in named.items() if n in known and known[n] != sha]
    if changed:
        raise ConfigError(
            f"checkpoint file(s) {changed[:3]} changed since the manifest of {run_dir} was "
            "written; finish the run with the same checkpoints, or give a new output folder"
        )
    return dict(sorted(named.items()))


def _checkpoint_args(config: EvalConfig) -> list[str]:
    found = []
    kwargs = [config.agent_kwargs, *config.decorruptor_kwargs.values()]
    for kw in kwargs:
        for key, value in kw.items():
            if isinstance(value, str) and ("checkpoint" in key or key.endswith("path")):
                found.append(value)
    return found


def build_manifest(config: EvalConfig, episodes: list[Any], units: list[Unit]) -> dict[str, Any]:
    """Everything needed to reproduce or audit a run."""
    return {
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "code": code_version(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "config": config.to_dict(),
        "seeds": list(config.seeds),
        "arms": [a.key for a in arms(config)],
        "episodes": [
            {"index": i, "scene_id": str(e.scene_id), "episode_id": str(e.episode_id)}
            for i, e in enumerate(episodes)
        ],
        "units": [list(u.key) for u in units],
        "checkpoints": checkpoint_hashes(_checkpoint_args(config)),
        "cpu_count": os.cpu_count(),
        "torch_threads": _torch_threads(config),
    }


def _torch_threads(config: EvalConfig) -> int | None:
    if config.torch_threads is not None:
        return config.torch_threads
    torch = sys.modules.get("torch")
    return int(torch.get_num_threads()) if torch is not None else None


def _describe(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def config_differences(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """``"key: old -> new"`` for every top-level key whose value differs."""
    out = []
    for key in sorted(set(old) | set(new)):
        if old.get(key, "<absent>") != new.get(key, "<absent>"):
            before, after = old.get(key, "<absent>"), new.get(key, "<absent>")
            out.append(f"{key}: {_describe(before)} -> {_describe(after)}")
    return out


def checkpoint_differences(old: dict[str, str], new: dict[str, str]) -> list[str]:
    """Files whose hash changed, appeared or disappeared."""
    changed = [f"{k} (changed)" for k in sorted(set(old) & set(new)) if old[k] != new[k]]
    added = [f"{k} (new)" for k in sorted(set(new) - set(old))]
    removed = [f"{k} (gone)" for k in sorted(set(old) - set(new))]
    return changed + added + removed


def episode_differences(old: list[Any], new: list[Any]) -> list[str]:
    """How two episode lists differ: their lengths and the first differing entries."""
    out = [] if len(old) == len(new) else [f"{len(old)} episodes -> {len(new)}"]
    for i, (a, b) in enumerate(zip(old, new, strict=False)):
        if a != b:
            out.append(f"episode {i}: {_describe(a)} -> {_describe(b)}")
    return out


#: config keys a resumed run may raise: more episodes of the same list, nothing else
GROWABLE_KEYS: tuple[str, ...] = ("num_episodes", "clean_num_episodes")


def episodes_grown(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """``"key: old -> new"`` when ``new`` only asks for more episodes than ``old`` (episode
    counts raised, the old episode list a prefix of the new one, every other config key equal),
    else ``[]``. Results are keyed by arm and episode, so the finished ones stay valid."""
    old_cfg, new_cfg = old.get("config") or {}, new["config"]
    changed = [k for k in GROWABLE_KEYS if old_cfg.get(k) != new_cfg.get(k)]
    if not changed or config_differences(
        {k: v for k, v in old_cfg.items() if k not in GROWABLE_KEYS},
        {k: v for k, v in new_cfg.items() if k not in GROWABLE_KEYS},
    ):
        return []
    grown = []
    for key in changed:
        a, b = old_cfg.get(key), new_cfg.get(key)
        if not (isinstance(a, int) and isinstance(b, int) and b > a):
            return []
        grown.append(f"{key}: {a} -> {b}")
    old_eps, new_eps = old.get("episodes") or [], new["episodes"]
    if len(new_eps) < len(old_eps) or new_eps[: len(old_eps)] != old_eps:
        return []
    return grown


def write_or_check_manifest(
    run_dir: Path,
    manifest: dict[str, Any],
    workers: int = 1,
    use_ray: bool = False,
    allow_code_change: bool = False,
) -> dict[str, Any]:
    """Write the manifest, or check that an existing one has the same config, episodes,
    checkpoints and code (so a resumed run never mixes results of two models or two code
    versions). A run may be resumed with more episodes of the same list
    (:func:`episodes_grown`; recorded as the invocation's ``episodes_grown``). Each invocation
    (time, code version, workers, whether a code change was allowed) is appended to
    ``invocations``. The file is replaced atomically.

    Raises:
        ConfigError: the existing manifest differs (the message names the keys or files), or
            the code changed and ``allow_code_change`` is False.
    """
    path = Path(run_dir) / MANIFEST
    invocation = {
        "utc": manifest["created_utc"],
        "code": manifest["code"],
        "workers": workers,
        "ray": use_ray,
    }
    if path.exists():
        old = read_manifest(run_dir)
        grown = episodes_grown(old, manifest)
        if grown:
            old = {**old, **{k: manifest[k] for k in ("config", "episodes", "units")}}
            invocation["episodes_grown"] = grown
        differences = {
            "config": config_differences(old.get("config") or {}, manifest["config"]),
            "episodes": episode_differences(old.get("episodes") or [], manifest["episodes"]),
            "checkpoints": checkpoint_differences(
                old.get("checkpoints") or {}, manifest["checkpoints"]
            ),
        }
        for key, found in differences.items():
            if found:
                shown = "; ".join(found[:6]) + (
                    f"; ... {len(found) - 6} more" if len(found) > 6 else ""
                )
                raise ConfigError(
                    f"{path} was written for a different {key} ({shown}); resume only with "
                    "the same config and checkpoints, or give a new output folder"
                )
        if not same_code(old.get("code") or {}, manifest["code"]):
            if not allow_code_change:
                raise ConfigError(
                    f"{path} was written by code {_code_name(old.get('code'))}, this is "
                    f"{_code_name(manifest['code'])}: results of two code versions would mix. "
                    "Resume with the same code, give a new output folder, or pass "
                    "--allow-code-change (recorded in the manifest)"
                )
            invocation["allow_code_change"] = True
        manifest = old
    manifest.setdefault("invocations", []).append(invocation)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, manifest, indent=1)
    return manifest


def _code_name(code: dict[str, Any] | None) -> str:
    code = code or {}
    name = str(code.get("commit") or "unknown")[:12]
    if code.get("dirty"):
        name += f" with local changes (diff {str(code.get('diff_sha256') or 'unknown')[:12]})"
    return name


def read_manifest(run_dir: str | Path) -> dict[str, Any]:
    """The run folder's manifest; an unreadable or malformed one is a :class:`ConfigError`."""
    path = Path(run_dir) / MANIFEST
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise ConfigError(f"cannot read the run manifest {path}: {err}") from err
    data = parse_json(raw, path, lambda message: ConfigError(f"run manifest: {message}"))
    if not isinstance(data, dict):
        raise ConfigError(f"the run manifest {path} must hold a JSON object")
    return data
