"""VLN-CE episode metrics, their aggregates with confidence intervals, and PSNR.

Definitions follow VLN-CE (Krantz et al. 2020) and habitat-lab's measures:

- success: STOP was called and the geodesic distance to the goal at the end is
  ``< success_distance`` (3.0 m);
- SPL (Anderson et al. 2018): ``success * d0 / max(d0, path_length)``, d0 the geodesic distance from
  the start; when d0 and the path length are both 0 the ratio is taken as 1;
- navigation error (NE): the geodesic distance to the goal at the end;
- oracle success: some visited position had geodesic distance ``< success_distance``;
- nDTW (Ilharco et al. 2019): ``exp(-DTW(path, reference) / (len(reference) * success_distance))``
  with Euclidean point distances; as VLN-CE, consecutive repeated positions of the agent's path
  (turns, blocked steps) are dropped first. DTW here is exact (VLN-CE uses fastdtw, an
  approximation that equals it on short paths);
- SDTW: ``success * nDTW``;
- path length: the sum of Euclidean distances between consecutive positions;
- steps: the number of actions taken (default ``len(path) - 1``).

The metrics need no simulator: the caller gives the positions and their geodesic distances.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

from flowdec.decorruptor import check_frame
from flowdec.errors import FlowDecError, FrameError

#: VLN-CE's success radius in metres.
SUCCESS_DISTANCE: float = 3.0

#: Metrics that are 0/1 per episode (their aggregate interval is Wilson's).
RATE_METRICS: tuple[str, ...] = ("success", "oracle_success")


class MetricError(FlowDecError, ValueError):
    """Inputs to a metric are inconsistent: mismatched lengths, empty paths, bad values."""


@dataclass(frozen=True)
class EpisodeMetrics:
    """VLN-CE metrics of one episode (rates are 0.0 or 1.0; distances in metres)."""

    success: float
    spl: float
    navigation_error: float
    oracle_success: float
    ndtw: float
    sdtw: float
    steps: int
    path_length: float

    def to_dict(self) -> dict[str, float | int]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Estimate:
    """A mean over episodes with a confidence interval ``[low, high]``.

    ``method`` is "wilson" (0/1 rates), "bootstrap" (percentile bootstrap of the mean) or "none"
    (fewer than two episodes for a continuous metric: low and high are NaN).
    """

    mean: float
    low: float
    high: float
    n: int
    method: str
    confidence: float = 0.95


def _points(x: object, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise MetricError(f"{name} must have shape (T, 3), got {arr.shape}")
    if arr.shape[0] == 0:
        raise MetricError(f"{name} is empty")
    if not np.all(np.isfinite(arr)):
        raise MetricError(f"{name} has non-finite values")
    return arr


def path_length(path: np.ndarray) -> float:
    """Sum of Euclidean distances between consecutive positions of a (T, 3) path."""
    path = _points(path, "path")
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())


def _dedupe(path: np.ndarray) -> np.ndarray:
    """Drop positions equal to the one before (VLN-CE's nDTW records only changed positions)."""
    if len(path) < 2:
        return path
    keep = np.ones(len(path), dtype=bool)
    keep[1:] = np.any(path[1:] != path[:-1], axis=1)
    return path[keep]


def dtw(a: np.ndarray, b: np.ndarray) -> float:
    """Exact dynamic-time-warping distance between (N, 3) and (M, 3) point sequences.

    ``D[i, j] = |a_i - b_j| + min(D[i-1, j], D[i, j-1], D[i-1, j-1])``, returns ``D[N-1, M-1]``.
    """
    a, b = _points(a, "a"), _points(b, "b")
    cost = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2).tolist()
    inf = math.inf
    prev = [inf] * len(b)
    for i, row in enumerate(cost):
        cur = [0.0] * len(b)
        left = inf
        for j, c in enumerate(row):
            if i == 0 and j == 0:
                best = 0.0
            else:
                diag = prev[j - 1] if j > 0 else inf
                best = min(prev[j], left, diag)
            left = cur[j] = c + best
        prev = cur
    return float(prev[-1])


def ndtw(
    path: np.ndarray, reference_path: np.ndarray, success_distance: float = SUCCESS_DISTANCE
) -> float:
    """Normalised DTW in (0, 1]: ``exp(-DTW(dedup(path), ref) / (len(ref) * success_distance))``."""
    ref = _points(reference_path, "reference_path")
    agent = _dedupe(_points(path, "path"))
    return float(math.exp(-dtw(agent, ref) / (len(ref) * success_distance)))


def episode_metrics(
    path: np.ndarray,
    reference_path: np.ndarray,
    distances_to_goal: np.ndarray,
    called_stop: bool,
    success_distance: float = SUCCESS_DISTANCE,
    steps: int | None = None,
) -> EpisodeMetrics:
    """VLN-CE metrics of one episode.

    Args:
        path: (T, 3) agent positions, start included, one per step (turns repeat a position).
        reference_path: (R, 3) ground-truth path positions.
        distances_to_goal: (T,) geodesic distance to the goal at each position of ``path``.
        called_stop: whether the agent ended the episode with STOP (not by the step cap).
        success_distance: success radius in metres (VLN-CE: 3.0).
        steps: actions taken; default ``T - 1``.

    Raises:
        MetricError: mismatched lengths, empty or non-finite inputs, negative distances, a
            non-positive success distance or a negative step count.
    """
    path = _points(path, "path")
    ref = _points(reference_path, "reference_path")
    dist = np.asarray(distances_to_goal, dtype=np.float64)
    if dist.ndim != 1 or len(dist) != len(path):
        raise MetricError(
            f"distances_to_goal must have shape ({len(path)},) to match path, got {dist.shape}"
        )
    if not np.all(np.isfinite(dist)) or np.any(dist < 0):
        raise MetricError("distances_to_goal must be finite and >= 0")
    if not (isinstance(success_distance, int | float) and success_distance > 0):
        raise MetricError(f"success_distance must be > 0, got {success_distance!r}")
    if steps is None:
        steps = len(path) - 1
    if isinstance(steps, bool) or not isinstance(steps, int | np.integer) or steps < 0:
        raise MetricError(f"steps must be a non-negative int, got {steps!r}")

    final = float(dist[-1])
    success = float(bool(called_stop) and final < success_distance)
    length = path_length(path)
    d0 = float(dist[0])
    denom = max(d0, length)
    spl = success * (d0 / denom if denom > 0 else 1.0)
    oracle = float(bool(np.any(dist < success_distance)))
    nd = ndtw(path, ref, success_distance)
    return EpisodeMetrics(
        success=success,
        spl=spl,
        navigation_error=final,
        oracle_success=oracle,
        ndtw=nd,
        sdtw=success * nd,
        steps=int(steps),
        path_length=length,
    )


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial rate ``successes / n``."""
    if n <= 0:
        raise MetricError("a rate needs at least one trial")
    if not 0 <= successes <= n:
        raise MetricError(f"successes must be in [0, {n}], got {successes}")
    _check_confidence(confidence)
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return low, high


def bootstrap_interval(
    values: Sequence[float], confidence: float = 0.95, n_boot: int = 2000, seed: int = 0
) -> tuple[float, float]:
    """Percentile-bootstrap interval of the mean of ``values`` (seeded; needs >= 2 values)."""
    vals = np.asarray(values, dtype=np.float64)
    if vals.ndim != 1 or len(vals) < 2:
        raise MetricError("a bootstrap interval needs at least two values")
    _check_confidence(confidence)
    rng = np.random.default_rng(seed)
    means = vals[rng.integers(0, len(vals), (n_boot, len(vals)))].mean(axis=1)
    alpha = (1 - confidence) / 2
    low, high = np.quantile(means, [alpha, 1 - alpha])
    return float(low), float(high)


def _check_confidence(confidence: float) -> None:
    if not 0 < confidence < 1:
        raise MetricError(f"confidence must be in (0, 1), got {confidence}")


def aggregate(
    episodes: Sequence[EpisodeMetrics],
    confidence: float = 0.95,
    n_boot: int = 2000,
    seed: int = 0,
) -> dict[str, Estimate]:
    """Mean and confidence interval of every metric over episodes.

    Success and oracle success get Wilson intervals; the continuous metrics a seeded percentile
    bootstrap of the mean (NaN bounds with fewer than two episodes).
    """
    episodes = list(episodes)
    if not episodes:
        raise MetricError("aggregate needs at least one episode")
    if not all(isinstance(e, EpisodeMetrics) for e in episodes):
        raise MetricError("aggregate takes EpisodeMetrics")
    out: dict[str, Estimate] = {}
    n = len(episodes)
    for field in dataclasses.fields(EpisodeMetrics):
        vals = np.array([getattr(e, field.name) for e in episodes], dtype=np.float64)
        mean = float(vals.mean())
        if field.name in RATE_METRICS:
            low, high = wilson_interval(int(round(vals.sum())), n, confidence)
            method = "wilson"
        elif n >= 2:
            low, high = bootstrap_interval(vals, confidence, n_boot, seed)
            method = "bootstrap"
        else:
            low = high = math.nan
            method = "none"
        out[field.name] = Estimate(mean, low, high, n, method, confidence)
    return out


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR in dB between two HxWx3 uint8 frames (peak 255); ``inf`` when they are equal."""
    check_frame(a, "a")
    check_frame(b, "b")
    if a.shape != b.shape:
        raise FrameError(f"frames differ in shape: {a.shape} vs {b.shape}")
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    if mse == 0:
        return math.inf
    return 10.0 * math.log10(255.0**2 / mse)
