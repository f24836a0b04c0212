"""Batched surfel triangulation (g2sr_core/triangulate.py, DESIGN.md "Backend")."""
from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from g2sr_core.geometry import look_at, project_surfels, quat_to_rotmat, rotmat_to_quat
from g2sr_core.triangulate import TriangulationConfig, triangulate_surfels
from g2sr_core.types import Camera

F64 = torch.float64


def _unit(g: torch.Generator, n: int) -> torch.Tensor:
    v = torch.randn(n, 3, generator=g, dtype=F64)
    return v / v.norm(dim=-1, keepdim=True)


def _intrinsics(f: float = 525.0, W: int = 640, H: int = 480) -> torch.Tensor:
    return torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]], dtype=F64)


def _observe(cams, means, R, scales, g):
    """Exact EWA observations: centres, covariances and the in-plane affine maps A_k = M_k[:, :2] M_0[:, :2]⁻¹."""
    quats = rotmat_to_quat(R)
    mus, covs, Ms = [], [], []
    for cam in cams:
        mu2, S2, _, M = project_surfels(cam, means, quats, scales)
        mus.append(mu2)
        covs.append(S2)
        Ms.append(M[:, :, :2])
    M0i = torch.linalg.inv(Ms[0])
    n, K = means.shape[0], len(cams)
    return dict(
        cams=cams,
        means=means,
        R=R,
        scales=scales,
        means2d=torch.stack(mus),
        covs2d=torch.stack(covs),
        affines=torch.stack([M @ M0i for M in Ms]),
        valid=torch.ones(K, n, dtype=torch.bool),
        colors=torch.rand(n, 3, generator=g, dtype=F64),
        opacities=torch.rand(n, generator=g, dtype=F64),
    )


def _plane_frames(g, normal: torch.Tensor, n: int) -> torch.Tensor:
    """Rotations [n, 3, 3] = [t_u t_v normal] with random in-plane angles."""
    a = torch.tensor([1.0, 0, 0], dtype=F64) if abs(normal[0]) < 0.9 else torch.tensor([0, 1.0, 0], dtype=F64)
    t1 = torch.linalg.cross(normal, a)
    t1 = t1 / t1.norm()
    t2 = torch.linalg.cross(normal, t1)
    th = torch.rand(n, generator=g, dtype=F64) * 2 * math.pi
    tu = torch.cos(th)[:, None] * t1 + torch.sin(th)[:, None] * t2
    return torch.stack([tu, torch.linalg.cross(normal.expand(n, 3), tu), normal.expand(n, 3)], -1)


def make_scene(n, K, seed, baseline=(0.05, 0.3), max_obliquity_deg=55.0, depth=3.0, planes=4, lateral=False):
    """Random surfels on random planes ~depth in front of camera 0; K-1 more cameras at baselines
    of baseline[0..1] x depth (in random directions, or sideways if lateral), all looking at the
    scene; views up to ~60° off the plane normals."""
    g = torch.Generator().manual_seed(seed)
    K_int = _intrinsics()
    eye0 = torch.randn(3, generator=g, dtype=F64)
    target = eye0 + _unit(g, 1)[0] * depth
    cams = [Camera(K_int, look_at(eye0, target), 640, 480)]
    for _ in range(K - 1):
        b = baseline[0] + (baseline[1] - baseline[0]) * torch.rand((), generator=g, dtype=F64)
        d = _unit(g, 1)[0]
        if lateral:
            axis = (target - eye0) / depth
            d = d - (d @ axis) * axis
            d = d / d.norm()
        eye = eye0 + d * b * depth
        cams.append(Camera(K_int, look_at(eye, target + 0.1 * torch.randn(3, generator=g, dtype=F64)), 640, 480))
    Rwc0 = cams[0].T_world_cam[:3, :3]
    counts = [n // planes + (1 if i < n % planes else 0) for i in range(planes)]
    means, Rs = [], []
    for cnt in counts:
        d = torch.tensor([0, 0, 1.0], dtype=F64) + 0.25 * torch.randn(3, generator=g, dtype=F64) * torch.tensor([1, 1, 0.0], dtype=F64)
        centre = eye0 + Rwc0 @ (d / d.norm()) * depth * (0.8 + 0.4 * torch.rand((), generator=g, dtype=F64))
        to_cam = (eye0 - centre) / (eye0 - centre).norm()
        tilt = math.radians(max_obliquity_deg) * torch.rand((), generator=g, dtype=F64)
        perp = torch.linalg.cross(to_cam, _unit(g, 1)[0])
        normal = torch.cos(tilt) * to_cam + torch.sin(tilt) * perp / perp.norm()
        R = _plane_frames(g, normal, cnt)
        offs = (torch.rand(cnt, 2, generator=g, dtype=F64) - 0.5) * 0.8
        means.append(centre + offs[:, :1] * R[:, :, 0] + offs[:, 1:] * R[:, :, 1])
        Rs.append(R)
    scales = 0.005 + 0.025 * torch.rand(n, 2, generator=g, dtype=F64)
    return _observe(cams, torch.cat(means), torch.cat(Rs), scales, g)


def _run(sc, dtype=torch.float32, config=TriangulationConfig(), **override):
    args = {k: sc[k] for k in ("means2d", "covs2d", "affines", "colors", "opacities")}
    args = {k: v.to(dtype) for k, v in args.items()}
    args.update(override)
    return triangulate_surfels(sc["cams"], args["means2d"], args["covs2d"], args["affines"], override.get("valid", sc["valid"]), args["colors"], args["opacities"], config)


def _errors(out, sc):
    depth = (sc["means"] - sc["cams"][0].center).norm(dim=-1)
    e_mean = (out.means.double() - sc["means"]).norm(dim=-1) / depth
    n_hat = quat_to_rotmat(out.quats.double())[:, :, 2]
    e_normal = torch.rad2deg(torch.acos((n_hat * sc["R"][:, :, 2]).sum(-1).abs().clamp(max=1.0)))
    # axes are only defined up to order/sign, so compare the sorted scales
    e_scale = (out.scales.double().sort(-1).values / sc["scales"].sort(-1).values - 1).abs().amax(-1)
    return e_mean, e_normal, e_scale


def _assert_clean(out, N):
    for name in ("means", "quats", "scales", "colors", "opacities", "residual"):
        t = getattr(out, name)
        assert t.shape[0] == N and torch.isfinite(t).all(), name
    bad = ~out.valid
    assert (out.means[bad] == 0).all() and (out.scales[bad] == 0).all() and (out.residual[bad] == 0).all()
    assert (out.quats[bad] == torch.tensor([1.0, 0, 0, 0], dtype=out.quats.dtype)).all()


@pytest.mark.parametrize("K", [2, 3])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_exact_observations_are_recovered(K, dtype, precision):
    sc = make_scene(3000, K, seed=10 + K)
    out = _run(sc, dtype, TriangulationConfig(precision=precision))
    _assert_clean(out, 3000)
    assert out.means.dtype == dtype and out.valid.dtype == torch.bool
    e_mean, e_normal, e_scale = _errors(out, sc)
    good = out.valid & (e_mean < 1e-4) & (e_normal < 0.1) & (e_scale < 5e-3)
    assert good.double().mean() >= 0.99, (e_mean.max(), e_normal.max(), e_scale.max())
    # normals face the reference camera; colours/opacities pass through
    n_hat = quat_to_rotmat(out.quats.double())[:, :, 2]
    assert ((n_hat * (sc["cams"][0].center - out.means.double())).sum(-1)[out.valid] > 0).all()
    assert torch.allclose(out.colors[out.valid].double(), sc["colors"][out.valid], atol=1e-6)
    assert (out.residual[out.valid] < 1e-6).all()


def _hellinger_of(out, sc, views):
    """Independent squared-Hellinger objective of the output surfels, through geometry.project_surfels."""
    total = torch.zeros(len(out), dtype=F64)
    for k in views:
        mu, S, _, _ = project_surfels(sc["cams"][k], out.means.double(), out.quats.double(), out.scales.double())
        m, So = sc["obs_means"][k], sc["obs_covs"][k]
        Sm = 0.5 * (S + So)
        d = (mu - m)[..., None]
        quad = (d.transpose(-1, -2) @ torch.linalg.solve(Sm, d))[:, 0, 0]
        bc = (torch.linalg.det(S) * torch.linalg.det(So)).pow(0.25) / torch.linalg.det(Sm).sqrt() * torch.exp(-quad / 8)
        total += 1 - bc
    return total


def test_noisy_observations_give_accurate_depth():
    sc = make_scene(4000, 2, seed=21, baseline=(0.1, 0.1), lateral=True)
    g = torch.Generator().manual_seed(22)
    means2d = sc["means2d"] + 0.5 * torch.randn(sc["means2d"].shape, generator=g, dtype=F64)
    F = torch.eye(2, dtype=F64) + 0.015 * torch.randn(sc["covs2d"].shape, generator=g, dtype=F64)
    covs2d = F @ sc["covs2d"] @ F.transpose(-1, -2)  # ~3 % perturbation of each covariance
    Fa = torch.eye(2, dtype=F64) + 0.015 * torch.randn(sc["affines"].shape, generator=g, dtype=F64)
    affines = sc["affines"] @ Fa
    affines[0] = torch.eye(2, dtype=F64)
    out = _run(sc, torch.float32, means2d=means2d.float(), covs2d=covs2d.float(), affines=affines.float())
    _assert_clean(out, 4000)
    v = out.valid
    assert v.double().mean() > 0.98
    cam0 = sc["cams"][0]
    z_true = (sc["means"] @ cam0.R_cw.T + cam0.t_cw)[:, 2]
    z_hat = (out.means.double() @ cam0.R_cw.T + cam0.t_cw)[:, 2]
    rel = ((z_hat - z_true).abs() / z_true)[v]
    q = torch.quantile(rel, torch.tensor([0.5, 0.9, 0.99], dtype=F64))
    print(f"\nrelative depth error at 10 % baseline, 0.5 px / 3 % noise: p50 {q[0]:.4%} p90 {q[1]:.4%} p99 {q[2]:.4%} max {rel.max():.4%}")
    assert q[0] < 0.01
    _, e_normal, _ = _errors(out, sc)
    print(f"normal error (deg): p50 {e_normal[v].median():.2f} p90 {e_normal[v].quantile(0.9):.2f}")
    assert e_normal[v].median() < 10.0
    # .residual is the true Hellinger objective of the returned surfels
    sc["obs_means"], sc["obs_covs"] = means2d.float().double(), covs2d.float().double()
    ref = _hellinger_of(out, sc, (0, 1))
    assert torch.allclose(out.residual[v].double(), ref[v], rtol=1e-3, atol=1e-5)
    # the result is a minimum of the objective: moving the means makes nearly every splat worse
    step = torch.randn(4000, 3, generator=g, dtype=F64)
    moved = replace(out, means=out.means + (2e-3 * z_true[:, None] * step / step.norm(dim=-1, keepdim=True)).float())
    worse = _hellinger_of(moved, sc, (0, 1)) > ref
    assert worse[v].double().mean() > 0.95


def _rig():
    """Camera 0 at the origin looking +z; camera 1 moved 0.5 m right and 1 m forward, same orientation."""
    K = _intrinsics()
    T0 = torch.eye(4, dtype=F64)
    T1 = torch.eye(4, dtype=F64)
    T1[:3, 3] = torch.tensor([0.5, 0.0, 1.0], dtype=F64)
    return [Camera(K, T0, 640, 480), Camera(K, T1, 640, 480)]


def _rig_scene(n_good=200, seed=30):
    g = torch.Generator().manual_seed(seed)
    normal = torch.tensor([0.2, -0.1, -1.0], dtype=F64)
    normal = normal / normal.norm()
    offs = (torch.rand(n_good, 2, generator=g, dtype=F64) - 0.5) * torch.tensor([2.0, 1.5], dtype=F64)
    good = torch.cat([offs, torch.full((n_good, 1), 4.0, dtype=F64)], -1)
    behind = torch.tensor([[0.1, 0.05, 0.5]], dtype=F64)  # in front of camera 0, behind camera 1
    far = torch.tensor([[0.2, 0.1, 500.0]], dtype=F64)  # ~0.13° of parallax
    means = torch.cat([good, behind, far])
    R = _plane_frames(g, normal, means.shape[0])
    scales = 0.01 + 0.02 * torch.rand(means.shape[0], 2, generator=g, dtype=F64)
    scales[-1] = 3.0  # the far splat still covers a few pixels
    return _observe(_rig(), means, R, scales, g)


def test_degenerate_splats_are_marked_individually():
    sc = _rig_scene()
    N = sc["means"].shape[0]
    m, S, A = sc["means2d"].clone(), sc["covs2d"].clone(), sc["affines"].clone()
    col, op, vis = sc["colors"].clone(), sc["opacities"].clone(), sc["valid"].clone()
    expected = torch.ones(N, dtype=torch.bool)
    expected[N - 2:] = False  # behind camera 1, near-parallel rays
    m[1, 0, 0] = float("nan")
    m[0, 1, 1] = float("inf")
    S[0, 2, 1, 1] = float("nan")
    S[1, 3, 0, 1] = float("-inf")
    A[1, 4, 0, 0] = float("nan")
    col[5, 2] = float("nan")
    op[6] = float("inf")
    S[1, 7] = torch.tensor([[4.0, 2.0], [2.0, 1.0]], dtype=F64)  # singular
    S[0, 8] = torch.tensor([[4.0, 3.0], [3.0, 1.0]], dtype=F64)  # indefinite
    S[1, 9] = torch.zeros(2, 2, dtype=F64)
    vis[1, 10] = False  # only one view
    vis[0, 11] = False
    expected[:12] = False
    out = triangulate_surfels(sc["cams"], m.float(), S.float(), A.float(), vis, col.float(), op.float())
    _assert_clean(out, N)
    assert torch.equal(out.valid, expected)
    e_mean, e_normal, _ = _errors(out, sc)
    assert (e_mean[expected] < 1e-4).all() and (e_normal[expected] < 0.1).all()


def test_zero_baseline_is_invalid_without_error():
    sc = make_scene(300, 2, seed=40)
    cams = [sc["cams"][0], Camera(sc["cams"][0].K, sc["cams"][0].T_world_cam.clone(), 640, 480)]
    sc2 = _observe(cams, sc["means"], sc["R"], sc["scales"], torch.Generator().manual_seed(41))
    out = _run(sc2)
    _assert_clean(out, 300)
    assert not out.valid.any()
    g = torch.Generator().manual_seed(42)  # noisy centres: rays cross at the shared camera centre
    noisy = sc2["means2d"] + 3.0 * torch.randn(sc2["means2d"].shape, generator=g, dtype=F64)
    out = _run(sc2, means2d=noisy.float())
    _assert_clean(out, 300)
    assert not out.valid.any()


def test_three_views_use_the_remaining_pair():
    sc = make_scene(600, 3, seed=50, lateral=True)
    vis = sc["valid"].clone()
    m = sc["means2d"].clone()
    vis[1, :100] = False
    vis[2, 100:200] = False
    m[1, :100] = float("nan")  # whatever an unused view holds is ignored
    vis[1:, 200:250] = False  # reference only: invalid
    vis[0, 250:300] = False  # reference view lost: views 1 and 2 still triangulate
    out = _run(sc, means2d=m.float(), valid=vis)
    _assert_clean(out, 600)
    expected = torch.ones(600, dtype=torch.bool)
    expected[200:250] = False
    assert torch.equal(out.valid, expected)
    e_mean, e_normal, e_scale = _errors(out, sc)
    assert (e_mean[expected] < 1e-4).all() and (e_normal[expected] < 0.1).all() and (e_scale[expected] < 5e-3).all()


def test_three_views_with_one_zero_baseline_pair():
    sc = make_scene(200, 3, seed=60, lateral=True)
    cams = [sc["cams"][0], Camera(sc["cams"][0].K, sc["cams"][0].T_world_cam.clone(), 640, 480), sc["cams"][2]]
    sc3 = _observe(cams, sc["means"], sc["R"], sc["scales"], torch.Generator().manual_seed(61))
    vis = sc3["valid"].clone()
    vis[2, :50] = False  # left with the coincident pair
    out = _run(sc3, valid=vis)
    _assert_clean(out, 200)
    assert not out.valid[:50].any() and out.valid[50:].all()


def test_bad_shapes_raise():
    sc = make_scene(10, 2, seed=70)
    cams = sc["cams"]
    args = [sc[k].float() for k in ("means2d", "covs2d", "affines")]
    with pytest.raises(ValueError, match="2 or 3 cameras"):
        triangulate_surfels(cams[:1], args[0][:1], args[1][:1], args[2][:1], sc["valid"][:1], sc["colors"], sc["opacities"])
    with pytest.raises(ValueError, match="2 or 3 cameras"):
        triangulate_surfels(cams * 2, *args, sc["valid"], sc["colors"], sc["opacities"])
    with pytest.raises(ValueError, match="covs2d"):
        triangulate_surfels(cams, args[0], args[1][:, :5], args[2], sc["valid"], sc["colors"], sc["opacities"])
    with pytest.raises(ValueError, match="opacities"):
        triangulate_surfels(cams, *args, sc["valid"], sc["colors"], sc["opacities"][:, None])
    with pytest.raises(ValueError, match="precision"):
        triangulate_surfels(cams, *args, sc["valid"], sc["colors"], sc["opacities"], TriangulationConfig(precision="float16"))


@pytest.mark.parametrize("changes, match", [
    ({"max_iters": 0}, "max_iters"), ({"max_iters": 2.5}, "max_iters must be an integer, got 2.5"), ({"min_parallax_deg": 90.0}, "min_parallax_deg"),
    ({"straggler_fraction": 1.0}, "straggler_fraction"), ({"max_stretch": 0.5}, "max_stretch"),
    ({"max_objective": 0.0}, "max_objective"), ({"min_depth": float("nan")}, "min_depth"), ({"ftol": -1.0}, "ftol"),
])
def test_config_out_of_range_is_refused_by_name(changes, match):
    TriangulationConfig().validate()
    with pytest.raises(ValueError, match=match):
        TriangulationConfig(**changes).validate()


def test_empty_input():
    sc = make_scene(4, 2, seed=71)
    e = lambda t: t[:, :0] if t.ndim > 1 and t.shape[0] == 2 else t[:0]  # noqa: E731
    out = triangulate_surfels(sc["cams"], *(e(sc[k]).float() for k in ("means2d", "covs2d", "affines")), sc["valid"][:, :0], sc["colors"][:0], sc["opacities"][:0])
    assert len(out) == 0 and out.valid.shape == (0,)


def test_hundred_thousand_splats_in_one_call():
    sc = make_scene(100_000, 2, seed=80, baseline=(0.2, 0.2), max_obliquity_deg=40.0)
    out = _run(sc)
    assert out.valid.double().mean() >= 0.99
    e_mean, e_normal, e_scale = _errors(out, sc)
    v = out.valid
    assert e_mean[v].quantile(0.99) < 1e-4 and e_normal[v].quantile(0.99) < 0.1 and e_scale[v].quantile(0.99) < 5e-3


def test_wrong_matches_are_rejected_by_the_objective():
    sc = make_scene(2000, 2, seed=90, baseline=(0.1, 0.3), lateral=True)
    m, S = sc["means2d"].clone(), sc["covs2d"].clone()
    g = torch.Generator().manual_seed(91)
    wrong = torch.randperm(2000, generator=g)[:200]
    shuffled = wrong[torch.randperm(200, generator=g)]
    m[1, wrong], S[1, wrong] = m[1, shuffled], S[1, shuffled]  # view 1 tracked onto another splat
    moved = (m[1] - sc["means2d"][1]).norm(dim=-1) > 20.0  # far enough to break the epipolar constraint
    out = _run(sc, means2d=m.float(), covs2d=S.float())
    _assert_clean(out, 2000)
    right = torch.ones(2000, dtype=torch.bool)
    right[wrong] = False
    assert out.valid[right].double().mean() >= 0.99
    assert (~out.valid[moved]).double().mean() >= 0.9
    assert (out.residual[right & out.valid] < 1e-6).all()


def _kernel_inputs(sc, K, noisy_means2d):
    import g2sr_core.triangulate as T

    Rcw, tcw, f, c, _ = T._camera_stack(sc["cams"], "cpu", F64)
    obs = torch.cat([noisy_means2d, T._whitening(sc["covs2d"])], -1).permute(2, 0, 1).contiguous()  # [5, K, n]
    used = torch.ones(K, obs.shape[2], dtype=F64)
    used[1, :50] = 0.0  # an unused view contributes nothing
    return (obs, used, Rcw, tcw, f, c)


def test_normal_equations_match_finite_differences():
    """g = Jᵀr is half the gradient of the cost |r|² (central differences, away from the optimum), and
    H = JᵀJ is its curvature where the residual vanishes (exact observations): cost(x + h d) = h² dᵀHd."""
    from g2sr_core.geometry import so3_exp
    from g2sr_core.lm_kernels import normal_equations

    for K in (2, 3):
        sc = make_scene(200, K, seed=100 + K)
        mu, R, ls = sc["means"], sc["R"], sc["scales"].log()

        def cost_at(inputs, x):
            return normal_equations(*inputs, mu + x[:, :3], R @ so3_exp(x[:, 3:6]), ls + x[:, 6:])[2]

        g = torch.Generator().manual_seed(5)
        noisy = _kernel_inputs(sc, K, sc["means2d"] + 0.7 * torch.randn(sc["means2d"].shape, generator=g, dtype=F64))
        H, grad, cost, z, uv, S_hat = normal_equations(*noisy, mu, R, ls)
        assert H.shape == (200, 8, 8) and grad.shape == (200, 8) and cost.shape == (200,) and uv.shape == (200, K, 2)
        torch.testing.assert_close(H, H.transpose(1, 2))
        h = 1e-6
        for p in range(8):
            d = torch.zeros(200, 8, dtype=F64)
            d[:, p] = h
            fd = (cost_at(noisy, d) - cost_at(noisy, -d)) / (4 * h)
            # log-scale columns ignore ε's (tiny) dependence on the largest scale
            torch.testing.assert_close(grad[:, p], fd, atol=1e-6 * fd.abs().max() + 1e-9, rtol=1e-4)
        exact = _kernel_inputs(sc, K, sc["means2d"])
        H, grad, cost, *_ = normal_equations(*exact, mu, R, ls)
        assert cost.max() < 1e-18
        d = torch.randn(200, 8, generator=g, dtype=F64)
        d[:, 6:] *= 0.1
        hs = 1e-5
        torch.testing.assert_close(cost_at(exact, hs * d) / hs**2, torch.einsum("ni,nij,nj->n", d, H, d), rtol=1e-3, atol=1e-9)


def test_damped_solve_matches_a_dense_solver():
    from g2sr_core.lm_kernels import damped_solve

    g = torch.Generator().manual_seed(2)
    J = torch.randn(500, 10, 8, generator=g, dtype=F64)
    H = J.transpose(1, 2) @ J
    H[:3, 3, :] = 0.0  # a zero row and column (isotropic splat: no in-plane rotation)
    H[:3, :, 3] = 0.0
    b = torch.randn(500, 8, generator=g, dtype=F64)
    lam = torch.rand(500, generator=g, dtype=F64)
    x, ok = damped_solve(H, b, lam)
    d = torch.diagonal(H, dim1=1, dim2=2)
    d = torch.maximum(d, 1e-9 * d.amax(-1, keepdim=True) + torch.finfo(F64).tiny)
    expected = torch.linalg.solve(H + lam[:, None, None] * torch.diag_embed(d), -b)
    assert ok.all()
    torch.testing.assert_close(x, expected, rtol=1e-8, atol=1e-10)
    bad = H.clone()
    bad[7] = -torch.eye(8, dtype=F64)  # not positive definite even when damped
    x, ok = damped_solve(bad, b, lam)
    assert not ok[7] and ok[:7].all() and (x[7] == 0).all()


def test_compiled_kernels_match_eager_and_fall_back_when_compiling_fails(compiling, monkeypatch):
    LK = compiling
    # each kernel compiles once: a recompile (e.g. a guard on a state tensor's strides) raises, and
    # Kernels records it as a failure
    monkeypatch.setattr(torch._dynamo.config, "error_on_recompile", True)
    sc = make_scene(3000, 3, seed=21)
    g = torch.Generator().manual_seed(3)
    noisy = sc["means2d"] + 0.3 * torch.randn(sc["means2d"].shape, generator=g, dtype=F64)
    eager = _run(sc, config=TriangulationConfig(compile_kernels=False), means2d=noisy.float())
    compiled = _run(sc, config=TriangulationConfig(compile_kernels=True), means2d=noisy.float())
    assert LK.Kernels.failed() == {}, LK.Kernels.failed()
    assert (eager.valid == compiled.valid).double().mean() > 0.995
    both = eager.valid & compiled.valid
    assert both.sum() > 2500
    depth = (sc["means"][both] - sc["cams"][0].center).norm(dim=-1)
    rel = (eager.means[both] - compiled.means[both]).norm(dim=-1) / depth
    err_eager = (eager.means[both] - sc["means"][both]).norm(dim=-1) / depth
    err_compiled = (compiled.means[both] - sc["means"][both]).norm(dim=-1) / depth
    # Only the float32 rounding order differs, but the LM stops at a tolerance (ftol), so a different
    # rounding can stop a splat one step earlier or later: the two agree to a small fraction of the
    # estimate's own error (measured on five scenes: p99 gap <= 0.035x, median error ratio within 0.3 %).
    assert rel.median() < 1e-5
    assert rel.quantile(0.99) < 0.1 * err_eager.median() and rel.max() < 10 * err_eager.median()
    assert abs(float(err_compiled.median() / err_eager.median()) - 1) < 0.01

    def broken_compile(*args, **kwargs):
        raise RuntimeError("no C++ compiler")

    monkeypatch.setattr(LK, "compile_kernel", broken_compile)
    monkeypatch.setattr(LK.Kernels, "_compiled", {})
    monkeypatch.setattr(LK.Kernels, "_failed", {})
    with pytest.warns(RuntimeWarning, match="running it eagerly"):
        fallback = _run(sc, config=TriangulationConfig(compile_kernels=True), means2d=noisy.float())
    assert torch.equal(fallback.valid, eager.valid) and torch.equal(fallback.means, eager.means)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    sc = make_scene(3000, 2, seed=12)
    cpu = _run(sc)
    cuda = {k: (v.cuda() if torch.is_tensor(v) else v) for k, v in sc.items() if k != "cams"}
    cuda["cams"] = sc["cams"]
    out = _run(cuda).to("cpu")
    # float32 rounding differs between the devices: a splat at a validity threshold (the straggler
    # cut-off, max_objective) may fall either side
    assert (out.valid != cpu.valid).sum() <= 3 and cpu.valid.sum() > 2500
    both = out.valid & cpu.valid
    torch.testing.assert_close(out.means[both], cpu.means[both], rtol=1e-4, atol=1e-5)


def test_surfels_seen_nearly_edge_on_are_invalid():
    """max_stretch: a surfel more than max_stretch x larger than its reference splat back-projected
    face-on (its long axis foreshortened beyond ~acos(1 / max_stretch)) is invalid; exact data."""
    g = torch.Generator().manual_seed(81)
    tilts = torch.tensor([0.0, 30.0, 60.0, 70.0, 86.0, 88.0], dtype=F64).repeat_interleave(40)  # degrees
    n_s = tilts.numel()
    xy = (torch.rand(n_s, 2, generator=g, dtype=F64) - 0.5) * torch.tensor([2.0, 1.5], dtype=F64)
    means = torch.cat([xy, torch.full((n_s, 1), 4.0, dtype=F64)], -1)
    c, s_ = torch.cos(torch.deg2rad(tilts)), torch.sin(torch.deg2rad(tilts))
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    t_u = torch.stack([zero, c, s_], -1)  # the long axis, tilted away from the camera about x
    t_v = torch.stack([one, zero, zero], -1).expand(n_s, 3)
    R = torch.stack([t_u, t_v, torch.linalg.cross(t_u, t_v)], -1)  # [t_u t_v n], n faces camera 0 when untilted
    scales = torch.tensor([0.03, 0.002], dtype=F64).expand(n_s, 2)
    sc = _observe(_rig(), means, R, scales, g)
    # the tilt is about the camera's z axis; the actual view rays are up to ~15° off it
    z = sc["means"][:, 2]
    S = sc["covs2d"][0]
    stretch = scales[:, 0] / (z * (S[:, 0, 0] + S[:, 1, 1]).sqrt() / sc["cams"][0].K[0, 0])
    out = _run(sc, config=TriangulationConfig(max_stretch=5.0))
    mild, extreme = stretch < 4.0, stretch > 6.0
    assert mild.sum() >= 150 and extreme.sum() >= 30, (mild.sum(), extreme.sum())
    assert out.valid[mild].double().mean() > 0.97
    assert not out.valid[extreme].any()
    assert _run(sc, config=TriangulationConfig(max_stretch=1e9)).valid[extreme].double().mean() > 0.5  # the limit rejects them


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_far_from_the_world_origin_is_as_exact(precision):
    """A map frame with UTM-sized coordinates: the solver works around the cameras, so float32 keeps its accuracy."""
    sc = make_scene(3000, 2, seed=12)
    offset = torch.tensor([4.5e5, 5.3e6, 120.0], dtype=F64)
    moved = dict(sc)
    moved["cams"] = []
    for cam in sc["cams"]:
        T = cam.T_world_cam.clone()
        T[:3, 3] += offset
        moved["cams"].append(Camera(cam.K, T, cam.width, cam.height))
    moved["means"] = sc["means"] + offset
    out = _run(moved, torch.float64, TriangulationConfig(precision=precision))
    e_mean, e_normal, _ = _errors(out, moved)
    good = out.valid & (e_mean < 1e-4) & (e_normal < 0.1)
    assert good.double().mean() >= 0.99, e_mean[out.valid].max()
