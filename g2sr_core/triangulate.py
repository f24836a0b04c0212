"""Analytic backend: batched Levenberg–Marquardt triangulation of surfels (DESIGN.md, "Backend").

Per splat, minimise ``Σ_k d_H²(π_k(G), Ḡ_k)`` over 8 parameters (mean, rotation increment
``R <- R Exp(δ)``, log-scales). The solver works on a 5-vector residual per view whose squared
norm is the second-order expansion of d_H²: with the observed covariance ``S̄ = L Lᵀ`` and
``W = L⁻¹``,

    r_mean = W (μ̂ − μ̄) / √8,     r_cov = (E₀₀, E₁₁, √2 E₀₁) / 4,   E = W Ŝ Wᵀ − I,

since ``d_H² ≈ Δᵀ S̄⁻¹ Δ / 8 + ‖E‖²_F / 16`` near a match. Jacobians are analytic. The reported
``Surfels.residual`` is the exact squared-Hellinger objective summed over the splat's valid views.
The per-splat residual, Jacobian, damped solve and accept/reject are the kernels of
``g2sr_core.lm_kernels``; they, the set-up (checks, initialisation) and the final checks are fused
by torch.compile where a compiler is available (``TriangulationConfig.compile_kernels``,
``g2sr_core.compiled``).

Everything is batched over splats (and over the K ≤ 3 views); no Python loop touches splats.
Input checks and the reported objective are float64; the solve runs in ``config.precision``
(float32 by default: the solver streams [K, n]-sized temporaries through memory, and halving
their size makes it ~1.45x faster on CPU at unchanged replay accuracy). Results come back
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
from g2sr_core.compiled import Kernels
from g2sr_core.lm_kernels import dot3, lm_iteration, normal_equations, sum_terms
from g2sr_core.types import Camera, Surfels, integer_settings_problem, put_rows, take_rows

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

    def validate(self) -> None:
        """ValueError naming the first setting out of its range."""
        problem = integer_settings_problem(self)
        if problem is not None:
            raise ValueError(problem)
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {sorted(PRECISIONS)}, got {self.precision!r}")
        if not self.max_iters >= 1:
            raise ValueError(f"max_iters must be >= 1, got {self.max_iters}")
        if not 0 <= self.min_parallax_deg < 90:
            raise ValueError(f"min_parallax_deg must be in [0, 90), got {self.min_parallax_deg}")
        if not 0 <= self.straggler_fraction < 1:
            raise ValueError(f"straggler_fraction must be in [0, 1), got {self.straggler_fraction}")
        if not self.max_stretch >= 1:
            raise ValueError(f"max_stretch must be >= 1, got {self.max_stretch}")
        for name in ("step_size", "damping", "max_objective", "max_damping", "min_depth"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("ftol", "cost_tol", "min_cov_det_ratio"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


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


def _normalize(v: Tensor) -> Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(_tiny(v))


def _finite(t: Tensor, trailing: int = 1) -> Tensor:
    """isfinite of every entry of the last ``trailing`` (small) dims: [..., *small] -> [...]. One AND per
    component: compiled with dynamic shapes, ``.all(-1)`` over a tiny trailing dim becomes a masked
    vector loop per splat (alone 15x slower; ``finish_problem`` 2.16 -> 1.82 ms on a demo window)."""
    flat = t.flatten(t.ndim - trailing)
    out = torch.isfinite(flat[..., 0])
    for i in range(1, flat.shape[-1]):
        out = out & torch.isfinite(flat[..., i])
    return out


def _first(mask: Tensor) -> Tensor:
    """One-hot of the first True along dim 0: mask [K, N] bool -> [K, N] bool (no True: all False)."""
    seen = torch.zeros_like(mask[0])
    out = []
    for k in range(mask.shape[0]):
        out.append(mask[k] & ~seen)
        seen = seen | mask[k]
    return torch.stack(out)


def _pick(onehot: Tensor, t: Tensor) -> Tensor:
    """The selected view's entry: onehot [K, N] bool, t [K, N, ...] -> [N, ...]."""
    return (onehot.to(t.dtype).view(onehot.shape + (1,) * (t.ndim - 2)) * t).sum(0)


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
    """Inhomogeneous DLT (X = (p, 1)) over the valid views, normal equations solved in closed form.

    xn [K, N, 2] normalised image coords, Rcw [K, 3, 3], tcw [K, 3], w [K, N] view weights,
    ok [N] splats with a well-posed system -> p [N, 3] (zeros where not ok), ok [N] (solved).
    In components (see ``_init_normals``): per view two rows x R_2 - R_0, y R_2 - R_1, weighted by w.
    """
    x, y = xn[..., 0], xn[..., 1]  # [K, N]
    Rc = [[Rcw[:, i, j, None] for j in range(3)] for i in range(3)]  # [K, 1]
    t = [tcw[:, i, None] for i in range(3)]
    rows = [[(x * Rc[2][j] - Rc[0][j]) * w for j in range(3)], [(y * Rc[2][j] - Rc[1][j]) * w for j in range(3)]]  # [K, N]
    rhs = [(x * t[2] - t[0]) * w, (y * t[2] - t[1]) * w]
    h = [[None] * 3 for _ in range(3)]
    for i in range(3):
        for j in range(i, 3):
            h[i][j] = h[j][i] = (rows[0][i] * rows[0][j] + rows[1][i] * rows[1][j]).sum(0)  # [N]
    g = [-(rows[0][i] * rhs[0] + rows[1][i] * rhs[1]).sum(0) for i in range(3)]
    # symmetric 3x3: p = adj(H) g / det(H); only a (numerically) singular H fails, as with an LU solve
    # (the parallax check has already rejected the ill-conditioned rays)
    adj = [[h[(j + 1) % 3][(i + 1) % 3] * h[(j + 2) % 3][(i + 2) % 3] - h[(j + 1) % 3][(i + 2) % 3] * h[(j + 2) % 3][(i + 1) % 3]
            for j in range(3)] for i in range(3)]
    det = h[0][0] * adj[0][0] + h[0][1] * adj[1][0] + h[0][2] * adj[2][0]
    scale = h[0][0].abs()
    for i, j in ((0, 1), (0, 2), (1, 1), (1, 2), (2, 2)):
        scale = torch.maximum(scale, h[i][j].abs())
    solvable = ok & (det.abs() > torch.finfo(det.dtype).eps ** 2 * scale ** 3)
    inv_det = 1.0 / torch.where(solvable, det, torch.ones_like(det))
    p = torch.stack([(adj[i][0] * g[0] + adj[i][1] * g[1] + adj[i][2] * g[2]) * inv_det for i in range(3)], -1)
    good = solvable & _finite(p)
    return torch.where(good[:, None], p, torch.zeros_like(p)), good


def _project_jacobians(X: Tensor, Rcw: Tensor, tcw: Tensor, f: Tensor) -> tuple[Tensor, Tensor]:
    """World Jacobians of the projection at X [N, 3] for every view -> Jw [K, N, 2, 3], z [K, N]."""
    Rc = [[Rcw[:, i, j, None] for j in range(3)] for i in range(3)]  # [K, 1]
    Xc = [X[:, j] for j in range(3)]
    xc = [dot3(Rc[i], Xc) + tcw[:, i, None] for i in range(3)]  # [K, N]
    z = xc[2]
    iz = 1.0 / torch.where(z.abs() < _tiny(z), torch.full_like(z, _tiny(z)), z)
    ax, ay = f[:, 0, None] * iz, f[:, 1, None] * iz
    u, v = xc[0] * iz, xc[1] * iz
    row0 = [ax * (Rc[0][j] - u * Rc[2][j]) for j in range(3)]
    row1 = [ay * (Rc[1][j] - v * Rc[2][j]) for j in range(3)]
    return torch.stack([torch.stack(row0, -1), torch.stack(row1, -1)], -2), z


# The initialisation below works on components: vectors and small matrices as Python lists of [N]
# tensors, as ``lm_kernels`` does. Compiled with dynamic shapes, a [N, 2, 3]-shaped product or sum
# becomes a masked vector loop over its tiny trailing dims for every splat; in components each step is a
# plain loop over the splats (normals + in-plane frame 14.3 -> 2.4 ms on a 2-view demo window, measured in session 19).

def _unit3(v: list) -> list:
    """v / |v| of a 3-vector of [N] tensors (|v| clamped to the dtype's tiny, as ``_normalize``)."""
    inv = 1.0 / dot3(v, v).sqrt().clamp_min(_tiny(v[0]))
    return [x * inv for x in v]


def _cross3(a: list, b: list) -> list:
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _init_normals(Jw: Tensor, A: Tensor, w: Tensor, view_dir: Tensor) -> Tensor:
    """Surface normals from the affine maps (DESIGN.md): rows of D = A_k A_l⁻¹ J_l − J_k are
    parallel to n. Jw [K, N, 2, 3], A [K, N, 2, 2], w [K, N] view weights, view_dir [N, 3] unit
    vector from the mean toward the reference camera -> n [N, 3], oriented toward that camera."""
    K = Jw.shape[0]
    J = [[[Jw[k, :, r, j] for j in range(3)] for r in range(2)] for k in range(K)]  # J[k][row][col]: [N]
    a = [[[A[k, :, r, c] for c in range(2)] for r in range(2)] for k in range(K)]
    rows = []  # the rows of D (3-vectors), weighted by their views
    for l, k in combinations(range(K), 2):  # at most 3 view pairs
        al, ak = a[l], a[k]
        det = al[0][0] * al[1][1] - al[0][1] * al[1][0]
        inv = [[al[1][1] / det, -al[0][1] / det], [-al[1][0] / det, al[0][0] / det]]  # A_l⁻¹
        P = [[ak[r][0] * inv[0][c] + ak[r][1] * inv[1][c] for c in range(2)] for r in range(2)]  # A_k A_l⁻¹
        wlk = w[l] * w[k]
        for r in range(2):
            rows.append([(P[r][0] * J[l][0][j] + P[r][1] * J[l][1][j] - J[k][r][j]) * wlk for j in range(3)])
    # M = DᵀD (symmetric), ideally rank 1: power iteration converges in a few steps
    M = [[None] * 3 for _ in range(3)]
    for i in range(3):
        for j in range(i, 3):
            M[i][j] = M[j][i] = sum_terms([d[i] * d[j] for d in rows])
    start, best = rows[0], sum_terms([x * x for x in rows[0]])  # start at the largest row
    for d in rows[1:]:
        norm = sum_terms([x * x for x in d])
        larger = norm > best
        start, best = [torch.where(larger, x, y) for x, y in zip(d, start)], torch.where(larger, norm, best)
    v = _unit3(start)
    for _ in range(4):
        v = _unit3([dot3(M[i], v) for i in range(3)])
    vd = [view_dir[:, j] for j in range(3)]
    degenerate = ~(dot3(v, v).sqrt() > 0.5)
    v = [torch.where(degenerate, y, x) for x, y in zip(v, vd)]
    flip = dot3(v, vd) < 0
    return torch.stack([torch.where(flip, -x, x) for x in v], -1)


def _init_inplane(n: Tensor, J_ref: Tensor, S_ref: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Back-project the reference splat onto the tangent plane: B = J_r [t1 t2], C = B⁻¹ S B⁻ᵀ,
    eigen-decompose C (closed form). n [N, 3], J_ref [N, 2, 3], S_ref [N, 2, 2] ->
    R [N, 3, 3] = [t_u t_v n], log-scales [N, 2], ok [N] (plane not seen edge-on)."""
    nv = [n[:, j] for j in range(3)]
    use_x = nv[0].abs() < 0.9  # the helper axis: e_x unless n is close to it, else e_y
    one, zero = torch.ones_like(nv[0]), torch.zeros_like(nv[0])
    t1 = _unit3(_cross3(nv, [torch.where(use_x, one, zero), torch.where(use_x, zero, one), zero]))
    t2 = _cross3(nv, t1)
    J = [[J_ref[:, r, j] for j in range(3)] for r in range(2)]
    B = [[dot3(J[r], t) for t in (t1, t2)] for r in range(2)]  # [2][2]
    dB = B[0][0] * B[1][1] - B[0][1] * B[1][0]
    ok = dB.abs() > 1e-9 * (B[0][0] * B[0][0] + B[0][1] * B[0][1] + B[1][0] * B[1][0] + B[1][1] * B[1][1])  # grazing views make B singular
    B = [[torch.where(ok, B[r][c], one if r == c else zero) for c in range(2)] for r in range(2)]
    dB = torch.where(ok, dB, one)
    Bi = [[B[1][1] / dB, -B[0][1] / dB], [-B[1][0] / dB, B[0][0] / dB]]
    S = [[S_ref[:, r, c] for c in range(2)] for r in range(2)]
    X = [[Bi[r][0] * S[0][c] + Bi[r][1] * S[1][c] for c in range(2)] for r in range(2)]  # B⁻¹ S
    C = [[X[r][0] * Bi[c][0] + X[r][1] * Bi[c][1] for c in range(2)] for r in range(2)]  # B⁻¹ S B⁻ᵀ
    p, q, r = C[0][0], 0.5 * (C[0][1] + C[1][0]), C[1][1]
    phi = 0.5 * torch.atan2(2 * q, p - r)
    mid, rad = 0.5 * (p + r), torch.sqrt((0.5 * (p - r)) ** 2 + q * q)
    lam1, lam2 = mid + rad, mid - rad
    cp, sp = torch.cos(phi), torch.sin(phi)
    tu = [cp * x + sp * y for x, y in zip(t1, t2)]
    tv = [-sp * x + cp * y for x, y in zip(t1, t2)]  # = n x t_u, so [t_u t_v n] is a rotation
    R = torch.stack([torch.stack(tu, -1), torch.stack(tv, -1), n], -1)
    lam1 = lam1.clamp_min(_tiny(lam1))
    log_s = 0.5 * torch.log(torch.stack([lam1, lam2.clamp_min(1e-12 * lam1)], -1))
    ok = ok & _finite(log_s)
    return R, torch.where(ok[:, None], log_s, torch.zeros_like(log_s)), ok


def _whitening(S: Tensor) -> Tensor:
    """Closed-form W = L⁻¹ with S = L Lᵀ: S [..., 2, 2] (positive definite) -> (w00, w10, w11) [..., 3]."""
    l00 = S[..., 0, 0].clamp_min(_tiny(S)).sqrt()
    l10 = S[..., 1, 0] / l00
    l11 = (S[..., 1, 1] - l10 * l10).clamp_min(_tiny(S)).sqrt()
    return torch.stack([1 / l00, -l10 / (l00 * l11), 1 / l11], -1)


def _parallax_ok(vis: Tensor, dirs: list, cos_par: float) -> Tensor:
    """vis [K, N], unit dirs (3 components [K, N]) -> [N]: some pair of used views wider than the minimum parallax."""
    wide = torch.zeros_like(vis[0])
    for l, k in combinations(range(vis.shape[0]), 2):
        wide = wide | (vis[l] & vis[k] & (dot3([d[l] for d in dirs], [d[k] for d in dirs]) < cos_par))
    return wide


def setup_problem(means2d: Tensor, covs2d: Tensor, affines: Tensor, valid: Tensor, colors: Tensor, opacities: Tensor,
                  Rcw: Tensor, tcw: Tensor, f: Tensor, c: Tensor, centres: Tensor,
                  min_cov_det_ratio: float, cos_par: float, min_depth: float):
    """Input checks (float64) and initialisation (the cameras' dtype) of every splat; one kernel.

    means2d [K, N, 2], covs2d, affines [K, N, 2, 2], valid [K, N], colors [N, 3], opacities [N];
    cameras in the solve frame as ``_camera_stack`` -> ok [N] (can still be valid), vis [K, N]
    (views used), the LM's observations obs [5, K, N] = (m0, m1, w00, w10, w11) and S3 [K, N, 3]
    = (S00, S11, S01), the initial mu [N, 3], R [N, 3, 3], log_s [N, 2], the reference view ref
    [K, N] (one-hot: first used view) and s_ref [N] (trace of its observed covariance).
    """
    dt = Rcw.dtype
    eye2 = torch.eye(2, dtype=_F64, device=means2d.device)
    m = means2d.to(_F64)
    S = covs2d.to(_F64)
    A = affines.to(_F64)
    vis = valid
    finite = _finite(m) & _finite(S, 2) & _finite(A, 2)
    S = 0.5 * (S + S.transpose(-1, -2))
    s00, s11, detS = S[..., 0, 0], S[..., 1, 1], _det2(S)
    pd = (s00 > 0) & (s11 > 0) & (detS > min_cov_det_ratio * (0.5 * (s00 + s11)) ** 2)
    affine_ok = _det2(A).abs() > 1e-12
    ok = ~(vis & ~(finite & pd & affine_ok)).any(0)
    ok = ok & _finite(colors) & torch.isfinite(opacities)
    vis = vis & ok
    # sanitise unused views so no NaN can leak into the batch
    m = torch.where(vis[..., None], m, torch.zeros_like(m)).to(dt)
    S = torch.where(vis[..., None, None], S, eye2).to(dt)
    A = torch.where(vis[..., None, None], A, eye2).to(dt)
    ok = ok & (vis.sum(0) >= 2)
    vis = vis & ok
    w = vis.to(dt)  # [K, N]

    # observed rays: near-parallel rays (incl. zero baseline with equal pixels) are ill-posed
    xn = (m - c[:, None]) / f[:, None]  # [K, N, 2] normalised coordinates
    x, y = xn[..., 0], xn[..., 1]
    rays = _unit3([Rcw[:, 0, j, None] * x + Rcw[:, 1, j, None] * y + Rcw[:, 2, j, None] for j in range(3)])  # world, [K, N] each
    ok = ok & _parallax_ok(vis, rays, cos_par)

    # initialisation: DLT mean, affine normal, back-projected in-plane frame
    mu, ok = _dlt(xn, Rcw, tcw, w * ok, ok)
    Jw, z0 = _project_jacobians(mu, Rcw, tcw, f)
    ok = ok & ~(vis & ~(z0 > min_depth)).any(0)
    ref = _first(vis)  # view 0 unless it was dropped
    S_ref = _pick(ref, S)
    n = _init_normals(Jw, A, w * ok, _normalize(_pick(ref, centres[:, None].expand(-1, mu.shape[0], -1)) - mu))
    R, log_s, ok_plane = _init_inplane(n, _pick(ref, Jw), S_ref)
    ok = ok & ok_plane
    vis = vis & ok
    obs = torch.cat([m, _whitening(S)], -1).permute(2, 0, 1).contiguous()  # [5, K, N]
    S3 = torch.stack([S[..., 0, 0], S[..., 1, 1], S[..., 0, 1]], -1)  # [K, N, 3]
    return ok, vis, obs, S3, mu, R, log_s, ref, S_ref[:, 0, 0] + S_ref[:, 1, 1]


def _levenberg_marquardt(kernels: Kernels, obs: Tensor, usedf: Tensor, cams: tuple, mu: Tensor, R: Tensor,
                         log_s: Tensor, active: Tensor, cfg: TriangulationConfig):
    """Damped Gauss–Newton with a per-splat accept/reject and lambda. Splats that have converged
    leave the working set, so late iterations only pay for the stragglers. The per-splat maths and
    the accept/reject are the kernels of ``g2sr_core.lm_kernels`` (compiled when configured).

    obs [5, K, N], usedf [K, N], cams (Rcw, tcw, f, c); mu [N, 3], R [N, 3, 3], log_s [N, 2],
    active [N] -> refined (mu, R, log_s), converged [N], and at the returned state: z [N, K],
    uv [N, K, 2], Ŝ [N, K, 3] as (00, 11, 01).
    """
    dev = mu.device
    N, K = mu.shape[0], usedf.shape[0]
    mu, R, log_s = mu.clone(), R.clone(), log_s.clone()
    converged = torch.zeros_like(active)
    z, uv, S_hat = (torch.zeros(N, K, *d, dtype=mu.dtype, device=dev) for d in ((), (2,), (3,)))
    idx = active.nonzero()[:, 0]
    v_obs, v_used = obs[..., idx], usedf[:, idx]
    state = (take_rows(mu, idx), take_rows(R, idx), take_rows(log_s, idx))
    H, g, cost, w_z, w_uv, w_Sh = kernels.run(normal_equations, idx.numel(), v_obs, v_used, *cams, *state)
    lam = torch.full_like(cost, cfg.damping)
    # below ~1e3 ulp² the surrogate cost is rounding noise (float32: ~1e-11): trial steps would only chase it
    cost_tol = max(cfg.cost_tol, 1e3 * torch.finfo(mu.dtype).eps ** 2)
    act = ~(cost < cost_tol)
    conv = ~act
    # the working set's state, in lm_iteration's layout: (mu, R, log_s, H, g, cost, lam, z, uv, Ŝ, act, conv)
    state = state + (H, g, cost, lam, w_z, w_uv, w_Sh, act, conv)
    limits = (cfg.step_size, cfg.damping, cfg.ftol, cost_tol, cfg.max_damping, cfg.min_depth)

    def write_back(st):
        for dst, src in zip((mu, R, log_s, z, uv, S_hat, converged), (st[0], st[1], st[2], st[7], st[8], st[9], st[11])):
            put_rows(dst, idx, src)

    n_stragglers = int(cfg.straggler_fraction * idx.numel())
    moving = int(act.sum())
    for _ in range(cfg.max_iters):
        if moving == 0:
            break
        state = kernels.run(lm_iteration, idx.numel(), v_obs, v_used, *cams, *state, *limits)
        act, conv = state[10], state[11]
        moving = int(act.sum())
        if moving <= n_stragglers:  # the last few keep their current (improved, still descending) estimate
            state = state[:10] + (torch.zeros_like(act), conv | act)
            break
        if moving < 0.9 * idx.numel():  # shrink the working set to the splats still moving
            write_back(state)
            keep = act.nonzero()[:, 0]
            idx, v_obs, v_used = take_rows(idx, keep), v_obs[..., keep], v_used[:, keep]
            state = tuple(take_rows(t, keep) for t in state)
    write_back(state)
    return mu, R, log_s, converged, z, uv, S_hat


def _hellinger2(mu_a: list, S_a: list, mu_b: list, S_b: list) -> Tensor:
    """Squared Hellinger distance between 2D Gaussians in components: means (u, v) and covariances
    (00, 11, 01), lists of [...] tensors -> [...]."""
    det = lambda S: S[0] * S[1] - S[2] * S[2]  # noqa: E731
    Sm = [0.5 * (x + y) for x, y in zip(S_a, S_b)]
    d0, d1 = mu_a[0] - mu_b[0], mu_a[1] - mu_b[1]
    quad = (d0 * d0 * Sm[1] - 2 * d0 * d1 * Sm[2] + d1 * d1 * Sm[0]) / det(Sm)
    bc = (det(S_a).clamp_min(0) * det(S_b).clamp_min(0)).sqrt().sqrt() / det(Sm).sqrt() * torch.exp(-quad / 8)
    return 1 - bc


def finish_problem(ok: Tensor, vis: Tensor, obs: Tensor, S3: Tensor, ref: Tensor, s_ref: Tensor,
                   mu: Tensor, R: Tensor, log_s: Tensor, converged: Tensor, z: Tensor, uv: Tensor, S_hat: Tensor,
                   f: Tensor, centres: Tensor, origin: Tensor, colors: Tensor, opacities: Tensor,
                   max_objective: float, max_stretch: float, min_depth: float, cos_par: float):
    """Exact objective, final validity and the output rows; one kernel, in components as the set-up.

    ``setup_problem``'s outputs, the LM's (z [N, K], uv [N, K, 2], Ŝ [N, K, 3]), f [K, 2] and
    centres [K, 3] of the solve frame, whose world position is origin [3] (float64) -> means [N, 3]
    (float64, world), quats [N, 4], scales [N, 2], colors [N, 3], opacities [N], valid [N],
    objective [N]; invalid rows zero with quaternion (1, 0, 0, 0).
    """
    K = vis.shape[0]
    f64 = lambda t: t.to(_F64)  # noqa: E731
    objective = sum_terms([
        _hellinger2([f64(uv[:, k, i]) for i in range(2)], [f64(S_hat[:, k, i]) for i in range(3)],
                    [f64(obs[i, k]) for i in range(2)], [f64(S3[k, :, i]) for i in range(3)]) * vis[k]
        for k in range(K)])  # [N]
    m = [mu[:, j] for j in range(3)]
    point_rays = [_unit3([m[j] - centres[k, j] for j in range(3)]) for k in range(K)]  # K x 3 x [N]
    refk = [ref[k].to(mu.dtype) for k in range(K)]
    z_ref = sum_terms([refk[k] * z[:, k] for k in range(K)])  # [N]
    f_ref = sum_terms([refk[k] * (f[k, 0] * f[k, 1]).sqrt() for k in range(K)])  # [N] geometric-mean focal length
    fronto = z_ref * s_ref.clamp_min(0).sqrt() / f_ref  # [N] metres: the splat's extent back-projected face-on (trace >= largest eigenvalue)
    s_u, s_v = torch.exp(log_s[:, 0]), torch.exp(log_s[:, 1])  # [N]
    in_front = ok
    for k in range(K):
        in_front = in_front & ~(vis[k] & ~(z[:, k] > min_depth))
    valid = (
        in_front
        & converged
        & (objective <= max_objective)
        & (torch.maximum(s_u, s_v) <= max_stretch * fronto)
        & _parallax_ok(vis, [[point_rays[k][j] for k in range(K)] for j in range(3)], cos_par)
        & _finite(mu)
        & _finite(log_s)
        & torch.isfinite(objective)
    )
    q = rotmat_to_quat(R)  # [N, 4]
    zero = lambda t: torch.where(valid, t, 0.0)  # noqa: E731  [N] -> [N]
    rows = lambda cols: torch.stack([zero(c) for c in cols], -1)  # noqa: E731
    quats = torch.stack([torch.where(valid, q[:, 0], 1.0)] + [zero(q[:, i]) for i in range(1, 4)], -1)
    return (rows([f64(m[j]) + origin[j] for j in range(3)]), quats, rows([s_u, s_v]), rows([f64(colors[:, i]) for i in range(3)]),
            zero(f64(opacities)), valid, zero(objective))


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
    Raises ValueError only for inconsistent shapes, K not in {2, 3} or a config setting out of range.
    """
    _check_shapes(cameras, means2d, covs2d, affines, valid, colors, opacities)
    config.validate()
    dt = PRECISIONS[config.precision]
    dev, out_dtype = means2d.device, means2d.dtype if means2d.is_floating_point() else torch.float32
    kernels = Kernels(config.compile_kernels)
    # Solve around the cameras' mean centre: float32 keeps its precision wherever the map frame's
    # origin is (UTM-sized world coordinates would otherwise cost the solver its mantissa).
    origin = torch.stack([cam.T_world_cam[:3, 3].to(device=dev, dtype=_F64) for cam in cameras]).mean(0)  # [3]
    Rcw, tcw, f, c, centres = _camera_stack(cameras, dev, dt, origin)
    cos_par = math.cos(math.radians(config.min_parallax_deg))
    colors, opacities = colors.to(dev), opacities.to(dev)
    ok, vis, obs, S3, mu, R, log_s, ref, s_ref = kernels.run(
        setup_problem, means2d.shape[1], means2d, covs2d.to(dev), affines.to(dev), valid.to(dev, torch.bool), colors,
        opacities, Rcw, tcw, f, c, centres, config.min_cov_det_ratio, cos_par, config.min_depth)
    usedf = vis.to(dt)
    mu, R, log_s, converged, z, uv, S_hat = _levenberg_marquardt(kernels, obs, usedf, (Rcw, tcw, f, c), mu, R, log_s, ok, config)
    means, quats, scales, colors, opacities, valid_out, objective = kernels.run(
        finish_problem, means2d.shape[1], ok, vis, obs, S3, ref, s_ref, mu, R, log_s, converged, z, uv, S_hat, f, centres,
        origin, colors, opacities, config.max_objective, config.max_stretch, config.min_depth, cos_par)
    cast = lambda t: t.to(out_dtype)  # noqa: E731
    return Surfels(means=cast(means), quats=cast(quats), scales=cast(scales), colors=cast(colors),
                   opacities=cast(opacities), valid=valid_out, residual=cast(objective))
