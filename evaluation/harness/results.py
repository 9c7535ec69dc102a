"""Per-episode results, appended to JSONL as each episode finishes.

A run folder holds ``results/part-*.jsonl`` (one file per worker, so workers never write the same
file). Each line is one finished episode keyed by (arm, scene_id, episode_id); resuming a run
skips the keys already there. A line cut short by a crash (the last line of a file, without its
newline) is ignored, so that episode runs again; any other unreadable line is an error.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from flowdec.errors import FlowDecError

Key = tuple[str, str, str]


class ResultsError(FlowDecError, ValueError):
    """A result file is unreadable, or results are missing, duplicated or not finite."""


def record_key(record: dict[str, Any]) -> Key:
    """(arm, scene_id, episode_id) of a result record."""
    try:
        return (str(record["arm"]), str(record["scene_id"]), str(record["episode_id"]))
    except KeyError as err:
        raise ResultsError(f"result record without {err}: {sorted(record)}") from None


class ResultStore:
    """The results folder of one run."""

    def __init__(self, run_dir: str | Path):
        self.dir = Path(run_dir) / "results"

    def part_path(self, part: str | int) -> Path:
        return self.dir / f"part-{part}.jsonl"

    def append(self, record: dict[str, Any], part: str | int = 0) -> None:
        """Append one finished episode's record (flushed and fsynced, so a crash keeps it)."""
        record_key(record)
        self.dir.mkdir(parents=True, exist_ok=True)
        line = json.dumps(record, sort_keys=True, allow_nan=True) + "\n"
        with open(self.part_path(part), "a", encoding="utf-8") as fh:
            fh.write(line)
            fh.flush()
            os.fsync(fh.fileno())

    def files(self) -> list[Path]:
        return sorted(self.dir.glob("part-*.jsonl")) if self.dir.is_dir() else []

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for path in self.files():
            yield from read_jsonl(path)

    def records(self) -> list[dict[str, Any]]:
        """Every record of every part file (duplicates kept: the aggregator rejects them)."""
        return list(self)

    def finished_keys(self) -> set[Key]:
        return {record_key(r) for r in self}


def read_jsonl(path: str | Path) -> Iterator[dict[str, Any]]:
    """Records of one JSONL file; a truncated last line is skipped with a warning."""
    path = Path(path)
    text = path.read_text(encoding="utf-8")
    lines = text.split("\n")
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as err:
            if number == len(lines) and not text.endswith("\n"):
                warnings.warn(
                    f"{path}:{number}: ignoring a truncated last line (that episode will rerun)",
                    stacklevel=2,
                )
                continue
            raise ResultsError(f"{path}:{number}: not a JSON record: {err}") from err
        if not isinstance(record, dict):
            raise ResultsError(f"{path}:{number}: expected a JSON object, got {type(record)}")
        yield record


def write_jsonl(path: str | Path, records: list[dict[str, Any]]) -> None:
    """Write ``records`` to a JSONL file (used for merged result files and tests)."""
    with open(path, "w", encoding="utf-8") as fh:
        for record in records:
            fh.write(json.dumps(record, sort_keys=True, allow_nan=True) + "\n")
