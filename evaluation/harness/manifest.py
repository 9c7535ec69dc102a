"""The run manifest: code version, checkpoint hashes, config, seeds and episode list.

Written as ``manifest.json`` in the run folder before the first episode; a resumed run checks that
its config and episode list match the manifest, so results of two different runs never mix.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from evaluation.harness.config import EvalConfig
from evaluation.harness.units import Unit, arms
from flowdec.checkpoint import sha256_file
from flowdec.errors import ConfigError

MANIFEST = "manifest.json"
#: Folders searched for shipped checkpoints (safetensors files are hashed).
CHECKPOINT_DIRS: tuple[str, ...] = ("flowdec/pretrained", "policies/pretrained", "checkpoints")


def repo_root() -> Path:
    return Path(__file__).resolve().parents[2]


def code_version(root: Path | None = None) -> dict[str, Any]:
    """``{"commit": sha or None, "dirty": bool or None}`` from git, when it is there."""
    root = root or repo_root()
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10
        )
        if commit.returncode != 0:
            return {"commit": None, "dirty": None}
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
        )
        return {"commit": commit.stdout.strip(), "dirty": bool(status.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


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
            try:
                name = str(f.resolve().relative_to(root))
            except ValueError:
                name = str(f.resolve())
            out[name] = sha256_file(f)
    return dict(sorted(out.items()))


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


def write_or_check_manifest(
    run_dir: Path, manifest: dict[str, Any], workers: int = 1, use_ray: bool = False
) -> dict[str, Any]:
    """Write the manifest, or check an existing one has the same config, episodes and
    checkpoints (so a resumed run never mixes results of two models); each invocation (time,
    code version, workers) is appended to ``invocations``."""
    path = Path(run_dir) / MANIFEST
    invocation = {
        "utc": manifest["created_utc"],
        "code": manifest["code"],
        "workers": workers,
        "ray": use_ray,
    }
    if path.exists():
        old = read_manifest(run_dir)
        for key in ("config", "episodes", "checkpoints"):
            if old.get(key) != manifest[key]:
                raise ConfigError(
                    f"{path} was written for a different {key}; resume only with the same "
                    "config and checkpoints, or give a new output folder"
                )
        manifest = old
    manifest.setdefault("invocations", []).append(invocation)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return manifest


def read_manifest(run_dir: str | Path) -> dict[str, Any]:
    path = Path(run_dir) / MANIFEST
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ConfigError(f"cannot read the run manifest {path}: {err}") from err
