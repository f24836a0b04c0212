"""Analytic backend: batched Levenberg–Marquardt triangulation of surfels (DESIGN.md, "Backend").

Per splat, minimise ``Σ_k d_H²(π_k(G), Ḡ_k)`` over 8 parameters (mean, rotation increment
``R <- R Exp(δ)``, log-scales). The solver works on a 5-vector residual per view whose squared
norm is the second-order expansion of d_H²: with the observed covariance ``S̄ = L Lᵀ`` and
``W = L⁻¹``,

    r_mean = W (μ̂ − μ̄) / √8,     r_cov = (E₀₀, E₁₁, √2 E₀₁) / 4,   E = W Ŝ Wᵀ − I,

since ``d_H² ≈ Δᵀ S̄⁻¹ Δ / 8 + ‖E‖²_F / 16`` near a match. Jacobians are analytic. The reported
``Surfels.residual`` is the exact squared-Hellinger objective summed over the splat's valid views.
The per-splat residual, Jacobian and damped solve are the kernels of ``g2sr_core.lm_kernels``,
fused by torch.compile where a compiler is available (``TriangulationConfig.compile_kernels``).

Everything is batched over splats (and over the K ≤ 3 views); no Python loop touches splats.
Input checks and the reported objective are float64; the solve runs in ``config.precision``
(float32 by default: the solver streams [K, n]-sized temporaries through memory, and halving
their size makes it ~1.45x faster on CPU at unchanged replay accuracy, README). Results come back
in the dtype of ``means2d``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import combinations
from typing import Sequence

import torch
from torch import Tensor

from g2sr_core.geometry import rotmat_to_quat
from g2sr_core.lm_kernels import Kernels
from g2sr_core.types import Camera, Surfels

_F64 = torch.float64
PRECISIONS = {"float32": torch.float32, "float64": torch.float64}


def _tiny(t: Tensor) -> float:
    """Smallest positive normal number of t's dtype: a guard against 0/0 that stays non-zero in float32."""
    return torch.finfo(t.dtype).tiny


@dataclass
class TriangulationConfig:
    max_iters: int = 20
    step_size: float = 1.0  # η
    damping: float = 1e-3  # initial LM lambda (adapted per splat)
    min_parallax_deg: float = 0.5  # rays closer to parallel than this -> invalid
    max_objective: float = 0.5  # final summed squared-Hellinger above this -> invalid
    # step gain (achieved or predicted) below this fraction of the cost: converged, the rest is noise (0.2-0.3 is
    # 1.25-1.4x faster but costs accuracy on some windows: synthetic 3-view pairs at 256x192, AbsRel 2.4 -> 3.1-4.9 %)
    ftol: float = 0.1
    cost_tol: float = 1e-14  # surrogate cost below this: converged (exact data)
    max_damping: float = 1e8  # lambda beyond this: no step improves, the splat sits at its minimum
    # Stop once at most this fraction of the splats entering the solver is still moving: late
    # iterations cost a fixed ~2 ms each on CPU whatever their size. The few stragglers keep their
    # current estimate (still subject to max_objective and the other final checks). 0 = iterate on. 0.02 rather
    # than 0.005: ~8 % faster, replay AbsRel unchanged to 0.005 points (demo 2/3-view, 7-Scenes).
    straggler_fraction: float = 0.02
    min_depth: float = 1e-6  # metres; a mean closer to (or behind) a valid camera plane is invalid
    min_cov_det_ratio: float = 1e-10  # det(S) / (tr(S)/2)² below this: singular covariance
    # A surfel larger than this times its reference splat back-projected face-on is seen nearly
    # edge-on (its long axis foreshortened beyond acos(1/max_stretch): 82° at 7): its 2D footprints
    # barely constrain that extent, and the fit can grow it to metres at a low objective (one 7.5 m
    # surfel doubled a synthetic window's AbsRel). Invalid. A precision/coverage trade-off, measured on
    # 48 7-Scenes windows: no limit / 7 / 5 -> AbsRel 17.2 / 16.3 / 15.8 %, coverage 66.4 / 65.2 / 64.0 %.
    max_stretch: float = 7.0
    precision: str = "float32"  # solver arithmetic, "float32" | "float64" (ill-conditioned, far-away scenes)
    # fuse the per-splat LM maths with torch.compile (a C++ compiler on CPU, triton on CUDA; compiled
    # once per process, cached on disk by torch); eager, with a warning, where compiling fails
    compile_kernels: bool = True


@dataclass
class _Views:
    """Per-view data of the splats being solved: splat-major ([n, K, ...]) for the checks, and
    component-major copies (splats innermost) for the LM kernels."""

    Rcw: Tensor  # [1, K, 3, 3]
    tcw: Tensor  # [1, K, 3]
    f: Tensor  # [1, K, 2] (fx, fy)
    c: Tensor  # [1, K, 2] (cx, cy)
    m: Tensor  # [n, K, 2] observed centres
    S: Tensor  # [n, K, 3] observed covariances as (S00, S11, S01)
    W: Tensor  # [n, K, 3] (w00, w10, w11) of W = L⁻¹, S̄ = L Lᵀ (lower triangular)
    used: Tensor  # [n, K] bool
    # the same, component-major for g2sr_core.lm_kernels (splats innermost: long vector loops)
    obs: Tensor | None = None  # [5, K, n]: (m0, m1, w00, w10, w11)
    usedf: Tensor | None = None  # [K, n] float

    def __post_init__(self):
        if self.obs is None:
            self.obs = torch.cat([self.m, self.W], -1).permute(2, 1, 0).contiguous()
            self.usedf = self.used.T.to(self.m.dtype).contiguous()

    def take(self, idx: Tensor) -> "_Views":
        return _Views(self.Rcw, self.tcw, self.f, self.c, self.m[idx], self.S[idx], self.W[idx], self.used[idx],
                      self.obs[..., idx], self.usedf[:, idx])


def _check_shapes(cameras: Sequence[Camera], means2d, covs2d, affines, valid, colors, opacities) -> None:
    K = len(cameras)
    if K not in (2, 3):
        raise ValueError(f"triangulate_surfels needs 2 or 3 cameras, got {K}")
    if means2d.ndim != 3 or means2d.shape[0] != K or means2d.shape[2] != 2:
        raise ValueError(f"means2d must be [K={K}, N, 2], got {tuple(means2d.shape)}")
    N = means2d.shape[1]
    expected = {
        "covs2d": (covs2d, (K, N, 2, 2)),
        "affines": (affines, (K, N, 2, 2)),
        "valid": (valid, (K, N)),
        "colors": (colors, (N, 3)),
        "opacities": (opacities, (N,)),
    }
    for name, (t, shape) in expected.items():
        if tuple(t.shape) != shape:
            raise ValueError(f"{name} must be {list(shape)}, got {list(t.shape)}")


def _det2(S: Tensor) -> Tensor:  # [..., 2, 2] -> [...]
    return S[..., 0, 0] * S[..., 1, 1] - S[..., 0, 1] * S[..., 1, 0]


def _inv2(A: Tensor) -> Tensor:
    """Closed-form 2x2 inverse (callers guarantee a usable determinant): [..., 2, 2] -> [..., 2, 2]."""
    d = _det2(A)
    adj = torch.stack([A[..., 1, 1], -A[..., 0, 1], -A[..., 1, 0], A[..., 0, 0]], -1).reshape(A.shape)
    return adj / d[..., None, None]


def _normalize(v: Tensor) -> Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(_tiny(v))


def _camera_stack(cameras: Sequence[Camera], device, dtype: torch.dtype, origin: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Rigid inverses formed in float64 (better than a general 4x4 inverse), returned in dtype, in a
    frame whose origin is ``origin`` [3] (float64, world; default the world origin): R_cw [K,3,3],
    t_cw [K,3], f [K,2], c [K,2], centres [K,3]."""
    Twc = torch.stack([cam.T_world_cam.to(device=device, dtype=_F64) for cam in cameras])  # [K, 4, 4]
    Ks = torch.stack([cam.K.to(device=device, dtype=dtype) for cam in cameras])  # [K, 3, 3]
    Rcw = Twc[:, :3, :3].transpose(1, 2)
    centres = Twc[:, :3, 3] - (0.0 if origin is None else origin)
    tcw = -(Rcw @ centres[..., None])[..., 0]
    Rcw, tcw, centres = Rcw.to(dtype), tcw.to(dtype), centres.to(dtype)
    f = torch.stack([Ks[:, 0, 0], Ks[:, 1, 1]], -1)
    c = torch.stack([Ks[:, 0, 2], Ks[:, 1, 2]], -1)
    return Rcw, tcw, f, c, centres


def _dlt(xn: Tensor, Rcw: Tensor, tcw: Tensor, w: Tensor, ok: Tensor) -> tuple[Tensor, Tensor]:
    """Inhomogeneous DLT (X = (p, 1)) over the valid views.

    xn [K, N, 2] normalised image coords, Rcw [K, 3, 3], tcw [K, 3], w [K, N] view weights,
    ok [N] splats with a well-posed system -> p [N, 3] (zeros where not ok), ok [N] (solved).
    """
    R3 = Rcw[:, None, 2, :]  # [K, 1, 3]
    rows = torch.stack(
        [xn[..., 0:1] * R3 - Rcw[:, None, 0, :], xn[..., 1:2] * R3 - Rcw[:, None, 1, :]], 2
    )  # [K, N, 2, 3]
    t3 = tcw[:, None, 2:3]
    rhs = torch.stack([xn[..., 0] * t3[..., 0] - tcw[:, None, 0], xn[..., 1] * t3[..., 0] - tcw[:, None, 1]], 2)  # [K, N, 2]
    rows = rows * w[..., None, None]
    H = torch.einsum("knri,knrj->nij", rows, rows)  # [N, 3, 3]
    g = -torch.einsum("knri,knr->ni", rows, rhs * w[..., None])  # [N, 3]
    eye = torch.eye(3, dtype=xn.dtype, device=xn.device)
    H = torch.where(ok[:, None, None], H, eye)
    p, info = torch.linalg.solve_ex(H, g[..., None])
    p = p[..., 0]
    good = ok & (info == 0) & torch.isfinite(p).all(-1)
    return torch.where(good[:, None], p, torch.zeros_like(p)), good


def _project_jacobians(X: Tensor, Rcw: Tensor, tcw: Tensor, f: Tensor) -> tuple[Tensor, Tensor]:
    """World Jacobians of the projection at X [N, 3] for every view -> Jw [K, N, 2, 3], z [K, N]."""
    xc = torch.einsum("kij,nj->kni", Rcw, X) + tcw[:, None]  # [K, N, 3]
    z = xc[..., 2]
    iz = 1.0 / torch.where(z.abs() < _tiny(z), torch.full_like(z, _tiny(z)), z)
    fx, fy = f[:, None, 0], f[:, None, 1]
    R = Rcw[:, None]  # [K, 1, 3, 3]
    row0 = fx[..., None] * iz[..., None] * (R[..., 0, :] - (xc[..., 0] * iz)[..., None] * R[..., 2, :])
    row1 = fy[..., None] * iz[..., None] * (R[..., 1, :] - (xc[..., 1] * iz)[..., None] * R[..., 2, :])
    return torch.stack([row0, row1], -2), z


def _init_normals(Jw: Tensor, A: Tensor, w: Tensor, view_dir: Tensor) -> Tensor:
    """Surface normals from the affine maps (DESIGN.md): rows of D = A_k A_l⁻¹ J_l − J_k are
    parallel to n. Jw [K, N, 2, 3], A [K, N, 2, 2], w [K, N] view weights, view_dir [N, 3] unit
    vector from the mean toward the reference camera -> n [N, 3], oriented toward that camera."""
    K = Jw.shape[0]
    Ainv = _inv2(A)
    Ds = []
    for l, k in combinations(range(K), 2):  # at most 3 view pairs
        D = (A[k] @ Ainv[l]) @ Jw[l] - Jw[k]  # [N, 2, 3]
        Ds.append(D * (w[l] * w[k])[:, None, None])
    D = torch.cat(Ds, 1)  # [N, 2P, 3]
    M = D.transpose(1, 2) @ D  # [N, 3, 3], ideally rank 1: power iteration converges in a few steps
    start = torch.take_along_dim(D, D.norm(dim=-1).argmax(-1)[:, None, None], 1)[:, 0]  # largest row
    v = _normalize(start)
    for _ in range(4):
        v = _normalize((M @ v[..., None])[..., 0])
    degenerate = ~(v.norm(dim=-1) > 0.5)
    v = torch.where(degenerate[:, None], view_dir, v)
    return torch.where(((v * view_dir).sum(-1) < 0)[:, None], -v, v)


def _init_inplane(n: Tensor, J_ref: Tensor, S_ref: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Back-project the reference splat onto the tangent plane: B = J_r [t1 t2], C = B⁻¹ S B⁻ᵀ,
    eigen-decompose C (closed form). n [N, 3], J_ref [N, 2, 3], S_ref [N, 2, 2] ->
    R [N, 3, 3] = [t_u t_v n], log-scales [N, 2], ok [N] (plane not seen edge-on)."""
    ex = torch.zeros_like(n)
    ex[:, 0] = 1.0
    ey = torch.zeros_like(n)
    ey[:, 1] = 1.0
    a = torch.where((n[:, 0].abs() < 0.9)[:, None], ex, ey)
    t1 = _normalize(torch.linalg.cross(n, a))
    t2 = torch.linalg.cross(n, t1)
    B = J_ref @ torch.stack([t1, t2], -1)  # [N, 2, 2]
    dB = _det2(B)
    ok = dB.abs() > 1e-9 * (B * B).sum((-1, -2))  # grazing views make B singular
    B = torch.where(ok[:, None, None], B, torch.eye(2, dtype=n.dtype, device=n.device))
    Bi = _inv2(B)
    C = Bi @ S_ref @ Bi.transpose(-1, -2)
    p, q, r = C[:, 0, 0], 0.5 * (C[:, 0, 1] + C[:, 1, 0]), C[:, 1, 1]
    phi = 0.5 * torch.atan2(2 * q, p - r)
    mid, rad = 0.5 * (p + r), torch.sqrt((0.5 * (p - r)) ** 2 + q * q)
    lam1, lam2 = mid + rad, mid - rad
    cp, sp = torch.cos(phi)[:, None], torch.sin(phi)[:, None]
    tu = cp * t1 + sp * t2
    tv = -sp * t1 + cp * t2  # = n x t_u, so [t_u t_v n] is a rotation
    R = torch.stack([tu, tv, n], -1)
    lam1 = lam1.clamp_min(_tiny(lam1))
    log_s = 0.5 * torch.log(torch.stack([lam1, lam2.clamp_min(1e-12 * lam1)], -1))
    ok = ok & torch.isfinite(log_s).all(-1)
    return R, torch.where(ok[:, None], log_s, torch.zeros_like(log_s)), ok


def _whitening(S: Tensor) -> Tensor:
    """Closed-form W = L⁻¹ with S = L Lᵀ: S [..., 2, 2] (positive definite) -> (w00, w10, w11) [..., 3]."""
    l00 = S[..., 0, 0].clamp_min(_tiny(S)).sqrt()
    l10 = S[..., 1, 0] / l00
    l11 = (S[..., 1, 1] - l10 * l10).clamp_min(_tiny(S)).sqrt()
    return torch.stack([1 / l00, -l10 / (l00 * l11), 1 / l11], -1)


def _levenberg_marquardt(views: _Views, mu: Tensor, R: Tensor, log_s: Tensor, active: Tensor, cfg: TriangulationConfig):
    """Damped Gauss–Newton with a per-splat accept/reject and lambda. Splats that have converged
    leave the working set, so late iterations only pay for the stragglers. The per-splat maths are
    the kernels of ``g2sr_core.lm_kernels`` (compiled when ``cfg.compile_kernels``).

    mu [N, 3], R [N, 3, 3], log_s [N, 2], active [N] -> refined (mu, R, log_s), converged [N],
    and at the returned state: z [N, K], uv [N, K, 2], Ŝ [N, K, 3] as (00, 11, 01).
    """
    kernels = Kernels(cfg.compile_kernels)
    dev = mu.device
    N, K = views.m.shape[:2]
    mu, R, log_s = mu.clone(), R.clone(), log_s.clone()
    converged = torch.zeros_like(active)
    z, uv, S_hat = (torch.zeros(N, K, *d, dtype=mu.dtype, device=dev) for d in ((), (2,), (3,)))
    idx = active.nonzero()[:, 0]
    v = views.take(idx)
    cams = (v.Rcw[0], v.tcw[0], v.f[0], v.c[0])
    w_mu, w_R, w_ls = mu[idx], R[idx], log_s[idx]
    H, g, cost, w_z, w_uv, w_Sh = kernels.normal_equations(v.obs, v.usedf, *cams, w_mu, w_R, w_ls)
    lam = torch.full_like(cost, cfg.damping)
    # below ~1e3 ulp² the surrogate cost is rounding noise (float32: ~1e-11): trial steps would only chase it
    cost_tol = max(cfg.cost_tol, 1e3 * torch.finfo(mu.dtype).eps ** 2)
    act = ~(cost < cost_tol)
    conv = ~act

    def write_back():
        mu[idx], R[idx], log_s[idx], converged[idx] = w_mu, w_R, w_ls, conv
        z[idx], uv[idx], S_hat[idx] = w_z, w_uv, w_Sh

    n_stragglers = int(cfg.straggler_fraction * idx.numel())
    for _ in range(cfg.max_iters):
        if not bool(act.any()):
            break
        # the step and the system at the moved estimate in one kernel (for the splats that stop
        # below, the trial is wasted, but it costs less than a separate solve would)
        step, solved, mu_t, R_t, ls_t, H_t, g_t, cost_t, z_t, uv_t, Sh_t = kernels.trial(
            v.obs, v.usedf, *cams, w_mu, w_R, w_ls, H, g, lam, cfg.step_size)
        solved = solved & act
        # near the Gauss–Newton regime, a predicted gain below ftol means converged: no trial taken
        flat = solved & (lam <= cfg.damping) & (-(g * step).sum(-1) <= cfg.ftol * cost)
        conv, act = conv | flat, act & ~flat
        if int(act.sum()) <= n_stragglers:  # the last few keep their current (improved, still descending) estimate
            conv, act = conv | act, torch.zeros_like(act)
            break
        in_front = ~(v.used & ~(z_t > cfg.min_depth)).any(1)
        accept = act & solved & in_front & torch.isfinite(cost_t) & (cost_t < cost)
        small = accept & ((cost - cost_t) <= cfg.ftol * cost)
        a1, a2 = accept[:, None], accept[:, None, None]
        w_mu, w_R, w_ls = torch.where(a1, mu_t, w_mu), torch.where(a2, R_t, w_R), torch.where(a1, ls_t, w_ls)
        w_z, w_uv, w_Sh = torch.where(a1, z_t, w_z), torch.where(a2, uv_t, w_uv), torch.where(a2, Sh_t, w_Sh)
        H, g, cost = torch.where(a2, H_t, H), torch.where(a1, g_t, g), torch.where(accept, cost_t, cost)
        lam = torch.where(accept, (lam * (1 / 3)).clamp_min(1e-12), lam * 8)
        done = act & (small | (cost < cost_tol) | (lam > cfg.max_damping))
        conv, act = conv | done, act & ~done
        if int(act.sum()) < 0.9 * idx.numel():  # shrink the working set to the splats still moving
            write_back()
            keep = act.nonzero()[:, 0]
            idx, v = idx[keep], v.take(keep)
            cams = (v.Rcw[0], v.tcw[0], v.f[0], v.c[0])
            w_mu, w_R, w_ls, w_z, w_uv, w_Sh, H, g, cost, lam, act, conv = (
                t[keep] for t in (w_mu, w_R, w_ls, w_z, w_uv, w_Sh, H, g, cost, lam, act, conv)
            )
    write_back()
    return mu, R, log_s, converged, z, uv, S_hat


def _hellinger2(mu_a: Tensor, S_a: Tensor, mu_b: Tensor, S_b: Tensor) -> Tensor:
    """Squared Hellinger distance between 2D Gaussians, covariances as (00, 11, 01):
    [..., 2], [..., 3] (twice) -> [...]."""
    det = lambda S: S[..., 0] * S[..., 1] - S[..., 2] * S[..., 2]  # noqa: E731
    Sm = 0.5 * (S_a + S_b)
    d0, d1 = (mu_a - mu_b).unbind(-1)
    quad = (d0 * d0 * Sm[..., 1] - 2 * d0 * d1 * Sm[..., 2] + d1 * d1 * Sm[..., 0]) / det(Sm)
    bc = (det(S_a).clamp_min(0) * det(S_b).clamp_min(0)).pow(0.25) / det(Sm).sqrt() * torch.exp(-quad / 8)
    return 1 - bc


def triangulate_surfels(
    cameras: Sequence[Camera],
    means2d: Tensor,  # [K, N, 2] tracked centres (view 0: detected centres)
    covs2d: Tensor,  # [K, N, 2, 2]
    affines: Tensor,  # [K, N, 2, 2] A_k: reference offsets -> view-k offsets (A_0 = I)
    valid: Tensor,  # [K, N] bool
    colors: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    config: TriangulationConfig = TriangulationConfig(),
) -> Surfels:
    """Triangulate N splats tracked through K = 2 or 3 posed views into 3D surfels.

    A splat is used in the views where ``valid`` is True; a view marked invalid is ignored
    (whatever its numbers). The result has ``.valid`` [N] and ``.residual`` [N] (summed squared
    Hellinger distance over the used views); invalid rows are zeros with quaternion (1, 0, 0, 0).
    A splat is invalid when it has < 2 usable views, non-finite or non-positive-definite inputs in
    a used view (or non-finite colour/opacity), near-parallel rays, a mean at or behind a used
    camera, a failed or non-converged fit, an objective above ``config.max_objective``, or a surfel
    seen nearly edge-on from its reference view (``config.max_stretch``).
    Raises ValueError only for inconsistent shapes or K not in {2, 3}.
    """
    _check_shapes(cameras, means2d, covs2d, affines, valid, colors, opacities)
    if config.precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {sorted(PRECISIONS)}, got {config.precision!r}")
    dt = PRECISIONS[config.precision]
    K, N = means2d.shape[:2]
    dev, out_dtype = means2d.device, means2d.dtype if means2d.is_floating_point() else torch.float32
    eye2 = torch.eye(2, dtype=_F64, device=dev)

    # ---- input validity; sanitise unused views so no NaN can leak into the batch -------------
    m = means2d.to(_F64)
    S = covs2d.to(_F64)
    A = affines.to(dev, _F64)
    vis = valid.to(dev, torch.bool)
    finite = torch.isfinite(m).all(-1) & torch.isfinite(S).flatten(2).all(-1) & torch.isfinite(A).flatten(2).all(-1)
    S = 0.5 * (S + S.transpose(-1, -2))
    s00, s11, detS = S[..., 0, 0], S[..., 1, 1], _det2(S)
    pd = (s00 > 0) & (s11 > 0) & (detS > config.min_cov_det_ratio * (0.5 * (s00 + s11)) ** 2)
    detA = _det2(A)
    affine_ok = detA.abs() > 1e-12
    ok = ~(vis & ~(finite & pd & affine_ok)).any(0)
    ok &= torch.isfinite(colors).all(-1).to(dev) & torch.isfinite(opacities).to(dev)
    vis = vis & ok
    m = torch.where(vis[..., None], m, torch.zeros_like(m))
    S = torch.where(vis[..., None, None], S, eye2)
    A = torch.where(vis[..., None, None], A, eye2)
    ok &= vis.sum(0) >= 2
    vis = vis & ok
    m, S, A = m.to(dt), S.to(dt), A.to(dt)  # checked in float64; solved in the configured precision
    w = vis.to(dt)  # [K, N]

    # Solve around the cameras' mean centre: float32 keeps its precision wherever the map frame's
    # origin is (UTM-sized world coordinates would otherwise cost the solver its mantissa).
    origin = torch.stack([cam.T_world_cam[:3, 3].to(device=dev, dtype=_F64) for cam in cameras]).mean(0)  # [3]
    Rcw, tcw, f, c, centres = _camera_stack(cameras, dev, dt, origin)

    # ---- observed rays: near-parallel rays (incl. zero baseline with equal pixels) are ill-posed
    xn = (m - c[:, None]) / f[:, None]  # [K, N, 2] normalised coordinates
    rays = _normalize(torch.einsum("kji,knj->kni", Rcw, torch.cat([xn, torch.ones_like(xn[..., :1])], -1)))  # world
    cos_par = math.cos(math.radians(config.min_parallax_deg))

    def parallax_ok(dirs: Tensor) -> Tensor:  # dirs [K, N, 3] unit -> [N]: some used pair wide enough
        wide = torch.zeros(N, dtype=torch.bool, device=dev)
        for l, k in combinations(range(K), 2):
            wide |= vis[l] & vis[k] & ((dirs[l] * dirs[k]).sum(-1) < cos_par)
        return wide

    ok &= parallax_ok(rays)

    # ---- from here on only the splats that can still be valid are solved (scattered back at the end)
    sel = ok.nonzero()[:, 0]  # [n]
    N_all, N = N, int(sel.numel())
    xn, m, S, A, vis, w = xn[:, sel], m[:, sel], S[:, sel], A[:, sel], vis[:, sel], w[:, sel]
    ok = torch.ones(N, dtype=torch.bool, device=dev)

    # ---- initialisation: DLT mean, affine normal, back-projected in-plane frame -----------------
    mu, ok = _dlt(xn, Rcw, tcw, w * ok, ok)
    Jw, z0 = _project_jacobians(mu, Rcw, tcw, f)
    ok &= ~(vis & ~(z0 > config.min_depth)).any(0)
    ref = vis.to(torch.int8).argmax(0)  # first used view per splat (view 0 unless it was dropped)
    J_ref = torch.take_along_dim(Jw, ref[None, :, None, None], 0)[0]
    S_ref = torch.take_along_dim(S, ref[None, :, None, None], 0)[0]
    c_ref = centres[ref]  # [N, 3]
    n = _init_normals(Jw, A, w * ok, _normalize(c_ref - mu))
    R, log_s, ok_plane = _init_inplane(n, J_ref, S_ref)
    ok &= ok_plane
    vis = vis & ok

    # ---- Levenberg–Marquardt on the whitened 5-vector residual per view ---------------------
    S3 = torch.stack([S[..., 0, 0], S[..., 1, 1], S[..., 0, 1]], -1)  # [K, N, 3]
    tr = lambda t: t.transpose(0, 1).contiguous()  # noqa: E731  [K, N, ...] -> [N, K, ...]
    views = _Views(Rcw[None], tcw[None], f[None], c[None], tr(m), tr(S3), tr(_whitening(S)), tr(vis))
    mu, R, log_s, converged, z, uv, S_hat = _levenberg_marquardt(views, mu, R, log_s, ok, config)

    # ---- exact objective and final validity ----------------------------------------------------
    objective = (_hellinger2(*(t.to(_F64) for t in (uv, S_hat, views.m, views.S))) * views.used).sum(1)  # [N]
    z = z.T
    point_rays = _normalize(mu[None] - centres[:, None])  # [K, N, 3]
    z_ref = torch.take_along_dim(z, ref[None], 0)[0]  # [N]
    f_ref = f[ref].prod(-1).sqrt()  # [N] geometric-mean focal length of the reference view
    s_ref = S_ref.diagonal(dim1=-2, dim2=-1).sum(-1)  # [N] trace >= largest eigenvalue
    fronto = z_ref * s_ref.clamp_min(0).sqrt() / f_ref  # [N] metres: the splat's extent back-projected face-on
    scales = torch.exp(log_s)  # [N, 2]
    valid_out = (
        ok
        & converged
        & (objective <= config.max_objective)
        & (scales.amax(-1) <= config.max_stretch * fronto)
        & ~(vis & ~(z > config.min_depth)).any(0)
        & parallax_ok(point_rays)
        & torch.isfinite(mu).all(-1)
        & torch.isfinite(log_s).all(-1)
        & torch.isfinite(objective)
    )
    quats = rotmat_to_quat(R)

    def full(t: Tensor) -> Tensor:  # [n, ...] solved rows -> [N_all, ...]: zeros where invalid
        out = torch.zeros((N_all,) + tuple(t.shape[1:]), dtype=t.dtype, device=dev)
        out[sel] = torch.where(valid_out.view((-1,) + (1,) * (t.ndim - 1)), t, torch.zeros_like(t))
        return out.to(out_dtype) if t.is_floating_point() else out

    quats = full(quats)
    quats[:, 0] = torch.where(full(valid_out), quats[:, 0], torch.ones_like(quats[:, 0]))  # invalid: identity (1, 0, 0, 0)
    return Surfels(
        means=full(mu.to(_F64) + origin),
        quats=quats,
        scales=full(scales),
        colors=full(colors.to(dev, _F64)[sel]),
        opacities=full(opacities.to(dev, _F64)[sel]),
        valid=full(valid_out),
        residual=full(objective),
    )
