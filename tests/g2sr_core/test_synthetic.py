"""Synthetic scene: determinism, exact depth, multi-view consistency, texture, trajectory bounds."""
from __future__ import annotations

import math

import numpy as np
import pytest

from g2sr_core.synthetic import (
    ROOM_MAX,
    ROOM_MIN,
    START_NS,
    SyntheticFrame,
    SyntheticScene,
    camera_trajectory,
    default_intrinsics,
    make_sequence,
)

W, H = 192, 144


@pytest.fixture(scope="module")
def scene() -> SyntheticScene:
    return SyntheticScene(seed=0)


def _facing_plus_x(eye) -> np.ndarray:
    """Optical camera at ``eye`` looking along world +x, level (x_cam = -y, y_cam = -z)."""
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = [0, -1, 0], [0, 0, -1], [1, 0, 0], eye
    return T


def _backproject(K, T, u, v, z) -> np.ndarray:  # pixels [N] + depth [N] -> world points [N, 3]
    pts = np.linalg.inv(K) @ np.stack([u, v, np.ones_like(u)]) * z
    return (T[:3, :3] @ pts).T + T[:3, 3]


def _project(K, T, X):  # world [N, 3] -> u, v, z [N]
    Tcw = np.linalg.inv(T)
    xc = X @ Tcw[:3, :3].T + Tcw[:3, 3]
    uvw = xc @ K.T
    return uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2], xc[:, 2]


def _bilinear(img, u, v):
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - u0, v - v0
    if img.ndim == 3:
        fu, fv = fu[:, None], fv[:, None]
    return (img[v0, u0] * (1 - fu) + img[v0, u0 + 1] * fu) * (1 - fv) + (img[v0 + 1, u0] * (1 - fu) + img[v0 + 1, u0 + 1] * fu) * fv


def test_same_seed_gives_identical_arrays(scene):
    K, T = default_intrinsics(W, H), camera_trajectory(3, seed=0)[2]
    rgb_a, depth_a = scene.render(K, T, W, H)
    rgb_b, depth_b = SyntheticScene(seed=0).render(K, T, W, H)
    assert np.array_equal(rgb_a, rgb_b) and np.array_equal(depth_a, depth_b, equal_nan=True)
    assert rgb_a.dtype == np.uint8 and rgb_a.shape == (H, W, 3)
    assert depth_a.dtype == np.float32 and depth_a.shape == (H, W)
    rgb_c, depth_c = SyntheticScene(seed=1).render(K, T, W, H)
    assert not np.array_equal(rgb_a, rgb_c)  # the seed selects textures...
    assert np.array_equal(depth_a, depth_c, equal_nan=True)  # ...not geometry
    assert all(np.array_equal(p, q) for p, q in zip(camera_trajectory(5, seed=3), camera_trajectory(5, seed=3)))
    assert not np.allclose(camera_trajectory(2, seed=3)[1], camera_trajectory(2, seed=4)[1])
    # A sequence is the seed's scene rendered along the seed's trajectory.
    for frame, T in zip(make_sequence(3, 48, 32, seed=0), camera_trajectory(3, seed=0)):
        assert np.array_equal(frame.T_world_cam, T)
        rgb, depth = scene.render(default_intrinsics(48, 32), T, 48, 32)
        assert np.array_equal(frame.rgb, rgb) and np.array_equal(frame.depth, depth, equal_nan=True)


def test_head_on_wall_depth_is_analytic(scene):
    K = default_intrinsics(W, H)
    eye = np.array([0.0, 0.3, 2.0])
    rgb, depth = scene.render(K, _facing_plus_x(eye), W, H)
    # Rays within +-10 degrees of the horizon and +-20 degrees of the axis meet wall x = +3 unoccluded.
    f, cx, cy = K[0, 0], K[0, 2], K[1, 2]
    rows = slice(int(cy - f * math.tan(math.radians(10))), int(cy + f * math.tan(math.radians(10))))
    cols = slice(int(cx - f * math.tan(math.radians(20))), int(cx + f * math.tan(math.radians(20))))
    block = depth[rows, cols]
    assert block.size > 1000
    # Camera z of the hit, not ray length: constant over the whole fronto-parallel wall.
    np.testing.assert_allclose(block, ROOM_MAX[0] - eye[0], rtol=1e-5)
    t, face = scene.raycast(eye, np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]))
    np.testing.assert_allclose(t, [3.0, 1.0, 2.0], rtol=1e-5)
    assert len(set(face.tolist())) == 3


def test_depth_pixels_reproject_consistently_across_frames(scene):
    K = default_intrinsics(W, H)
    poses = camera_trajectory(12, seed=0)
    Ta, Tb = poses[0], poses[11]  # ~30 cm and a few degrees apart
    rgb_a, depth_a = scene.render(K, Ta, W, H)
    rgb_b, depth_b = scene.render(K, Tb, W, H)
    assert np.isfinite(depth_a).all() and np.isfinite(depth_b).all()
    v, u = np.mgrid[0:H:3, 0:W:3].reshape(2, -1).astype(np.float64)
    X = _backproject(K, Ta, u, v, depth_a[v.astype(int), u.astype(int)].astype(np.float64))
    ub, vb, zb = _project(K, Tb, X)
    inside = (ub >= 1) & (ub <= W - 2) & (vb >= 1) & (vb <= H - 2) & (zb > 0)
    assert inside.mean() > 0.6
    u, v, X, ub, vb, zb = u[inside], v[inside], X[inside], ub[inside], vb[inside], zb[inside]
    # Where the scene says B sees that point: cast B's ray through the projected pixel.
    dirs = (Tb[:3, :3] @ (np.linalg.inv(K) @ np.stack([ub, vb, np.ones_like(ub)]))).T
    t, _ = scene.raycast(Tb[:3, 3], dirs)
    Y = Tb[:3, 3] + t[:, None] * dirs
    ua, va, _ = _project(K, Ta, Y)
    err = np.hypot(ua - u, va - v)
    visible = np.abs(t - zb) < 1e-3 * zb  # B's first hit is the same surface point (not occluded)
    assert visible.mean() > 0.9
    assert np.percentile(err[visible], 99) < 0.5 and np.median(err[visible]) < 0.01
    # B's rendered depth map agrees at the projected pixels (smooth surfaces), and so do the colours.
    patch = np.stack([depth_b[np.floor(vb).astype(int) + dy, np.floor(ub).astype(int) + dx] for dy in (0, 1) for dx in (0, 1)])
    smooth = visible & (patch.max(0) - patch.min(0) < 0.02 * zb)
    assert smooth.mean() > 0.8
    rel = np.abs(_bilinear(depth_b, ub, vb) - zb)[smooth] / zb[smooth]  # bilinear across creases is not exact
    assert np.median(rel) < 1e-4 and np.percentile(rel, 98) < 2e-3
    ca = rgb_a[v.astype(int), u.astype(int)].astype(np.float64)[smooth]
    cb = _bilinear(rgb_b.astype(np.float64), ub, vb)[smooth]
    matched = np.abs(ca - cb).mean()
    shuffled = np.abs(ca - np.random.default_rng(0).permutation(cb)).mean()
    assert matched < 0.25 * shuffled


def test_textures_have_gradient_energy(scene):
    K = default_intrinsics(W, H)
    for T in camera_trajectory(40, seed=0)[::13]:
        rgb, _ = scene.render(K, T, W, H)
        grey = rgb.astype(np.float64).mean(-1)
        grad = np.hypot(np.diff(grey, axis=1)[:-1], np.diff(grey, axis=0)[:, :-1])
        assert grad.mean() > 3.0
        blocks = grey[: H // 8 * 8, : W // 8 * 8].reshape(H // 8, 8, W // 8, 8).std(axis=(1, 3))
        assert (blocks > 2.0).mean() > 0.9  # texture everywhere, no flat regions
        assert rgb.std() > 20


def _rotation_deg(Ra, Rb) -> float:
    return math.degrees(math.acos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1.0, 1.0)))


@pytest.mark.parametrize("seed", [0, 7])
def test_trajectory_steps_and_view_range(scene, seed):
    poses = camera_trajectory(150, seed=seed)
    assert len(poses) == 150
    steps = np.array([np.linalg.norm(b[:3, 3] - a[:3, 3]) for a, b in zip(poses, poses[1:])])
    rots = np.array([_rotation_deg(a[:3, :3], b[:3, :3]) for a, b in zip(poses, poses[1:])])
    assert steps.min() >= 0.02 and steps.max() <= 0.04
    assert rots.max() <= 1.5 and rots.mean() > 0.1
    for T in poses:
        assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9) and np.linalg.det(T[:3, :3]) > 0
        assert np.all(T[:3, 3] > ROOM_MIN + 0.5) and np.all(T[:3, 3] < ROOM_MAX - 0.5)
        assert T[2, 0] == pytest.approx(0.0, abs=1e-9)  # no roll: image x stays horizontal
    K = default_intrinsics(64, 48)
    for T in poses[::30]:
        _, depth = scene.render(K, T, 64, 48)
        assert np.isfinite(depth).all() and depth.min() > 0.8 and depth.max() < 6.0


def test_intrinsics_and_sequence_metadata():
    K = default_intrinsics(512, 384)
    assert math.degrees(2 * math.atan(256 / K[0, 0])) == pytest.approx(60.0)
    assert K[0, 0] == K[1, 1] and (K[0, 2], K[1, 2]) == (255.5, 191.5)
    frames = make_sequence(num_frames=3, width=40, height=30, fps=20.0, seed=5)
    assert all(isinstance(f, SyntheticFrame) for f in frames)
    assert [f.stamp_ns for f in frames] == [START_NS, START_NS + 50_000_000, START_NS + 100_000_000]
    assert frames[0].rgb.shape == (30, 40, 3) and frames[0].depth.shape == (30, 40)
    assert np.array_equal(frames[1].K, default_intrinsics(40, 30))
    assert frames[2].T_world_cam.dtype == np.float64
    with pytest.raises(ValueError):
        make_sequence(num_frames=2, fps=0.0)
    with pytest.raises(ValueError):
        camera_trajectory(0)
