"""Surfel rasterizer: plane tiling, occlusion, colour, empty and culled inputs, chunking, EWA footprint."""
from __future__ import annotations

import math

import pytest
import torch

from g2sr_core.geometry import project_surfels, rotmat_to_quat
from g2sr_core.render import RenderConfig, RenderOutput, render_surfels
from g2sr_core.types import Camera, Surfels

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
W, H = 320, 240


def _camera(device: str = "cpu") -> Camera:
    K = torch.tensor([[280.0, 0.0, 160.0], [0.0, 280.0, 120.0], [0.0, 0.0, 1.0]])  # axis through a pixel centre
    return Camera(K, torch.eye(4), W, H).to(device)


def _rot(ax: float, ay: float) -> torch.Tensor:  # [3, 3] rotation about x then y
    cx, sx, cy, sy = math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay)
    Rx = torch.tensor([[1.0, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = torch.tensor([[cy, 0, sy], [0, 1.0, 0], [-sy, 0, cy]])
    return Ry @ Rx


def _disc(centre, R: torch.Tensor, scale: float, rgb, opacity: float) -> Surfels:
    q = rotmat_to_quat(R)[None]
    return Surfels(
        torch.tensor([centre], dtype=torch.float32),
        q.float(),
        torch.full((1, 2), scale),
        torch.tensor([rgb], dtype=torch.float32),
        torch.tensor([opacity]),
    )


def _plane_grid(device: str):
    """Surfels tiling a slanted square (spacing = 1 std-dev) -> surfels, plane point, normal, in-plane axes, half-size."""
    R = _rot(math.radians(35.0), math.radians(-25.0))
    p0 = torch.tensor([0.05, -0.03, 2.2])
    t1, t2, n = R[:, 0], R[:, 1], R[:, 2]
    sigma, half = 0.015, 0.45
    g = torch.arange(-half, half + 1e-6, sigma)
    a, b = torch.meshgrid(g, g, indexing="ij")
    means = p0 + a.reshape(-1, 1) * t1 + b.reshape(-1, 1) * t2
    N = means.shape[0]
    surfels = Surfels(
        means,
        rotmat_to_quat(R)[None].expand(N, 4).contiguous(),
        torch.full((N, 2), sigma),
        torch.rand(N, 3, generator=torch.Generator().manual_seed(0)),
        torch.full((N,), 0.9),
    ).to(device)
    return surfels, p0, n, t1, t2, half


def _pixel_rays(cam: Camera) -> torch.Tensor:  # [H, W, 3] camera-frame rays with z = 1
    K = cam.K.cpu()
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    return torch.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(u)], -1)


@pytest.mark.parametrize("device", DEVICES)
def test_slanted_plane_depth_and_coverage(device):
    cam = _camera(device)
    surfels, p0, n, t1, t2, half = _plane_grid(device)
    out = render_surfels(cam, surfels)
    assert isinstance(out, RenderOutput)
    assert out.depth.shape == (H, W) and out.color.shape == (H, W, 3) and out.opacity.shape == (H, W)
    rays = _pixel_rays(cam)
    z = (n @ p0) / (rays @ n)  # [H, W] analytic depth of the infinite plane
    hit = rays * z[..., None] - p0
    inside = ((hit @ t1).abs() <= half) & ((hit @ t2).abs() <= half)  # the square's image region
    depth, opacity = out.depth.cpu(), out.opacity.cpu()
    assert inside.sum() > 5000
    covered = opacity >= 0.5
    assert covered[inside].float().mean() >= 0.95
    assert torch.equal(covered, torch.isfinite(depth))
    rel = ((depth - z).abs() / z)[covered]
    assert rel.max() <= 0.005, f"max relative depth error {rel.max():.4f}"
    assert not covered[~inside].float().mean() > 0.02  # nothing rendered far off the square


@pytest.mark.parametrize("device", DEVICES)
def test_nearer_surfel_occludes_farther(device):
    cam = _camera(device)
    near = _disc([0.0, 0.0, 1.0], torch.eye(3), 0.05, [1.0, 0.0, 0.0], 0.99)
    far = _disc([0.0, 0.0, 2.0], torch.eye(3), 0.3, [0.0, 0.0, 1.0], 0.99)
    for parts in ([near, far], [far, near]):  # input order must not matter
        out = render_surfels(cam, Surfels.cat(parts).to(device))
        c = out.color[120, 160].cpu()
        assert c[0] > 0.98 and c[2] < 0.02
        # Front-to-back blend normalised by opacity (both alphas 0.99 on the axis):
        # (0.99 * 1 + 0.01 * 0.99 * 2) / (1 - 0.01²).
        assert float(out.depth[120, 160]) == pytest.approx((0.99 + 0.0198) / 0.9999, abs=1e-4)
        # 80 px right of centre lies outside the near disc's 3-sigma reach (42 px) but on the far one.
        assert out.color[120, 240, 2] > 0.99


@pytest.mark.parametrize("device", DEVICES)
def test_single_surfel_colour_opacity_depth(device):
    cam = _camera(device)
    rgb = [0.2, 0.6, 0.9]
    s = _disc([0.0, 0.0, 1.5], _rot(0.6, 0.5), 0.1, rgb, 0.8).to(device)
    out = render_surfels(cam, s, RenderConfig(min_opacity=0.05))
    uv = project_surfels(cam, s.means, s.quats, s.scales)[0][0].round().long().cpu()
    u, v = int(uv[0]), int(uv[1])
    assert torch.allclose(out.color[v, u].cpu(), torch.tensor(rgb), atol=1e-5)
    assert float(out.opacity[v, u]) == pytest.approx(0.8, abs=0.01)
    # Off the centre, depth follows the tilted plane, not the centre depth.
    R = _rot(0.6, 0.5)
    nrm, p = R[:, 2], torch.tensor([0.0, 0.0, 1.5])
    ray = torch.tensor([(u + 20 - 160.0) / 280.0, (v + 20 - 120.0) / 280.0, 1.0])
    z_plane = float((nrm @ p) / (nrm @ ray))
    assert abs(z_plane - 1.5) > 0.02
    assert float(out.depth[v + 20, u + 20]) == pytest.approx(z_plane, rel=1e-4)


def test_footprint_matches_ewa_projection():
    cam = _camera()
    s = _disc([0.1, -0.05, 2.0], _rot(0.6, -0.4), 0.05, [0.5, 0.5, 0.5], 0.5)
    out = render_surfels(cam, s, RenderConfig(blur_px2=0.0, min_alpha=1e-6))
    mu2, S2, _, _ = project_surfels(cam, s.means, s.quats, s.scales)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    d = torch.stack([u - mu2[0, 0], v - mu2[0, 1]], -1)  # [H, W, 2]
    q = torch.einsum("hwi,ij,hwj->hw", d, torch.linalg.inv(S2[0]), d)
    expected = torch.where(q <= 9.0, 0.5 * torch.exp(-0.5 * q), torch.zeros_like(q))
    assert torch.allclose(out.opacity, expected, atol=1e-4)


@pytest.mark.parametrize("device", DEVICES)
def test_empty_input(device):
    out = render_surfels(_camera(device), Surfels.empty(device=device))
    assert out.depth.shape == (H, W) and torch.isnan(out.depth).all()
    assert (out.opacity == 0).all() and (out.color == 0).all()
    assert out.depth.device.type == device


def test_bad_cameras_and_half_precision_surfels_are_refused():
    cam, disc = _camera(), _disc([0.0, 0.0, 2.0], torch.eye(3), 0.2, [0.0, 1.0, 0.0], 0.9)
    with pytest.raises(ValueError, match="render_surfels: T_world_cam is not a rigid transform"):
        render_surfels(Camera(cam.K, cam.T_world_cam * 2, W, H), disc)
    with pytest.raises(ValueError, match="render_surfels: width and height must be positive integers"):
        render_surfels(Camera(cam.K, cam.T_world_cam, float(W), H), disc)
    with pytest.raises(ValueError, match="float32 or float64, got torch.float16"):
        render_surfels(cam, disc.to(dtype=torch.float16))


def test_surfels_behind_camera_and_invalid_are_ignored():
    cam = _camera()
    behind = _disc([0.0, 0.0, -1.0], torch.eye(3), 0.3, [1.0, 0.0, 0.0], 0.9)
    out = render_surfels(cam, behind)
    assert torch.isnan(out.depth).all() and (out.opacity == 0).all()
    visible = _disc([0.0, 0.0, 2.0], torch.eye(3), 0.2, [0.0, 1.0, 0.0], 0.9)
    ref = render_surfels(cam, visible)
    mixed = Surfels.cat([behind, visible])
    assert torch.equal(render_surfels(cam, mixed).opacity, ref.opacity)
    near_big = _disc([0.0, 0.0, 0.5], torch.eye(3), 0.3, [1.0, 0.0, 0.0], 0.9)
    masked = Surfels.cat([near_big, visible])
    masked.valid = torch.tensor([False, True])
    res = render_surfels(cam, masked)
    assert torch.equal(res.opacity, ref.opacity) and torch.equal(res.color, ref.color)


def test_chunking_does_not_change_the_result():
    cam = _camera()
    surfels, *_ = _plane_grid("cpu")
    ref = render_surfels(cam, surfels)
    # Slot chunks of 40 surfels per tile (tiles here list ~100) and surfel groups of ~500 (surfel, tile) pairs.
    small = render_surfels(cam, surfels, RenderConfig(chunk_pairs=64 * 40, tile=8, group_pairs=500))
    assert torch.allclose(small.opacity, ref.opacity, atol=1e-5)
    assert torch.allclose(small.color, ref.color, atol=1e-5)
    both = torch.isfinite(ref.depth)
    assert torch.equal(both, torch.isfinite(small.depth))
    assert torch.allclose(small.depth[both], ref.depth[both], rtol=1e-5)
    other_tile = render_surfels(cam, surfels, RenderConfig(tile=5))
    assert torch.allclose(other_tile.opacity, ref.opacity, atol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_kernels_match_eager(kernel_store, dtype, monkeypatch):
    """The renderer's footprints, blend and output run compiled in the product (the suite runs them eagerly elsewhere)."""
    import g2sr_core.compiled as CK

    # A view's storage offset is part of a compiled program's guards (0 is specialised): the kernels get
    # fresh tensors, or real windows would compile programs the warm-up did not
    offsets = set()
    run = CK.Kernels.run

    def recording_run(self, fn, n, *args):
        offsets.update(a.storage_offset() for a in args if isinstance(a, torch.Tensor))
        return run(self, fn, n, *args)

    monkeypatch.setattr(CK.Kernels, "run", recording_run)

    cam = _camera().to(dtype=dtype)
    grid, *_ = _plane_grid("cpu")
    # and surfels the footprint kernel must cull: behind the camera, off the image, NaN, transparent
    culled = Surfels.cat([_disc([0.0, 0.0, -1.0], torch.eye(3), 0.3, [1.0, 0.0, 0.0], 0.9),
                          _disc([9.0, 0.0, 1.0], torch.eye(3), 0.1, [1.0, 0.0, 0.0], 0.9),
                          _disc([float("nan"), 0.0, 2.0], torch.eye(3), 0.1, [1.0, 0.0, 0.0], 0.9),
                          _disc([0.0, 0.0, 1.0], torch.eye(3), 0.1, [1.0, 0.0, 0.0], 0.0)])
    surfels, grid = Surfels.cat([culled, grid]).to(dtype=dtype), grid.to(dtype=dtype)
    tol = 1e-5 if dtype == torch.float32 else 1e-10
    programs = {}
    # small chunks: many batches of different tile and slot counts (slices of the accumulators); tiles of
    # 7 px do not divide the 320x240 image
    for cfg in (RenderConfig(), RenderConfig(chunk_pairs=64 * 40, group_pairs=500), RenderConfig(tile=7)):
        eager = render_surfels(cam, surfels, RenderConfig(tile=cfg.tile, compile_kernels=False))
        compiled = render_surfels(cam, surfels, cfg)
        assert CK.Kernels.failed() == {}, CK.Kernels.failed()
        for name in ("_footprints", "_blend", "_finish"):
            kernel = CK.Kernels._compiled[f"g2sr_core.render.{name}"]
            programs.setdefault(name, len(kernel.programs))
            assert len(kernel.programs) == programs[name], f"{name} compiled again for {cfg}"
        assert compiled.depth.dtype == dtype
        torch.testing.assert_close(compiled.opacity, eager.opacity, atol=tol, rtol=0)
        torch.testing.assert_close(compiled.color, eager.color, atol=tol, rtol=0)
        assert torch.equal(torch.isfinite(compiled.depth), torch.isfinite(eager.depth))
        both = torch.isfinite(eager.depth)
        torch.testing.assert_close(compiled.depth[both], eager.depth[both], rtol=tol, atol=0)
    torch.testing.assert_close(eager.opacity, render_surfels(cam, grid, RenderConfig(tile=7, compile_kernels=False)).opacity)
    assert offsets == {0}


def test_float64_input_keeps_dtype():
    s = _disc([0.0, 0.0, 2.0], torch.eye(3), 0.2, [0.3, 0.3, 0.3], 0.9).to(dtype=torch.float64)
    out = render_surfels(_camera(), s)
    assert out.depth.dtype == torch.float64 and out.color.dtype == torch.float64


def test_rejects_bad_config():
    disc = _disc([0.0, 0.0, 2.0], torch.eye(3), 0.2, [0.0, 1.0, 0.0], 0.9)
    # NaN passed the "<= 0" checks and rendered a blank image; a float tile failed in torch.bincount
    for bad, match in ((dict(sigma_cutoff=0.0), "sigma_cutoff"), (dict(sigma_cutoff=math.nan), "sigma_cutoff"),
                       (dict(min_opacity=math.nan), "min_opacity"), (dict(min_opacity=1.5), "min_opacity"),
                       (dict(near=math.nan), "near"), (dict(tile=8.0), "integer tile"), (dict(group_pairs=0), "integer tile"),
                       (dict(max_alpha=1.0), "max_alpha")):
        with pytest.raises(ValueError, match=match):
            render_surfels(_camera(), disc, RenderConfig(**bad))
    with pytest.raises(ValueError):
        render_surfels(Camera(torch.eye(3), torch.eye(4), 0, 10), Surfels.empty())
    import numpy as np

    assert torch.isfinite(render_surfels(_camera(), disc, RenderConfig(tile=np.int64(8))).depth).any()


def test_surfels_of_the_wrong_shape_are_refused_by_name():
    """3DGS-style [N, 3] scales or [N, 1] opacities failed deep in torch; a short valid mask silently
    rendered only the surfels it covered."""
    base = Surfels.cat([_disc([x, 0.0, 2.0], torch.eye(3), 0.1, [0.5, 0.5, 0.5], 0.9) for x in (-0.3, 0.0, 0.3)])
    for field, value, match in (("scales", torch.full((3, 3), 0.1), r"scales must be \[N, 2\] with N = 3"),
                                ("opacities", torch.full((3, 1), 0.9), r"opacities must be \[N\]"),
                                ("valid", torch.ones(2, dtype=torch.bool), r"valid must be \[N\] with N = 3 \(means\), got \(2,\)"),
                                ("means", torch.zeros(3, 2), r"means must be \[N, 3\]")):
        bad = Surfels(**{**vars(base), field: value})
        with pytest.raises(ValueError, match="render_surfels: " + match):
            render_surfels(_camera(), bad)


def test_surfels_from_synthetic_ground_truth_render_a_new_view():
    """Surfels on the synthetic room's true surfaces, rendered at a non-context view, match its depth."""
    import numpy as np

    from g2sr_core.synthetic import SyntheticScene, camera_trajectory, default_intrinsics

    scene = SyntheticScene(seed=0)
    w, h, step = 160, 120, 2
    K = default_intrinsics(w, h)
    poses = camera_trajectory(8, seed=0)
    ref, target = poses[0], poses[7]
    _, depth_ref = scene.render(K, ref, w, h)
    _, depth_t = scene.render(K, target, w, h)
    v, u = np.mgrid[0:h:step, 0:w:step].reshape(2, -1).astype(np.float64)
    rays = (ref[:3, :3] @ (np.linalg.inv(K) @ np.stack([u, v, np.ones_like(u)]))).T  # [N, 3], camera z = 1
    t, face = scene.raycast(ref[:3, 3], rays)
    assert np.allclose(t, depth_ref[v.astype(int), u.astype(int)], rtol=1e-5)
    X = ref[:3, 3] + t[:, None] * rays
    n = np.stack([np.cross(scene.quads[f].e1, scene.quads[f].e2) for f in face])  # [N, 3]
    helper = np.where(np.abs(n[:, 2:]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    tu = np.cross(helper, n)
    tu /= np.linalg.norm(tu, axis=1, keepdims=True)
    R = np.stack([tu, np.cross(n, tu), n], -1)  # [N, 3, 3] columns t_u, t_v, n
    cos = np.abs((n * rays).sum(1)) / np.linalg.norm(rays, axis=1)
    sigma = step * t / K[0, 0] / np.maximum(cos, 0.3)  # ~one grid step per std-dev on the surface
    N = len(t)
    surfels = Surfels(
        torch.tensor(X, dtype=torch.float32),
        rotmat_to_quat(torch.tensor(R, dtype=torch.float32)),
        torch.tensor(sigma, dtype=torch.float32)[:, None].expand(N, 2).contiguous(),
        torch.full((N, 3), 0.5),
        torch.full((N,), 0.9),
    )
    cam = Camera(torch.tensor(K, dtype=torch.float32), torch.tensor(target, dtype=torch.float32), w, h)
    out = render_surfels(cam, surfels)
    pred, gt = out.depth.numpy(), depth_t
    valid = (gt > 0.5) & (out.opacity.numpy() >= 0.5)
    coverage = valid.sum() / (gt > 0.5).sum()
    abs_rel = np.mean(np.abs(gt - pred)[valid] / gt[valid])  # the evaluation protocol's metrics
    delta1 = np.mean(np.maximum(gt / pred, pred / gt)[valid] < 1.25)
    rel = np.abs(gt - pred)[valid] / gt[valid]
    # Exact on surfaces; the error sits in the ~3-sigma spill across occlusion edges and creases.
    assert np.median(rel) < 1e-4 and np.percentile(rel, 75) < 2e-3
    assert coverage > 0.85 and abs_rel < 0.015 and delta1 > 0.98, (coverage, abs_rel, delta1)
