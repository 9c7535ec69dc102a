import math

import numpy as np
import pytest

from evaluation.metrics import (
    EpisodeMetrics,
    MetricError,
    aggregate,
    bootstrap_interval,
    dtw,
    episode_metrics,
    ndtw,
    psnr,
    wilson_interval,
)
from flowdec.errors import FrameError


def _xs(*xs):
    """Positions along x (y up is 0, z is 0)."""
    return np.array([[x, 0.0, 0.0] for x in xs])


def test_straight_success():
    # goal at x = 5; the agent walks 3 m and stops 2 m short: within 3 m
    path = _xs(0, 1, 2, 3)
    m = episode_metrics(path, _xs(0, 2.5, 5), [5, 4, 3, 2], called_stop=True)
    assert m.success == 1.0 and m.oracle_success == 1.0
    assert m.navigation_error == 2.0
    assert m.path_length == pytest.approx(3.0)
    assert m.spl == pytest.approx(5 / 5)  # d0 = 5 > path length 3
    assert m.steps == 3
    assert m.sdtw == m.ndtw


def test_failed_stop_and_boundary():
    path = _xs(0, 1, 2, 3)
    m = episode_metrics(path, _xs(0, 5), [5, 4, 3, 2], called_stop=False)
    assert m.success == 0 and m.spl == 0 and m.sdtw == 0
    assert m.oracle_success == 1.0  # it passed within 3 m
    # exactly at the success distance is not a success (strict <, as VLN-CE)
    m = episode_metrics(path, _xs(0, 5), [6, 5, 4, 3.0], called_stop=True)
    assert m.success == 0 and m.oracle_success == 0
    m = episode_metrics(path, _xs(0, 5), [6, 5, 4, 3.0], called_stop=True, success_distance=3.5)
    assert m.success == 1


def test_detour_spl():
    # goal at (4, 0, 0), d0 = 4; the agent detours 2 m sideways: path length 2 + 4 + 2 = 8
    path = np.array([[0, 0, 0], [0, 0, 2], [4, 0, 2], [4, 0, 0]], float)
    dist = [4.0, math.sqrt(20), 2.0, 0.0]
    m = episode_metrics(path, _xs(0, 2, 4), dist, called_stop=True)
    assert m.success == 1
    assert m.path_length == pytest.approx(8.0)
    assert m.spl == pytest.approx(4 / 8)
    assert m.navigation_error == 0.0


def test_oracle_success_without_success():
    path = _xs(0, 3.5, 1)
    m = episode_metrics(path, _xs(0, 4), [6.0, 2.5, 5.0], called_stop=True)
    assert m.success == 0 and m.oracle_success == 1 and m.navigation_error == 5.0
    assert m.path_length == pytest.approx(3.5 + 2.5)


def test_ndtw_hand_computed():
    ref = _xs(0, 1, 2)
    assert ndtw(ref, ref) == 1.0
    shifted = ref + np.array([0.0, 0.0, 0.5])
    # each agent point aligned with its counterpart: DTW = 3 * 0.5
    assert dtw(shifted, ref) == pytest.approx(1.5)
    assert ndtw(shifted, ref) == pytest.approx(math.exp(-1.5 / (3 * 3.0)))
    # a shorter agent path: (0)-(0), (2)-(1) costs 1, (2)-(2): DTW = 1
    assert dtw(_xs(0, 2), ref) == pytest.approx(1.0)
    assert ndtw(_xs(0, 2), ref, success_distance=2.0) == pytest.approx(math.exp(-1 / 6))
    # repeated positions (turns in place) are dropped first, as VLN-CE records positions
    assert ndtw(_xs(0, 0, 0, 2, 2), ref) == pytest.approx(ndtw(_xs(0, 2), ref))
    m = episode_metrics(shifted, ref, [2.0, 1.0, 0.5], called_stop=True)
    assert m.ndtw == pytest.approx(math.exp(-1.5 / 9)) and m.sdtw == m.ndtw


def test_dtw_matches_brute_force_recursion():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(6, 3)), rng.normal(size=(4, 3))
    c = np.linalg.norm(a[:, None] - b[None], axis=2)
    d = np.full((7, 5), np.inf)
    d[0, 0] = 0
    for i in range(1, 7):
        for j in range(1, 5):
            d[i, j] = c[i - 1, j - 1] + min(d[i - 1, j], d[i, j - 1], d[i - 1, j - 1])
    assert dtw(a, b) == pytest.approx(d[6, 4])


def test_start_at_goal_and_steps():
    m = episode_metrics(_xs(0), _xs(0), [0.0], called_stop=True)
    assert m.success == 1 and m.spl == 1.0 and m.steps == 0 and m.path_length == 0
    m = episode_metrics(_xs(0, 0, 1), _xs(0, 1), [1.0, 1.0, 0.0], called_stop=True, steps=5)
    assert m.steps == 5


def test_errors():
    with pytest.raises(MetricError, match="distances_to_goal"):
        episode_metrics(_xs(0, 1), _xs(0), [1.0], called_stop=True)
    with pytest.raises(MetricError, match="empty"):
        episode_metrics(np.zeros((0, 3)), _xs(0), [], called_stop=True)
    with pytest.raises(MetricError, match="empty"):
        episode_metrics(_xs(0), np.zeros((0, 3)), [1.0], called_stop=True)
    with pytest.raises(MetricError):
        episode_metrics(np.zeros((2, 2)), _xs(0), [1.0, 1.0], called_stop=True)
    with pytest.raises(MetricError):
        episode_metrics(_xs(0, 1), _xs(0), [1.0, -1.0], called_stop=True)
    with pytest.raises(MetricError):
        episode_metrics(_xs(0, 1), _xs(0), [1.0, np.nan], called_stop=True)
    with pytest.raises(MetricError):
        episode_metrics(_xs(0, 1), _xs(0), [1.0, 1.0], called_stop=True, success_distance=0)
    with pytest.raises(MetricError):
        episode_metrics(_xs(0, 1), _xs(0), [1.0, 1.0], called_stop=True, steps=-1)
    with pytest.raises(MetricError):
        aggregate([])


def test_wilson_interval_known_values():
    # Wilson 95% for 5/10: (0.2366, 0.7634)
    low, high = wilson_interval(5, 10)
    assert low == pytest.approx(0.2366, abs=1e-4) and high == pytest.approx(0.7634, abs=1e-4)
    low, high = wilson_interval(0, 20)
    assert low == 0.0 and high == pytest.approx(0.1611, abs=1e-4)
    assert wilson_interval(20, 20)[1] == 1.0
    with pytest.raises(MetricError):
        wilson_interval(3, 2)


def test_aggregate():
    eps = [
        EpisodeMetrics(1.0, 0.5, 1.0, 1.0, 0.8, 0.8, 10, 5.0),
        EpisodeMetrics(0.0, 0.0, 4.0, 1.0, 0.4, 0.0, 20, 7.0),
        EpisodeMetrics(1.0, 1.0, 0.5, 1.0, 0.9, 0.9, 30, 3.0),
        EpisodeMetrics(0.0, 0.0, 6.0, 0.0, 0.2, 0.0, 40, 9.0),
    ]
    agg = aggregate(eps)
    assert agg["success"].mean == 0.5 and agg["success"].method == "wilson"
    assert (agg["success"].low, agg["success"].high) == pytest.approx(wilson_interval(2, 4))
    assert agg["spl"].mean == pytest.approx(0.375) and agg["spl"].method == "bootstrap"
    assert agg["spl"].low <= 0.375 <= agg["spl"].high
    assert agg["steps"].mean == 25 and agg["oracle_success"].mean == 0.75
    assert aggregate(eps) == aggregate(eps)
    single = aggregate(eps[:1])
    assert math.isnan(single["spl"].low) and single["spl"].method == "none"
    assert single["success"].method == "wilson"


def test_bootstrap_interval_covers_mean():
    vals = np.random.default_rng(0).normal(2.0, 1.0, 200)
    low, high = bootstrap_interval(vals)
    assert (low, high) == bootstrap_interval(vals, seed=0) != bootstrap_interval(vals, seed=1)
    assert low < vals.mean() < high and high - low == pytest.approx(2 * 1.96 / 200**0.5, rel=0.2)


def test_psnr():
    a = np.zeros((4, 4, 3), np.uint8)
    assert psnr(a, a) == math.inf
    b = a.copy()
    b[:] = 10  # MSE 100
    assert psnr(a, b) == pytest.approx(10 * math.log10(255**2 / 100))
    with pytest.raises(FrameError):
        psnr(a, np.zeros((4, 5, 3), np.uint8))
    with pytest.raises(FrameError):
        psnr(a, a.astype(np.float32))
