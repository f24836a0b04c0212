"""Affine splat tracking: exact maths on analytic flows, then DIS on rendered homography pairs."""
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from g2sr_core.flow import FlowConfig, build_flow, flow_forward_backward
from g2sr_core.image import to_rgb_float
from g2sr_core.track import BORDER_MARGIN_PX, sample_flow, track_splats, trackable_blocks
from g2sr_core.types import Splats2D

W, H = 512, 384


def _splats(means: np.ndarray, su: np.ndarray, sv: np.ndarray, theta: np.ndarray) -> Splats2D:
    c, s = np.cos(theta), np.sin(theta)
    R = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # [N, 2, 2]
    S = R @ (np.stack([su**2, sv**2], -1)[:, :, None] * np.eye(2)) @ R.transpose(0, 2, 1)
    n = len(means)
    colors = torch.linspace(0, 1, 3 * n).reshape(n, 3)
    return Splats2D(torch.tensor(means, dtype=torch.float32), torch.tensor(S, dtype=torch.float32), colors, torch.linspace(0.1, 1, n))


def _grid_splats(step: int = 8, lo: float = 2.0, hi: float = 4.0, seed: int = 1) -> Splats2D:
    """Splats of realistic size (std lo..hi px, random orientation) on a regular grid over the image."""
    us, vs = np.meshgrid(np.arange(step / 2, W, step), np.arange(step / 2, H, step))
    means = np.stack([us.ravel(), vs.ravel()], 1)
    rng = np.random.default_rng(seed)
    n = len(means)
    return _splats(means, rng.uniform(lo, hi, n), rng.uniform(lo, hi, n), rng.uniform(0, math.pi, n))


def _affine_flow(A: np.ndarray, t: np.ndarray, h: int = 60, w: int = 80) -> torch.Tensor:
    """Exact flow of x -> A x + t: flow(x) = (A - I) x + t, [h, w, 2]."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    x = np.stack([u, v], -1)
    return torch.tensor(x @ (A - np.eye(2)).T + t, dtype=torch.float32)


# ---------------------------------------------------------------- sample_flow


def test_sample_flow_is_exact_on_linear_fields_and_nan_outside():
    A, t = np.array([[1.1, 0.2], [-0.1, 0.95]]), np.array([3.0, -2.0])
    flow = _affine_flow(A, t)
    rng = np.random.default_rng(0)
    pts = torch.tensor(rng.uniform([0, 0], [79, 59], (4, 5, 2)), dtype=torch.float32)  # any leading shape
    expected = pts @ torch.tensor(A - np.eye(2), dtype=torch.float32).T + torch.tensor(t, dtype=torch.float32)
    torch.testing.assert_close(sample_flow(flow, pts), expected, atol=1e-4, rtol=0)
    corners = torch.tensor([[0.0, 0.0], [79.0, 59.0], [79.0, 0.0]])
    torch.testing.assert_close(sample_flow(flow, corners), flow[[0, 59, 0], [0, 79, 79]])
    outside = torch.tensor([[-0.01, 5.0], [79.01, 5.0], [5.0, 59.5], [float("nan"), 3.0], [float("inf"), 3.0]])
    assert torch.isnan(sample_flow(flow, outside)).all()
    with pytest.raises(ValueError):
        sample_flow(flow[..., :1], pts)


# ---------------------------------------------------------------- tracking maths on exact flows


def test_affine_flow_is_recovered_exactly():
    A, t = np.array([[1.08, 0.12], [-0.07, 0.93]]), np.array([4.5, -3.25])
    fwd = _affine_flow(A, t)
    # Backward flow of the inverse map, so forward-backward is consistent.
    Ai = np.linalg.inv(A)
    bwd = _affine_flow(Ai, -Ai @ t)
    sp = _splats(np.array([[30.0, 25.0], [40.5, 30.25], [25.0, 20.0]]), np.array([2.0, 3.0, 4.0]), np.array([1.0, 2.5, 4.0]), np.array([0.3, 2.0, 0.0]))
    res = track_splats(sp, fwd, bwd)
    assert res.valid.all()
    At = torch.tensor(A, dtype=torch.float32)
    torch.testing.assert_close(res.affines, At.expand(3, 2, 2), atol=1e-4, rtol=0)
    expected_means = sp.means @ At.T + torch.tensor(t, dtype=torch.float32)
    torch.testing.assert_close(res.splats.means, expected_means, atol=1e-3, rtol=0)
    torch.testing.assert_close(res.splats.covs, At @ sp.covs @ At.T, atol=1e-3, rtol=1e-4)
    assert torch.equal(res.splats.colors, sp.colors) and torch.equal(res.splats.opacities, sp.opacities)


def _shift_flows(du: float) -> tuple[torch.Tensor, torch.Tensor]:
    fwd, bwd = torch.zeros(60, 80, 2), torch.zeros(60, 80, 2)
    fwd[..., 0], bwd[..., 0] = du, -du
    return fwd, bwd


def test_sigma_points_leaving_either_image_are_invalid():
    zero = torch.zeros(60, 80, 2)
    # Centre inside but a 3-px-std splat 2 px from the border: its sigma points leave the reference image.
    sp = _splats(np.array([[2.0, 30.0], [40.0, 30.0], [40.0, 57.0]]), np.full(3, 3.0), np.full(3, 3.0), np.zeros(3))
    res = track_splats(sp, zero, zero, border_margin_px=0.0)
    assert res.valid.tolist() == [False, True, False]
    # A constant shift pushes the splat's sigma points, not its centre, past the other image's edge.
    sp2 = _splats(np.array([[40.0, 30.0], [20.0, 30.0]]), np.full(2, 3.0), np.full(2, 3.0), np.zeros(2))
    res2 = track_splats(sp2, *_shift_flows(35.0), border_margin_px=0.0)
    assert res2.valid.tolist() == [False, True]  # 40 + 35 + 3√2 > 79


def test_border_margin_rejects_sigma_points_near_either_border():
    assert BORDER_MARGIN_PX == 8.0
    zero = torch.zeros(60, 80, 2)
    # 2-px std: sigma points 2√2 ≈ 2.83 px from the centre; centre u = 12 keeps them 9.2 px inside, u = 10 only 7.2.
    sp = _splats(np.array([[12.0, 30.0], [10.0, 30.0], [40.0, 12.0], [40.0, 49.0]]), np.full(4, 2.0), np.full(4, 2.0), np.zeros(4))
    assert track_splats(sp, zero, zero).valid.tolist() == [True, False, True, False]  # 49 + 2.83 > 59 - 8
    assert track_splats(sp, zero, zero, border_margin_px=0.0).valid.all()
    # In the other image: shifted by 30 px, a centre at u = 40 lands at 70 and its sigma points at 72.8 > 79 - 8.
    sp2 = _splats(np.array([[40.0, 30.0], [38.0, 30.0]]), np.full(2, 2.0), np.full(2, 2.0), np.zeros(2))
    assert track_splats(sp2, *_shift_flows(30.0)).valid.tolist() == [False, True]
    assert track_splats(sp2, *_shift_flows(30.0), border_margin_px=0.0).valid.all()
    with pytest.raises(ValueError, match="border_margin_px"):
        track_splats(sp, zero, zero, border_margin_px=-1.0)


def test_forward_backward_threshold():
    shift = torch.zeros(60, 80, 2)
    shift[..., 0] = 5.0
    bad_back = torch.zeros(60, 80, 2)
    bad_back[..., 0] = -3.0  # returns 2 px short of the start
    sp = _splats(np.array([[30.0, 30.0]]), np.array([2.0]), np.array([2.0]), np.array([0.0]))
    assert track_splats(sp, shift, bad_back, fb_threshold_px=3.0).valid.item()
    assert not track_splats(sp, shift, bad_back, fb_threshold_px=1.0).valid.item()


def test_nan_flow_and_bad_covariances_are_invalid_not_errors():
    A, t = np.array([[1.0, 0.05], [0.0, 1.02]]), np.array([1.0, 1.0])
    fwd = _affine_flow(A, t)
    bwd = _affine_flow(np.linalg.inv(A), -np.linalg.inv(A) @ t)
    fwd[:, :30] = float("nan")  # left part of the flow unknown
    sp = _splats(np.array([[10.0, 30.0], [50.0, 30.0], [50.0, 20.0], [60.0, 20.0]]), np.full(4, 2.0), np.full(4, 2.0), np.zeros(4))
    sp.covs[2] = torch.tensor([[1.0, 2.0], [2.0, 1.0]])  # indefinite
    sp.covs[3] = float("nan")
    res = track_splats(sp, fwd, bwd)
    assert res.valid.tolist() == [False, True, False, False]
    assert torch.isfinite(res.splats.means).all() and torch.isfinite(res.splats.covs).all() and torch.isfinite(res.affines).all()
    assert (res.splats.means[~res.valid] == 0).all() and (res.affines[~res.valid] == 0).all()


def test_shape_errors_and_empty_input():
    sp = _splats(np.array([[10.0, 10.0]]), np.array([2.0]), np.array([2.0]), np.array([0.0]))
    with pytest.raises(ValueError, match="differ"):
        track_splats(sp, torch.zeros(60, 80, 2), torch.zeros(60, 81, 2))
    with pytest.raises(ValueError):
        track_splats(sp, torch.zeros(60, 80), torch.zeros(60, 80))
    empty = sp.select(torch.zeros(1, dtype=torch.bool))
    res = track_splats(empty, torch.zeros(60, 80, 2), torch.zeros(60, 80, 2))
    assert res.valid.shape == (0,) and res.affines.shape == (0, 2, 2) and len(res.splats) == 0


def _splats_in_blocks(hb: int, wb: int, s: int, per_block: int, rng) -> Splats2D:
    """per_block random splats in each s-pixel block, centres anywhere in the block's open interval
    (s*b - 0.5, s*b + s - 0.5) as the detectors place them, std 0.35..4 px (the detector's bounds)."""
    n = hb * wb * per_block
    blk = np.repeat(np.arange(hb * wb), per_block)
    frac = rng.uniform(1e-6, 1 - 1e-6, (n, 2))
    means = np.stack([blk % wb, blk // wb], 1) * s - 0.5 + s * frac
    return _splats(means, rng.uniform(0.35, 4.0, n), rng.uniform(0.35, 4.0, n), rng.uniform(0, math.pi, n))


@pytest.mark.parametrize("seed", range(6))
def test_trackable_blocks_keep_every_block_with_a_valid_track(seed):
    """Conservative: on flows with holes, shear and motion out of the other view, no block holding a
    splat that tracks is dropped, while the border ring and a NaN hole are (targets beyond the other
    view: test_trackable_blocks_edge_cases)."""
    rng = np.random.default_rng(seed)
    h, w, s = 96, 128, 8
    A = np.eye(2) + rng.normal(0, 0.05, (2, 2))
    t = rng.normal(0, 1, 2) * np.array([40.0, 25.0])  # up to a third of the view out of the other one
    fwd, bwd = _affine_flow(A, t, h, w), _affine_flow(np.linalg.inv(A), -np.linalg.inv(A) @ t, h, w)
    fwd = fwd + torch.tensor(rng.normal(0, 0.3, (h, w, 2)), dtype=torch.float32)  # not exactly affine
    hole = (slice(24, 48), slice(40, 72))
    fwd[hole] = float("nan")
    sp = _splats_in_blocks(h // s, w // s, s, 12, rng)
    keep = trackable_blocks(fwd, s)
    for margin in (BORDER_MARGIN_PX, 0.0):
        res = track_splats(sp, fwd, bwd, fb_threshold_px=1e3, border_margin_px=margin)  # every other check at its loosest
        tracked = res.valid.view(h // s, w // s, 12).any(-1)
        assert not (tracked & ~trackable_blocks(fwd, s, margin)).any()
    assert tracked.any() and not keep[0].any() and not keep[:, 0].any() and not keep[-1].any() and not keep[:, -1].any()
    assert not keep[3:6, 5:9].any()  # inside the NaN hole (blocks 3..5 x 5..8 lie within rows 24..47, cols 40..71)


def test_trackable_blocks_edge_cases():
    s = 8
    flow = torch.zeros(48, 64, 2)
    keep = trackable_blocks(flow, s)  # identity flow: all but the 8-px border ring of blocks
    assert keep.shape == (6, 8) and keep[1:-1, 1:-1].all() and not keep[0].any() and not keep[:, -1].any()
    assert trackable_blocks(flow, s, 0.0).all()  # no margin: every block
    flow[..., 0] = 1e3  # everything lands right of the other view
    assert not trackable_blocks(flow, s).any()
    with pytest.raises(ValueError, match="whole number"):
        trackable_blocks(torch.zeros(50, 64, 2), s)
    with pytest.raises(ValueError):
        trackable_blocks(torch.zeros(48, 64), s)


# ---------------------------------------------------------------- DIS on rendered homography pairs

_FINE = 4  # supersampling: images are rendered at 4x and area-averaged, so the truth is exact


def _fine_texture(h: int, w: int, seed: int) -> np.ndarray:
    """Seeded multi-octave value noise on the fine grid, float32 RGB [h, w, 3] in [0, 1]."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.float32)
    for o, cell in enumerate([64, 32, 16, 8, 4]):  # coarse-pixel cell sizes
        c = cell * _FINE
        n = rng.random((h // c + 3, w // c + 3, 3)).astype(np.float32)
        img += cv2.resize(n, ((w // c + 3) * c, (h // c + 3) * c), interpolation=cv2.INTER_CUBIC)[c : c + h, c : c + w] * 0.7**o
    img -= img.min()
    return img / img.max()


def _homography(deg: float, scale: float, shift, persp) -> np.ndarray:
    """Rotation/scale about the image centre, a shift and mild perspective: image0 px -> image1 px."""
    c = np.array([W / 2, H / 2])
    a = math.radians(deg)
    R = scale * np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    Hs = np.eye(3)
    Hs[:2, :2], Hs[:2, 2] = R, c - R @ c + np.asarray(shift)
    P, T, Ti = np.eye(3), np.eye(3), np.eye(3)
    P[2, :2], T[:2, 2], Ti[:2, 2] = persp, -c, c
    return Hs @ Ti @ P @ T


def _render_pair(seed: int, Hm: np.ndarray, margin: int = 48):
    """image0 and image1 = image0 seen through Hm, both uint8 [H, W, 3], with content beyond image0's edges."""
    fine = _fine_texture(_FINE * (H + 2 * margin), _FINE * (W + 2 * margin), seed)
    half = (_FINE - 1) / 2  # pixel centres: coarse x -> fine F x + (F-1)/2
    S0 = np.array([[_FINE, 0, _FINE * margin + half], [0, _FINE, _FINE * margin + half], [0, 0, 1.0]])
    S1 = np.array([[_FINE, 0, half], [0, _FINE, half], [0, 0, 1.0]])
    fine1_to_fine = S0 @ np.linalg.inv(Hm) @ np.linalg.inv(S1)
    f1 = cv2.warpPerspective(fine, fine1_to_fine, (_FINE * W, _FINE * H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    f0 = fine[_FINE * margin : _FINE * (margin + H), _FINE * margin : _FINE * (margin + W)]
    down = lambda im: (255 * cv2.resize(im, (W, H), interpolation=cv2.INTER_AREA) + 0.5).astype(np.uint8)  # noqa: E731
    return down(f0), down(f1)


def deep_by(x0: np.ndarray, x1: np.ndarray, margin: float) -> np.ndarray:
    """[N] bool: centres at least ``margin`` px inside image 0 (x0) and image 1 (x1)."""
    hi = np.array([W - 1 - margin, H - 1 - margin])
    return np.all((x0 >= margin) & (x0 <= hi), 1) & np.all((x1 >= margin) & (x1 <= hi), 1)


def _truth(Hm: np.ndarray, means: np.ndarray):
    """Mapped centres [N, 2] and the homography's Jacobian at each centre [N, 2, 2]."""
    ph = np.c_[means, np.ones(len(means))] @ Hm.T
    x1 = ph[:, :2] / ph[:, 2:]
    J = (Hm[None, :2, :2] - x1[:, :, None] * Hm[None, 2:3, :2]) / ph[:, 2, None, None]
    return x1, J


@pytest.mark.parametrize(
    "seed,deg,scale,shift,persp",
    [(0, 8.0, 1.07, (14, -11), (2e-4, -1.5e-4)), (3, -6.0, 0.95, (-12, -15), (1e-4, -1e-4))],
)
def test_homography_pair_affines_and_centres(seed, deg, scale, shift, persp):
    Hm = _homography(deg, scale, shift, persp)
    img0, img1 = _render_pair(seed, Hm)
    sp = _grid_splats()
    fwd, bwd = flow_forward_backward(build_flow(FlowConfig()), to_rgb_float(img0), to_rgb_float(img1))
    res = track_splats(sp, fwd, bwd)
    x1, J = _truth(Hm, sp.means.numpy().astype(np.float64))
    v = res.valid.numpy()
    assert v[deep_by(sp.means.numpy(), x1, 12)].mean() > 0.97  # nearly all splats well inside both images are kept
    A = res.affines.numpy()[v].astype(np.float64)
    rel_a = np.linalg.norm(A - J[v], axis=(1, 2)) / np.linalg.norm(J[v], axis=(1, 2))
    err_t = np.linalg.norm(res.splats.means.numpy()[v] - x1[v], axis=1)
    good = (rel_a < 0.02) & (err_t < 0.3)
    # Issue #3: >= 90 % of kept splats within 2 % / 0.3 px. DIS is biased within about a patch of an
    # image border; the tracker's border margin drops those tracks (measured 0.92/0.95 for these two
    # pairs; 0.85/0.88 without the margin), and well inside both images 0.95/0.97.
    assert good.mean() >= 0.90, f"only {good.mean():.3f} of {v.sum()} kept splats within 2 % / 0.3 px"
    inner = deep_by(sp.means.numpy(), x1, 16)[v]
    assert good[inner].mean() >= 0.93, f"only {good[inner].mean():.3f} of {inner.sum()} inner kept splats within 2 % / 0.3 px"
    assert ((rel_a < 0.05) & (err_t < 1.0)).mean() >= 0.9  # few gross errors anywhere
    # Tracked covariance is the affine image of the reference one.
    Sv = sp.covs.numpy()[v]
    np.testing.assert_allclose(res.splats.covs.numpy()[v], A @ Sv @ A.transpose(0, 2, 1), rtol=1e-4, atol=1e-4)


def test_occluded_region_is_rejected():
    Hm = _homography(5.0, 1.04, (10, 8), (1e-4, 5e-5))
    img0, img1 = _render_pair(5, Hm)
    x0, y0, w, h = 200, 130, 160, 120
    occluder = (255 * _fine_texture(_FINE * h, _FINE * w, 99)[:: _FINE, :: _FINE]).astype(np.uint8)
    img1 = img1.copy()
    img1[y0 : y0 + h, x0 : x0 + w] = occluder  # different texture pasted over part of image 1
    sp = _grid_splats()
    fwd, bwd = flow_forward_backward(build_flow(FlowConfig()), to_rgb_float(img0), to_rgb_float(img1))
    res = track_splats(sp, fwd, bwd)
    x1, _ = _truth(Hm, sp.means.numpy().astype(np.float64))
    m = 4  # splats whose true position is inside the occluder (by more than a splat std)
    inside = (x1[:, 0] >= x0 + m) & (x1[:, 0] <= x0 + w - 1 - m) & (x1[:, 1] >= y0 + m) & (x1[:, 1] <= y0 + h - 1 - m)
    assert inside.sum() > 150
    assert (~res.valid.numpy()[inside]).mean() >= 0.9
    # Away from the occluder the same image pair still tracks.
    far = (x1[:, 0] < x0 - 24) | (x1[:, 0] > x0 + w + 24) | (x1[:, 1] < y0 - 24) | (x1[:, 1] > y0 + h + 24)
    far &= np.all((x1 > 12) & (x1 < np.array([W - 13, H - 13])), 1)
    assert res.valid.numpy()[far].mean() > 0.95


# ---------------------------------------------------------------- real pair against depth-derived flow

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


def _depth_flow(K: np.ndarray, T_i: np.ndarray, T_j: np.ndarray, D_i: np.ndarray, D_j: np.ndarray) -> torch.Tensor:
    """True flow i -> j from depth and poses, NaN where depth is missing or the point is hidden in j."""
    h, w = D_i.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    X = np.stack([(u - K[0, 2]) / K[0, 0] * D_i, (v - K[1, 2]) / K[1, 1] * D_i, D_i], -1)
    T = np.linalg.inv(T_j) @ T_i
    Xj = X @ T[:3, :3].T + T[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uj, vj = K[0, 0] * Xj[..., 0] / Xj[..., 2] + K[0, 2], K[1, 1] * Xj[..., 1] / Xj[..., 2] + K[1, 2]
    seen = cv2.remap(D_j.astype(np.float32), uj.astype(np.float32), vj.astype(np.float32), cv2.INTER_NEAREST, borderValue=0)
    ok = (D_i > 0) & (seen > 0) & (np.abs(seen - Xj[..., 2]) < 0.05 * Xj[..., 2])
    flow = np.stack([uj - u, vj - v], -1)
    flow[~ok] = np.nan
    return torch.tensor(flow, dtype=torch.float32)


@pytest.mark.skipif(not (DATA / "7scenes-0000-0499").is_dir(), reason="needs ../shared/data (development data)")
def test_real_pair_affines_match_depth_derived_flow():
    root = DATA / "7scenes-0000-0499"
    K = np.loadtxt(root / "intrinsics.txt")
    poses = np.loadtxt(root / "poses.txt").reshape(-1, 4, 4)
    i, j = 0, 10
    rgb = [cv2.cvtColor(cv2.imread(str(root / "color" / f"{k:06d}.jpg")), cv2.COLOR_BGR2RGB) for k in (i, j)]
    depth = [cv2.imread(str(root / "depth" / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED).astype(np.float64) / 1000.0 for k in (i, j)]
    depth = [np.where(d > 60.0, 0.0, d) for d in depth]  # 65535 = invalid
    gt_fwd, gt_bwd = _depth_flow(K, poses[i], poses[j], *depth), _depth_flow(K, poses[j], poses[i], depth[1], depth[0])
    h, w = depth[0].shape
    us, vs = np.meshgrid(np.arange(4, w, 8), np.arange(4, h, 8))
    rng = np.random.default_rng(1)
    n = us.size
    sp = _splats(np.stack([us.ravel(), vs.ravel()], 1).astype(np.float64), rng.uniform(2, 4, n), rng.uniform(2, 4, n), rng.uniform(0, math.pi, n))
    truth = track_splats(sp, gt_fwd, gt_bwd, fb_threshold_px=1.0)
    fwd, bwd = flow_forward_backward(build_flow(FlowConfig()), to_rgb_float(rgb[0]), to_rgb_float(rgb[1]))
    res = track_splats(sp, fwd, bwd)
    both = res.valid & truth.valid
    assert res.valid.float().mean() > 0.8 and both.sum() > 2000
    rel = (res.affines - truth.affines).flatten(1).norm(dim=-1) / truth.affines.flatten(1).norm(dim=-1)
    # Measured 0.009 median, 95 % within 5 % (stock DIS smoothness: 0.013 / 84 %).
    assert rel[both].median() < 0.015 and (rel[both] < 0.05).float().mean() > 0.9


def test_curved_flow_matches_explicit_sigma_point_least_squares():
    """On a non-affine flow the closed-form tracker equals the textbook A = Y Xᵀ (X Xᵀ)⁻¹ over the five sigma points."""
    h, w = 60, 80
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    flow_np = np.stack([2.0 + 0.002 * (u - 40) ** 2 + 0.01 * v, -1.0 + 0.03 * u - 0.001 * (v - 30) ** 2], -1)
    fwd = torch.tensor(flow_np, dtype=torch.float32)
    bwd = -fwd  # only the forward-backward error uses it: keep it within threshold of a 3 px
    sp = _splats(np.array([[20.0, 20.0], [41.3, 30.7], [55.0, 38.0]]), np.array([2.0, 3.0, 1.5]), np.array([1.0, 2.0, 1.5]), np.array([0.4, 2.2, 0.0]))
    res = track_splats(sp, fwd, bwd, fb_threshold_px=100.0)
    assert res.valid.all()
    mu, S = sp.means.double(), sp.covs.double()
    evals, evecs = torch.linalg.eigh(S)
    L = evecs * evals.sqrt()[:, None, :]  # columns: principal axes x std
    X = torch.cat([torch.zeros(3, 1, 2, dtype=torch.float64), math.sqrt(2) * L.transpose(1, 2), -math.sqrt(2) * L.transpose(1, 2)], 1)  # [N, 5, 2]
    P = mu[:, None] + X
    Wp = P + sample_flow(fwd.double(), P)
    Y = Wp - Wp[:, :1]
    A = (Y.transpose(1, 2) @ X) @ torch.linalg.inv(X.transpose(1, 2) @ X)
    torch.testing.assert_close(res.affines.double(), A, atol=2e-5, rtol=1e-5)
    torch.testing.assert_close(res.splats.means.double(), Wp[:, 0], atol=1e-4, rtol=0)
    torch.testing.assert_close(res.splats.covs.double(), A @ S @ A.transpose(1, 2), atol=1e-4, rtol=1e-5)


def test_track_result_select_by_mask_or_indices():
    from g2sr_core.track import TrackResult

    n = 6
    splats = Splats2D(torch.arange(2 * n, dtype=torch.float32).view(n, 2), torch.eye(2).expand(n, 2, 2) * 4.0,
                      torch.rand(n, 3), torch.rand(n))
    tracks = TrackResult(splats, torch.arange(4 * n, dtype=torch.float32).view(n, 2, 2), torch.tensor([1, 0, 1, 1, 0, 0], dtype=torch.bool))
    mask = torch.tensor([0, 1, 1, 0, 0, 1], dtype=torch.bool)
    by_mask, by_index = tracks.select(mask), tracks.select(torch.tensor([1, 2, 5]))
    for got in (by_mask, by_index):
        assert torch.equal(got.splats.means, splats.means[[1, 2, 5]]) and torch.equal(got.affines, tracks.affines[[1, 2, 5]])
        assert got.valid.tolist() == [False, True, False]
    with pytest.raises(ValueError, match=r"\[N\]"):
        tracks.select(torch.ones(n, 1, dtype=torch.bool))
