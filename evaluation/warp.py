"""The paper's warp error: temporal consistency of a decorruptor's consecutive output frames.

The paper reports "warp error" (its Table 4) without a formula; we use the standard definition of
Lai et al., "Learning Blind Video Temporal Consistency" (ECCV 2018), which the term refers to:

    E_warp(O_prev, O_cur) = 1 / sum_x M(x) * sum_x M(x) * || O_prev(x) - O_cur(x + F(x)) ||_2^2

with frames in [0, 1] RGB (the squared norm sums the three channels), ``F`` the optical flow from
the previous to the current frame computed on the *clean* frames (never on the outputs, so a
decorruptor cannot lower its error by moving things), and ``M`` the non-occlusion mask. The flow
comes from one of two sources:

- :func:`flow_from_depth_pose`: exact, from the clean previous depth and the two camera poses
  (the embedded world gives both); occlusion by a depth test against the current depth;
- :func:`flow_dis`: OpenCV DIS optical flow between the clean frames, occlusion by
  forward-backward consistency (Sundaram et al. 2010, as Lai et al. and Ruder et al. 2016).

Conventions: pixel (u, v) is column u, row v, with integer coordinates at pixel centres (as
``cv2.remap``); ``K`` maps camera points to these coordinates; depth is z-depth in metres; poses
are 4x4 camera-to-world matrices in the OpenCV camera convention (x right, y down, z forward).
A flow is an HxWx2 float32 array ``(du, dv)`` on the *previous* frame's grid: the point seen at
pixel x of the previous frame is seen at x + F(x) in the current frame.

Scale, measured on the embedded world (2 val_unseen oracle episodes, 80 frame pairs, 128x128,
exact flow): clean frames 0.0007; raw corrupted frames at severity 3 / 5: gaussian_noise 0.13 /
0.40, shot_noise 0.16 / 0.47, snow 0.047 / 0.030, fog 0.091 / 0.106, jpeg 0.003 / 0.006,
contrast 0.002 / 0.003 (the paper's unwrapped NaVid: 0.47, 0.52, 0.12, 0.28, 0.09, 0.03).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from flowdec.decorruptor import check_frame
from flowdec.errors import FlowDecError, FrameError

#: Forward-backward consistency thresholds (Sundaram et al. 2010): a pixel is occluded when
#: |F + B|^2 > FB_ALPHA * (|F|^2 + |B|^2) + FB_BETA, B the backward flow at x + F(x).
FB_ALPHA: float = 0.01
FB_BETA: float = 0.5


class WarpError(FlowDecError, ValueError):
    """Bad input to the warp-error functions (shapes, poses, intrinsics, flows)."""


def _check_depth(depth: object, name: str) -> np.ndarray:
    arr = np.asarray(depth)
    if arr.ndim != 2 or arr.size == 0:
        raise WarpError(f"{name} must be an HxW array, got shape {arr.shape}")
    return arr.astype(np.float64)


def _check_pose(pose: object, name: str) -> np.ndarray:
    arr = np.asarray(pose, dtype=np.float64)
    if arr.shape != (4, 4) or not np.all(np.isfinite(arr)):
        raise WarpError(f"{name} must be a finite 4x4 matrix, got shape {arr.shape}")
    if not np.allclose(arr[3], [0, 0, 0, 1]):
        raise WarpError(f"{name} must be a rigid transform with last row 0 0 0 1")
    return arr


def _check_k(k: object) -> np.ndarray:
    arr = np.asarray(k, dtype=np.float64)
    if arr.shape != (3, 3) or not np.all(np.isfinite(arr)) or abs(np.linalg.det(arr)) < 1e-12:
        raise WarpError(f"K must be an invertible 3x3 pinhole matrix, got {arr.shape}")
    if not np.allclose(arr[2], [0, 0, 1]):
        raise WarpError(f"K's last row must be 0 0 1, got {arr[2]}")
    return arr


def _check_flow(flow: object, shape: tuple[int, int]) -> np.ndarray:
    arr = np.asarray(flow)
    if arr.shape != (*shape, 2):
        raise WarpError(f"flow must have shape {(*shape, 2)}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise WarpError("flow has non-finite values")
    return arr.astype(np.float32)


def _grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    return np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))


def flow_from_depth_pose(
    depth_prev: np.ndarray,
    pose_prev: np.ndarray,
    pose_cur: np.ndarray,
    K: np.ndarray,
    depth_cur: np.ndarray | None = None,
    rel_tol: float = 0.05,
    abs_tol: float = 0.02,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact flow of a static scene from the previous depth and the two camera poses.

    Each pixel x of the previous frame is back-projected with its z-depth, moved into the current
    camera (``inv(pose_cur) @ pose_prev``) and projected with ``K``.

    Args:
        depth_prev: (H, W) z-depth of the previous frame in metres (non-finite or <= 0: invalid).
        pose_prev, pose_cur: 4x4 camera-to-world poses (OpenCV camera axes).
        K: 3x3 pinhole intrinsics of the frames.
        depth_cur: optional (H, W) z-depth of the current frame; when given, a pixel whose point
            lies behind the current surface at x + F(x) (by more than ``rel_tol`` * depth +
            ``abs_tol`` metres, nearest-pixel lookup) is occluded.
        rel_tol, abs_tol: the depth test's tolerances.

    Returns:
        flow: (H, W, 2) float32 (du, dv), previous -> current.
        valid: (H, W) bool: finite positive depth, in front of the current camera, landing inside
            the current frame (within the pixel-centre grid), and not occluded.
    """
    depth = _check_depth(depth_prev, "depth_prev")
    t_prev, t_cur = _check_pose(pose_prev, "pose_prev"), _check_pose(pose_cur, "pose_cur")
    k = _check_k(K)
    h, w = depth.shape
    u, v = _grid(h, w)
    finite = np.isfinite(depth) & (depth > 0)
    z = np.where(finite, depth, 1.0)
    rays = np.linalg.inv(k) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    pts = rays * z.ravel()  # (3, N) in the previous camera; rays have z = 1 for a pinhole K
    rel = np.linalg.inv(t_cur) @ t_prev
    cur = rel[:3, :3] @ pts + rel[:3, 3:4]
    zc = cur[2]
    in_front = zc > 1e-6
    proj = k @ cur
    with np.errstate(divide="ignore", invalid="ignore"):
        u2 = np.where(in_front, proj[0] / np.where(in_front, proj[2], 1.0), 0.0)
        v2 = np.where(in_front, proj[1] / np.where(in_front, proj[2], 1.0), 0.0)
    u2, v2, zc, in_front = (a.reshape(h, w) for a in (u2, v2, zc, in_front))
    eps = 1e-6  # round-off of an identity motion must not push border pixels out
    inside = (u2 >= -eps) & (u2 <= w - 1 + eps) & (v2 >= -eps) & (v2 <= h - 1 + eps)
    valid = finite & in_front & inside
    if depth_cur is not None:
        dcur = _check_depth(depth_cur, "depth_cur")
        if dcur.shape != depth.shape:
            raise WarpError(f"depth_cur shape {dcur.shape} != depth_prev shape {depth.shape}")
        ui = np.clip(np.rint(u2), 0, w - 1).astype(np.intp)
        vi = np.clip(np.rint(v2), 0, h - 1).astype(np.intp)
        surface = dcur[vi, ui]
        ok = np.isfinite(surface) & (surface > 0)
        visible = zc <= np.where(ok, surface, np.inf) * (1 + rel_tol) + abs_tol
        valid &= ok & visible
    flow = np.stack([u2 - u, v2 - v], axis=-1)
    flow[~valid] = 0.0
    return flow.astype(np.float32), valid


def warp(frame: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """Backward-warp ``frame`` (the current frame) to the previous frame's grid.

    ``out(x) = frame(x + flow(x))`` by bilinear ``cv2.remap`` (border replicated; the valid mask
    of the flow marks which pixels mean anything).

    Args:
        frame: (H, W) or (H, W, C) array (uint8 or float), sampled.
        flow: (H, W, 2) flow previous -> current on the output grid.

    Returns:
        The warped frame, same shape and dtype as ``frame``.
    """
    arr = np.asarray(frame)
    if arr.ndim not in (2, 3) or arr.size == 0:
        raise WarpError(f"frame must be HxW or HxWxC, got shape {arr.shape}")
    h, w = arr.shape[:2]
    fl = _check_flow(flow, (h, w))
    u, v = _grid(h, w)
    map_x = (u + fl[..., 0]).astype(np.float32)
    map_y = (v + fl[..., 1]).astype(np.float32)
    src = arr if arr.dtype in (np.uint8, np.float32) else arr.astype(np.float32)
    out = cv2.remap(
        np.ascontiguousarray(src), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    if arr.ndim == 3 and out.ndim == 2:
        out = out[..., None]
    return out.astype(arr.dtype, copy=False)


def _global_shift(gray_a: np.ndarray, gray_b: np.ndarray) -> tuple[float, float]:
    """The dominant translation a -> b by phase correlation (a turn is nearly one shift)."""
    a, b = gray_a.astype(np.float64), gray_b.astype(np.float64)
    window = cv2.createHanningWindow((a.shape[1], a.shape[0]), cv2.CV_64F)
    (dx, dy), _ = cv2.phaseCorrelate(a, b, window)
    return float(dx), float(dy)


def _dis(gray_a: np.ndarray, gray_b: np.ndarray, preset: int) -> np.ndarray:
    """DIS flow a -> b, initialised with the global shift so large turns are found too."""
    h, w = gray_a.shape
    init = np.zeros((h, w, 2), np.float32)
    init[..., 0], init[..., 1] = _global_shift(gray_a, gray_b)
    return cv2.DISOpticalFlow_create(preset).calc(gray_a, gray_b, init)


def flow_dis(
    clean_a: np.ndarray,
    clean_b: np.ndarray,
    preset: int = cv2.DISOPTICAL_FLOW_PRESET_FAST,
    fb_alpha: float = FB_ALPHA,
    fb_beta: float = FB_BETA,
) -> tuple[np.ndarray, np.ndarray]:
    """Optical flow a -> b between two clean RGB frames with OpenCV DIS, and an occlusion mask.

    DIS's coarse-to-fine pyramid is shallow on small frames (about 2 levels at 128x128), so a
    turn of 15-30 degrees (tens of pixels) would be missed: the flow is initialised with the
    global shift found by phase correlation and DIS refines it. The backward flow b -> a is
    computed the same way; pixel x is valid when x + F(x) lies inside the frame and forward and
    backward agree: |F(x) + B(x + F(x))|^2 <= fb_alpha (|F|^2 + |B|^2) + fb_beta.

    Args:
        clean_a, clean_b: HxWx3 uint8 RGB frames of the same shape (at least 8x8).
        preset: a ``cv2.DISOPTICAL_FLOW_PRESET_*`` value (FAST: on rendered frames it was more
            accurate than MEDIUM in our checks, and faster).

    Returns:
        flow: (H, W, 2) float32 a -> b; valid: (H, W) bool.
    """
    check_frame(clean_a, "clean_a")
    check_frame(clean_b, "clean_b")
    if clean_a.shape != clean_b.shape:
        raise FrameError(f"frames differ in shape: {clean_a.shape} vs {clean_b.shape}")
    h, w = clean_a.shape[:2]
    if h < 8 or w < 8:
        raise FrameError(f"DIS optical flow needs frames of at least 8x8, got {h}x{w}")
    ga = cv2.cvtColor(np.ascontiguousarray(clean_a), cv2.COLOR_RGB2GRAY)
    gb = cv2.cvtColor(np.ascontiguousarray(clean_b), cv2.COLOR_RGB2GRAY)
    fwd = _dis(ga, gb, preset)
    bwd = _dis(gb, ga, preset)
    bwd_at = warp(bwd, fwd)
    u, v = _grid(h, w)
    tu, tv = u + fwd[..., 0], v + fwd[..., 1]
    inside = (tu >= 0) & (tu <= w - 1) & (tv >= 0) & (tv <= h - 1)
    lhs = np.sum((fwd + bwd_at) ** 2, axis=-1)
    rhs = fb_alpha * (np.sum(fwd**2, axis=-1) + np.sum(bwd_at**2, axis=-1)) + fb_beta
    return fwd.astype(np.float32), inside & (lhs <= rhs)


def warp_error(
    out_prev: np.ndarray, out_cur: np.ndarray, flow: np.ndarray, mask: np.ndarray
) -> float:
    """Lai et al.'s warp error between two consecutive output frames.

    ``mean over mask of || out_prev(x) - out_cur(x + flow(x)) ||^2`` with RGB in [0, 1] (the norm
    sums the channels, so values lie in [0, 3]).

    Args:
        out_prev, out_cur: HxWx3 uint8 decorrupted (or corrupted) frames at steps t-1 and t.
        flow: (H, W, 2) flow previous -> current of the *clean* frames (:func:`flow_from_depth_pose`
            or :func:`flow_dis`).
        mask: (H, W) bool, True where the flow is valid and not occluded.

    Returns:
        The warp error; NaN when the mask is empty (no pixel can be compared).
    """
    check_frame(out_prev, "out_prev")
    check_frame(out_cur, "out_cur")
    if out_prev.shape != out_cur.shape:
        raise FrameError(f"frames differ in shape: {out_prev.shape} vs {out_cur.shape}")
    h, w = out_prev.shape[:2]
    fl = _check_flow(flow, (h, w))
    m = np.asarray(mask)
    if m.shape != (h, w):
        raise WarpError(f"mask must have shape {(h, w)}, got {m.shape}")
    m = m.astype(bool)
    count = int(m.sum())
    if count == 0:
        return math.nan
    prev = out_prev.astype(np.float32) / 255.0
    warped = warp(out_cur.astype(np.float32) / 255.0, fl)
    sq = np.sum((prev - warped) ** 2, axis=-1)
    return float(sq[m].sum() / count)


def warp_error_depth_pose(
    out_prev: np.ndarray,
    out_cur: np.ndarray,
    depth_prev: np.ndarray,
    pose_prev: np.ndarray,
    pose_cur: np.ndarray,
    K: np.ndarray,
    depth_cur: np.ndarray | None = None,
) -> float:
    """:func:`warp_error` with the exact flow of the clean world (:func:`flow_from_depth_pose`)."""
    flow, valid = flow_from_depth_pose(depth_prev, pose_prev, pose_cur, K, depth_cur)
    return warp_error(out_prev, out_cur, flow, valid)


def warp_error_dis(
    out_prev: np.ndarray, out_cur: np.ndarray, clean_prev: np.ndarray, clean_cur: np.ndarray
) -> float:
    """:func:`warp_error` with DIS flow of the clean frames (see :func:`flow_dis`)."""
    flow, valid = flow_dis(clean_prev, clean_cur)
    return warp_error(out_prev, out_cur, flow, valid)


def episode_warp_error(
    outputs: Sequence[np.ndarray],
    *,
    depths: Sequence[np.ndarray] | None = None,
    poses: Sequence[np.ndarray] | None = None,
    K: np.ndarray | None = None,
    clean: Sequence[np.ndarray] | None = None,
) -> float:
    """Mean warp error over the consecutive output pairs of one episode.

    Give ``depths``, ``poses`` and ``K`` of the clean world (exact flow, depth-tested occlusion),
    or ``clean`` frames (DIS flow). Pairs with an empty mask are skipped; NaN if none is left or
    the episode has fewer than two frames.
    """
    n = len(outputs)
    use_depth = depths is not None or poses is not None or K is not None
    if use_depth:
        if depths is None or poses is None or K is None:
            raise WarpError("exact flow needs depths, poses and K together")
        if len(depths) != n or len(poses) != n:
            raise WarpError(f"{n} outputs but {len(depths)} depths and {len(poses)} poses")
    elif clean is None:
        raise WarpError("give depths, poses and K, or the clean frames")
    elif len(clean) != n:
        raise WarpError(f"{n} outputs but {len(clean)} clean frames")
    errors = []
    for t in range(1, n):
        if use_depth:
            e = warp_error_depth_pose(
                outputs[t - 1], outputs[t], depths[t - 1], poses[t - 1], poses[t], K, depths[t]
            )
        else:
            e = warp_error_dis(outputs[t - 1], outputs[t], clean[t - 1], clean[t])
        if not math.isnan(e):
            errors.append(e)
    return float(np.mean(errors)) if errors else math.nan
