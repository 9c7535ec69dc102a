import math

import numpy as np
import pytest

from evaluation.warp import (
    WarpError,
    episode_warp_error,
    flow_dis,
    flow_from_depth_pose,
    warp,
    warp_error,
    warp_error_depth_pose,
    warp_error_dis,
)
from flowdec.errors import FrameError

H = W = 64
F = 60.0
K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]])


def _pose(yaw_deg: float = 0.0, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Camera-to-world pose: rotation about the camera's y (down) axis, then translation."""
    a = math.radians(yaw_deg)
    pose = np.eye(4)
    pose[:3, :3] = [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
    pose[:3, 3] = t
    return pose


def _texture(x: np.ndarray, y: np.ndarray, seed: int = 0) -> np.ndarray:
    """A smooth random (non-periodic) colour texture on the plane, x, y in world metres."""
    import cv2

    tex = np.random.default_rng(seed).random((256, 256, 3)).astype(np.float32)
    tex = cv2.GaussianBlur(tex, (0, 0), 4.0)
    tex = (tex - tex.mean()) / tex.std() * 0.2 + 0.5
    texel = 0.02  # metres; the texture spans 5.12 m centred on the origin
    mx = (x / texel + 128).astype(np.float32).reshape(1, -1)
    my = (y / texel + 128).astype(np.float32).reshape(1, -1)
    return cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)[0]


def _render(pose: np.ndarray, plane_z: float = 3.0, seed: int = 0):
    """Ray-cast the textured plane z = plane_z (world): RGB uint8 and z-depth of the view."""
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    rays = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])  # z = 1
    dirs = pose[:3, :3] @ rays
    s = (plane_z - pose[2, 3]) / dirs[2]  # ray parameter; camera z of the hit is s
    hit = pose[:3, 3:4] + dirs * s
    rgb = _texture(hit[0], hit[1], seed).reshape(H, W, 3)
    return (np.clip(rgb, 0, 1) * 255).round().astype(np.uint8), s.reshape(H, W)


def test_translation_flow_hand_computed():
    depth = np.full((H, W), 2.0)
    # camera moves 0.2 m right: u' = cx + F (X - 0.2) / 2 = u - F * 0.1 = u - 6
    flow, valid = flow_from_depth_pose(depth, _pose(), _pose(t=(0.2, 0, 0)), K)
    assert np.allclose(flow[valid], [-6.0, 0.0], atol=1e-5)
    assert not valid[:, :6].any() and valid[:, 6:].all()
    # camera moves 0.5 m forward: u' - cx = (u - cx) * 2 / 1.5
    flow, valid = flow_from_depth_pose(depth, _pose(), _pose(t=(0, 0, 0.5)), K)
    assert valid[H // 2, W // 2] and not valid[0, 0]
    u = 40.0
    assert flow[10, 40, 0] == pytest.approx((u - K[0, 2]) * (2 / 1.5 - 1), abs=1e-4)
    assert flow[10, 40, 1] == pytest.approx((10 - K[1, 2]) * (2 / 1.5 - 1), abs=1e-4)


def test_rotation_flow_hand_computed_and_depth_independent():
    # a yaw of 10 degrees moves the point seen at the principal point to u = cx - F tan(10 deg)
    k = K.copy()
    k[:2, 2] = 32.0  # integer principal point, so a pixel sits on it
    flow1, valid1 = flow_from_depth_pose(np.full((H, W), 1.0), _pose(), _pose(10.0), k)
    flow5, valid5 = flow_from_depth_pose(np.full((H, W), 5.0), _pose(), _pose(10.0), k)
    assert flow5[32, 32, 0] == pytest.approx(-F * math.tan(math.radians(10)), abs=1e-4)
    assert flow5[32, 32, 1] == pytest.approx(0.0, abs=1e-6)
    # off the axis: u' = cx + F tan(atan((u - cx) / F) - 10 deg)
    expected = 32 + F * math.tan(math.atan((50 - 32) / F) - math.radians(10)) - 50
    assert flow5[32, 50, 0] == pytest.approx(expected, abs=1e-4)
    # pure rotation: the flow does not depend on depth
    assert np.array_equal(valid1, valid5) and np.allclose(flow1, flow5, atol=1e-4)


def test_depth_test_marks_occlusion():
    depth = np.full((H, W), 3.0)
    depth_cur = depth.copy()
    depth_cur[20:30, 20:30] = 1.0  # something appeared in front in the current view
    flow, valid = flow_from_depth_pose(depth, _pose(), _pose(), K, depth_cur=depth_cur)
    assert not valid[20:30, 20:30].any() and valid[:20].all()
    depth_bad = depth.copy()
    depth_bad[0, 0] = np.inf
    depth_bad[0, 1] = 0.0
    _, valid = flow_from_depth_pose(depth_bad, _pose(), _pose(), K)
    assert not valid[0, 0] and not valid[0, 1] and valid[1:].all()


@pytest.mark.parametrize(
    "motion",
    [
        dict(t=(0.15, 0.0, 0.0)),
        dict(t=(0, 0, 0.3)),
        dict(yaw_deg=8),
        dict(yaw_deg=-15, t=(0, 0, 0.2)),
    ],
)
def test_warp_error_near_zero_for_known_motion(motion):
    pose0, pose1 = _pose(), _pose(**motion)
    img0, d0 = _render(pose0)
    img1, d1 = _render(pose1)
    err = warp_error_depth_pose(img0, img1, d0, pose0, pose1, K, d1)
    no_comp = warp_error(img0, img1, np.zeros((H, W, 2), np.float32), np.ones((H, W), bool))
    unrelated, _ = _render(pose1, seed=1)
    err_unrelated = warp_error_depth_pose(img0, unrelated, d0, pose0, pose1, K, d1)
    assert err < 1e-3  # bilinear resampling of the rendered texture is all that is left
    assert no_comp > 100 * err
    assert err_unrelated > 0.05
    # DIS flow on the clean frames (initialised by phase correlation) is small as well
    err_dis = warp_error_dis(img0, img1, img0, img1)
    assert err_dis < 0.05 * no_comp and err_dis < 5e-3


def test_noise_raises_warp_error():
    pose0, pose1 = _pose(), _pose(t=(0.1, 0, 0))
    (img0, d0), (img1, d1) = _render(pose0), _render(pose1)
    rng = np.random.default_rng(0)
    noisy = [np.clip(i + rng.normal(0, 40, i.shape), 0, 255).astype(np.uint8) for i in (img0, img1)]
    clean_err = warp_error_depth_pose(img0, img1, d0, pose0, pose1, K, d1)
    noisy_err = warp_error_depth_pose(*noisy, d0, pose0, pose1, K, d1)
    # independent noise of std s per channel: E|n0 - n1|^2 = 3 * 2 s^2 (s in [0, 1])
    assert noisy_err == pytest.approx(6 * (40 / 255) ** 2, rel=0.15)
    assert noisy_err > 50 * clean_err


def test_warp_pure_shift_and_dis_recovers_it():
    rng = np.random.default_rng(1)
    base = rng.integers(0, 256, (80, 96, 3), dtype=np.uint8)
    import cv2

    base = cv2.GaussianBlur(base, (0, 0), 1.5)
    prev = base[10:74, 10:90]
    cur = base[8:72, 7:87]  # scene point at prev (x, y) is at cur (x + 3, y + 2)
    flow = np.zeros(prev.shape[:2] + (2,), np.float32)
    flow[..., 0], flow[..., 1] = 3.0, 2.0
    warped = warp(cur, flow)
    assert np.array_equal(warped[:-2, :-3], prev[:-2, :-3])
    est, valid = flow_dis(prev, cur)
    assert valid.mean() > 0.8 and not valid[:, -2:].any()
    assert np.median(np.abs(est[valid] - [3.0, 2.0])) < 0.25
    assert warp_error(prev, cur, est, valid) < 0.3 * warp_error(
        prev, cur, np.zeros_like(est), np.ones(valid.shape, bool)
    )


def test_episode_warp_error():
    poses = [_pose(t=(0.05 * i, 0, 0)) for i in range(4)]
    renders = [_render(p) for p in poses]
    frames, depths = [r[0] for r in renders], [r[1] for r in renders]
    exact = episode_warp_error(frames, depths=depths, poses=poses, K=K)
    dis = episode_warp_error(frames, clean=frames)
    assert exact < 2e-4 and dis < 5e-3
    rng = np.random.default_rng(0)
    noisy = [rng.integers(0, 256, f.shape, dtype=np.uint8) for f in frames]
    assert episode_warp_error(noisy, depths=depths, poses=poses, K=K) > 0.3
    assert math.isnan(episode_warp_error(frames[:1], clean=frames[:1]))
    with pytest.raises(WarpError):
        episode_warp_error(frames, depths=depths, K=K)
    with pytest.raises(WarpError):
        episode_warp_error(frames, clean=frames[:2])


def test_empty_mask_and_errors():
    img, d = _render(_pose())
    assert math.isnan(warp_error(img, img, np.zeros((H, W, 2)), np.zeros((H, W), bool)))
    with pytest.raises(FrameError):
        warp_error(img, img[:10], np.zeros((H, W, 2)), np.ones((H, W), bool))
    with pytest.raises(WarpError):
        warp_error(img, img, np.zeros((H, W, 3)), np.ones((H, W), bool))
    with pytest.raises(WarpError):
        warp_error(img, img, np.zeros((H, W, 2)), np.ones((H, 3), bool))
    with pytest.raises(WarpError):
        flow_from_depth_pose(d, np.eye(3), _pose(), K)
    with pytest.raises(WarpError):
        flow_from_depth_pose(d, _pose(), _pose(), np.zeros((3, 3)))
    with pytest.raises(WarpError):
        flow_from_depth_pose(d[..., None], _pose(), _pose(), K)
    with pytest.raises(WarpError):
        flow_from_depth_pose(d, _pose(), _pose(), K, depth_cur=d[:5])
    with pytest.raises(FrameError):
        flow_dis(img[:4, :4], img[:4, :4])
