"""Per-call latency and peak memory of one component (the decorruptor or the agent).

Peak memory is measured as the process's resident-set high-water mark during a call minus the
resident size when the call began (Linux: ``/proc/self/status`` VmHWM, reset through
``/proc/self/clear_refs``), so it counts torch's CPU tensors too, which ``tracemalloc`` would miss.
On CUDA it is ``torch.cuda.max_memory_allocated`` over the call, minus what was allocated before.
Where neither is available the probe reports None ("not measured"), never zero.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field

_STATUS = "/proc/self/status"
_CLEAR_REFS = "/proc/self/clear_refs"


def _read_status_kb(field_name: str) -> int | None:
    try:
        with open(_STATUS, encoding="ascii") as fh:
            for line in fh:
                if line.startswith(field_name + ":"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def _reset_hwm() -> bool:
    try:
        with open(_CLEAR_REFS, "w", encoding="ascii") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def rss_probe_available() -> bool:
    """Whether the resident-set peak can be measured per call on this machine."""
    return (
        sys.platform.startswith("linux") and _reset_hwm() and _read_status_kb("VmHWM") is not None
    )


class MemoryProbe:
    """Measures the extra peak memory (MiB) of the code between :meth:`start` and :meth:`stop`.

    Args:
        backend: "rss" (Linux resident set), "cuda" (torch.cuda), "none" or "auto" (cuda when
            ``cuda`` is true and available, else rss where available, else none).
    """

    def __init__(self, backend: str = "auto", cuda: bool = False):
        if backend == "auto":
            backend = "none"
            if cuda and _cuda_available():
                backend = "cuda"
            elif rss_probe_available():
                backend = "rss"
        if backend not in ("rss", "cuda", "none"):
            raise ValueError(f"memory probe backend must be rss, cuda, none or auto: {backend!r}")
        self.backend = backend
        self._base = 0

    def start(self) -> None:
        if self.backend == "rss":
            _reset_hwm()
            self._base = _read_status_kb("VmRSS") or 0
        elif self.backend == "cuda":
            import torch

            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            self._base = torch.cuda.memory_allocated()

    def stop(self) -> float | None:
        """Extra peak since :meth:`start`, in MiB (None when not measured)."""
        if self.backend == "rss":
            peak = _read_status_kb("VmHWM")
            return None if peak is None else max(0, peak - self._base) / 1024.0
        if self.backend == "cuda":
            import torch

            torch.cuda.synchronize()
            return max(0, torch.cuda.max_memory_allocated() - self._base) / 2**20
        return None


def _cuda_available() -> bool:
    try:
        import torch

        return bool(torch.cuda.is_available())
    except ImportError:  # pragma: no cover - torch is a dependency
        return False


@dataclass
class ComponentStats:
    """Latency (ms) and extra peak memory (MiB) of one component over an episode."""

    latencies_ms: list[float] = field(default_factory=list)
    peak_mb: float | None = None

    def add(self, ms: float, peak: float | None) -> None:
        self.latencies_ms.append(ms)
        if peak is not None:
            self.peak_mb = peak if self.peak_mb is None else max(self.peak_mb, peak)

    def summary(self, prefix: str) -> dict[str, float | int | None]:
        """``{prefix}_ms_total``, ``_ms_median``, ``_calls``, ``_peak_mb`` for the result record."""
        lat = sorted(self.latencies_ms)
        n = len(lat)
        median = None
        if n:
            median = lat[n // 2] if n % 2 else 0.5 * (lat[n // 2 - 1] + lat[n // 2])
        return {
            f"{prefix}_ms_total": round(sum(lat), 3),
            f"{prefix}_ms_median": None if median is None else round(median, 3),
            f"{prefix}_calls": n,
            f"{prefix}_peak_mb": None if self.peak_mb is None else round(self.peak_mb, 2),
        }


def now_ms() -> float:
    return time.perf_counter() * 1000.0
