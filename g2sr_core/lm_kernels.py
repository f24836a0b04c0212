"""Per-splat kernels of the triangulation's Levenberg–Marquardt loop (``g2sr_core.triangulate``).

Each kernel is elementwise over the splats: per-view quantities are ``[K, n]`` tensors, vectors and
matrices are Python lists of them, so the whole residual, Jacobian, normal-equation and damped
Cholesky solve is one straight-line tensor program, which ``g2sr_core.compiled`` fuses with
torch.compile into a few loops over the splats (on CPU the loop body is the ~2k flops of one splat).
Eager, the same code is only ~25 % slower than a hand-batched version, so it is also the fallback.

Residual (DESIGN.md, "Backend"; derivation in ``triangulate``'s docstring): per view a 5-vector
``(W Δ / √8, (E₀₀, E₁₁, √2 E₀₁) / 4)`` with ``W = L⁻¹``, ``S̄ = L Lᵀ``, ``E = N Nᵀ − I``,
``N = W J R_cw R diag(s_u, s_v, ε)``. Parameters (8): mean, rotation increment ``R <- R Exp(δ)``,
log-scales.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from g2sr_core.geometry import SURFEL_EPS_RATIO

_INV_SQRT8 = 1.0 / math.sqrt(8.0)


def dot3(x: list, y: list) -> Tensor:
    return x[0] * y[0] + x[1] * y[1] + x[2] * y[2]


def sum_terms(terms: list) -> Tensor:
    out = terms[0]
    for t in terms[1:]:
        out = out + t
    return out


def normal_equations(obs: Tensor, usedf: Tensor, Rcw: Tensor, tcw: Tensor, f: Tensor, c: Tensor,
                     mu: Tensor, R: Tensor, log_s: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Gauss–Newton system of every splat at its current estimate.

    obs [5, K, n] observed (m0, m1, w00, w10, w11); usedf [K, n] 1/0 view weights; Rcw [K, 3, 3],
    tcw [K, 3], f [K, 2], c [K, 2]; mu [n, 3], R [n, 3, 3], log_s [n, 2] ->
    H [n, 8, 8] = JᵀJ, g [n, 8] = Jᵀr, cost [n] = |r|², z [n, K], uv [n, K, 2], Ŝ [n, K, 3] as (00, 11, 01).
    """
    s = torch.exp(log_s)
    su, sv = s[:, 0], s[:, 1]
    ep = SURFEL_EPS_RATIO * torch.maximum(su, sv)  # same ε convention as geometry.project_surfels
    s3 = [su, sv, ep]
    Rc = [[Rcw[:, i, j, None] for j in range(3)] for i in range(3)]  # R_cw[i][j]: [K, 1]
    m = [mu[:, j] for j in range(3)]
    xc = [Rc[i][0] * m[0] + Rc[i][1] * m[1] + Rc[i][2] * m[2] + tcw[:, i, None] for i in range(3)]  # [K, n]
    z = xc[2]
    tiny = torch.finfo(mu.dtype).tiny
    iz = 1.0 / torch.where(z.abs() < tiny, torch.full_like(z, tiny), z)
    xi, yi = xc[0] * iz, xc[1] * iz
    fx, fy = f[:, 0, None], f[:, 1, None]
    u_hat, v_hat = fx * xi + c[:, 0, None], fy * yi + c[:, 1, None]
    # P[i][a] = (R_cw R)_ia s_a, then M = J P (rows M0, M1) and N = W M
    Rn = [[R[:, j, a] for a in range(3)] for j in range(3)]
    P = [[(Rc[i][0] * Rn[0][a] + Rc[i][1] * Rn[1][a] + Rc[i][2] * Rn[2][a]) * s3[a] for a in range(3)] for i in range(3)]
    a_, b_ = fx * iz, fy * iz
    Q = P[2]
    M0 = [a_ * (P[0][k] - xi * Q[k]) for k in range(3)]
    M1 = [b_ * (P[1][k] - yi * Q[k]) for k in range(3)]
    m0, m1, w00, w10, w11 = obs[0], obs[1], obs[2], obs[3], obs[4]
    N0 = [w00 * M0[k] for k in range(3)]
    N1 = [w10 * M0[k] + w11 * M1[k] for k in range(3)]
    cm, cc = usedf * _INV_SQRT8, 0.25 * usedf  # row weights: d_H² ≈ |W Δ|²/8 + |E|²_F/16
    cx = math.sqrt(2.0) * cc
    du, dv = u_hat - m0, v_hat - m1
    cmw00, cmw10, cmw11 = cm * w00, cm * w10, cm * w11
    r = [cmw00 * du, cmw10 * du + cmw11 * dv, cc * (dot3(N0, N0) - 1), cc * (dot3(N1, N1) - 1), cx * dot3(N0, N1)]

    # Jacobian rows over the 8 columns (None = structurally zero)
    J0 = [a_ * (Rc[0][j] - xi * Rc[2][j]) for j in range(3)]
    J1 = [b_ * (Rc[1][j] - yi * Rc[2][j]) for j in range(3)]
    row_m0 = [cmw00 * J0[j] for j in range(3)] + [None] * 5
    row_m1 = [cmw10 * J0[j] + cmw11 * J1[j] for j in range(3)] + [None] * 5
    # E wrt the camera-frame mean (J depends on x_c), then chained through x_c = R_cw μ
    al0, al1 = dot3(N0, Q), dot3(N1, Q)
    b00, b01, b10, b11 = dot3(N0, M0), dot3(N0, M1), dot3(N1, M0), dot3(N1, M1)
    ai, bi = a_ * iz, b_ * iz
    p00x, p00z = -ai * al0, -iz * b00 + xi * ai * al0
    p01y, p01z = -bi * al0, -iz * b01 + yi * bi * al0
    p10x, p10z = -ai * al1, -iz * b10 + xi * ai * al1
    p11y, p11z = -bi * al1, -iz * b11 + yi * bi * al1
    c0, c1, c2 = 2 * cc * w00, 2 * cc * w10, 2 * cc * w11
    e0, e1, e2 = cx * w00, cx * w10, cx * w11
    dxc = [
        [c0 * p00x, None, c0 * p00z],  # dE00 / dx_c
        [c1 * p10x, c2 * p11y, c1 * p10z + c2 * p11z],  # dE11 / dx_c
        [e0 * p10x + e1 * p00x, e2 * p01y, e0 * p10z + e1 * p00z + e2 * p01z],  # dE01 / dx_c
    ]
    mean_cols = [[sum_terms([d[j] * Rc[j][i] for j in range(3) if d[j] is not None]) for i in range(3)] for d in dxc]
    # rotation: dE/dδ_i = c_i (g_a g_bᵀ + g_b g_aᵀ), g = columns of N; log-scales: dE/dℓ_i = 2 g_i g_iᵀ
    ia, ib = [2, 2, 1, 0, 1], [1, 0, 0, 0, 1]
    coef = [(sv * sv - ep * ep) / (sv * ep), (ep * ep - su * su) / (ep * su), (su * su - sv * sv) / (su * sv), None, None]
    shape_cols: list[list[Tensor]] = [[], [], []]
    for q in range(5):
        X0, X1, Y0, Y1 = N0[ia[q]], N1[ia[q]], N0[ib[q]], N1[ib[q]]
        if coef[q] is not None:
            X0, X1 = X0 * coef[q], X1 * coef[q]
        shape_cols[0].append(2 * cc * X0 * Y0)
        shape_cols[1].append(2 * cc * X1 * Y1)
        shape_cols[2].append(cx * (X0 * Y1 + X1 * Y0))
    rows = [row_m0, row_m1] + [mean_cols[e] + shape_cols[e] for e in range(3)]

    Hu = {}
    for i in range(8):
        for j in range(i, 8):
            terms = [row[i] * row[j] for row in rows if row[i] is not None and row[j] is not None]
            Hu[i, j] = sum_terms(terms).sum(0)  # over views: [n]
    H = torch.stack([torch.stack([Hu[min(i, j), max(i, j)] for j in range(8)], -1) for i in range(8)], -2)
    g = torch.stack([sum_terms([row[i] * rr for row, rr in zip(rows, r) if row[i] is not None]).sum(0) for i in range(8)], -1)
    cost = sum_terms([rr * rr for rr in r]).sum(0)
    S_hat = torch.stack([dot3(M0, M0).T, dot3(M1, M1).T, dot3(M0, M1).T], -1)
    # z contiguous like lm_iteration's own z: a transposed view would compile lm_iteration twice (strides are guarded)
    return H, g, cost, z.T.contiguous(), torch.stack([u_hat.T, v_hat.T], -1), S_hat


def damped_solve(H: Tensor, g: Tensor, lam: Tensor) -> tuple[Tensor, Tensor]:
    """LM step: (H + λ diag(H)) x = −g by an unrolled Cholesky. H [n, 8, 8], g [n, 8], lam [n] ->
    x [n, 8] (zeros where not solved), ok [n]. Zero diagonal entries (isotropic splats have no
    in-plane rotation) are floored at 1e-9 of the largest so the damping keeps the system definite."""
    tiny = torch.finfo(H.dtype).tiny
    d = [H[:, i, i] for i in range(8)]
    dmax = d[0]
    for di in d[1:]:
        dmax = torch.maximum(dmax, di)
    d = [torch.maximum(di, 1e-9 * dmax + tiny) for di in d]
    L: dict[tuple[int, int], Tensor] = {}
    inv = []
    ok = torch.ones_like(lam, dtype=torch.bool)
    for j in range(8):
        s = H[:, j, j] + lam * d[j]
        for k in range(j):
            s = s - L[j, k] * L[j, k]
        ok = ok & (s > 0)
        inv.append(torch.rsqrt(s.clamp_min(tiny)))
        for i in range(j + 1, 8):
            a = H[:, i, j]
            for k in range(j):
                a = a - L[i, k] * L[j, k]
            L[i, j] = a * inv[j]
    y = []
    for i in range(8):
        a = -g[:, i]
        for k in range(i):
            a = a - L[i, k] * y[k]
        y.append(a * inv[i])
    x: list = [None] * 8
    for i in reversed(range(8)):
        a = y[i]
        for k in range(i + 1, 8):
            a = a - L[k, i] * x[k]
        x[i] = a * inv[i]
    step = torch.stack(x, -1)
    ok = ok & torch.isfinite(step).all(-1)
    return torch.where(ok[:, None], step, torch.zeros_like(step)), ok


def _rotate_by_exp(R: Tensor, w: Tensor) -> Tensor:
    """R Exp(w) with Rodrigues' formula (Taylor terms near zero): R [n, 3, 3], w [n, 3] -> [n, 3, 3]."""
    wx, wy, wz = w[:, 0], w[:, 1], w[:, 2]
    t2 = wx * wx + wy * wy + wz * wz
    th = t2.sqrt()
    small = t2 < 1e-8
    a = torch.where(small, 1 - t2 / 6, torch.sin(th) / th.clamp_min(1e-12))
    b = torch.where(small, 0.5 - t2 / 24, (1 - torch.cos(th)) / t2.clamp_min(1e-24))
    W = [[None, -wz, wy], [wz, None, -wx], [-wy, wx, None]]
    E = [[(1.0 if i == j else 0.0)
          + (a * W[i][j] if W[i][j] is not None else 0.0)
          + b * sum_terms([W[i][k] * W[k][j] for k in range(3) if W[i][k] is not None and W[k][j] is not None])
          for j in range(3)] for i in range(3)]
    return torch.stack([torch.stack([sum_terms([R[:, i, k] * E[k][j] for k in range(3)]) for j in range(3)], -1)
                        for i in range(3)], -2)


def trial(obs: Tensor, usedf: Tensor, Rcw: Tensor, tcw: Tensor, f: Tensor, c: Tensor, mu: Tensor, R: Tensor,
          log_s: Tensor, H: Tensor, g: Tensor, lam: Tensor, step_size: float):
    """One LM trial: the damped step and the normal equations at the moved estimate.

    Arguments as ``normal_equations`` plus the current H [n, 8, 8], g [n, 8], lam [n] ->
    step [n, 8], solved [n], mu_t [n, 3], R_t [n, 3, 3], log_s_t [n, 2], then H, g, cost, z, uv, Ŝ
    at the trial (see ``normal_equations``)."""
    step, solved = damped_solve(H, g, lam)
    step = step * step_size
    mu_t, R_t, ls_t = mu + step[:, :3], _rotate_by_exp(R, step[:, 3:6]), log_s + step[:, 6:]
    return (step, solved, mu_t, R_t, ls_t) + normal_equations(obs, usedf, Rcw, tcw, f, c, mu_t, R_t, ls_t)


def lm_iteration(obs: Tensor, usedf: Tensor, Rcw: Tensor, tcw: Tensor, f: Tensor, c: Tensor,
                 mu: Tensor, R: Tensor, log_s: Tensor, H: Tensor, g: Tensor, cost: Tensor, lam: Tensor,
                 z: Tensor, uv: Tensor, S_hat: Tensor, act: Tensor, conv: Tensor,
                 step_size: float, damping: float, ftol: float, cost_tol: float, max_damping: float, min_depth: float):
    """One Levenberg–Marquardt iteration of every splat: the trial step, its acceptance and lambda.

    The state is (mu, R, log_s, H, g, cost, lam, z, uv, Ŝ) as ``normal_equations`` returns them,
    plus act [n] (still iterating) and conv [n] (converged) -> the next state, same layout. A splat
    stops when its predicted gain near the Gauss–Newton regime (λ at its initial value) or its
    achieved gain falls below ftol of the cost, its cost below cost_tol, or λ beyond max_damping.
    A trial is accepted when it lowers the cost and keeps the mean in front of every used camera.
    """
    step, solved, mu_t, R_t, ls_t, H_t, g_t, cost_t, z_t, uv_t, Sh_t = trial(
        obs, usedf, Rcw, tcw, f, c, mu, R, log_s, H, g, lam, step_size)
    solved = solved & act
    flat = solved & (lam <= damping) & (-(g * step).sum(-1) <= ftol * cost)  # converged: no trial taken
    conv, act = conv | flat, act & ~flat
    in_front = ~((usedf.T > 0) & ~(z_t > min_depth)).any(1)
    accept = act & solved & in_front & torch.isfinite(cost_t) & (cost_t < cost)
    small = accept & ((cost - cost_t) <= ftol * cost)
    a1, a2 = accept[:, None], accept[:, None, None]
    mu, R, log_s = torch.where(a1, mu_t, mu), torch.where(a2, R_t, R), torch.where(a1, ls_t, log_s)
    z, uv, S_hat = torch.where(a1, z_t, z), torch.where(a2, uv_t, uv), torch.where(a2, Sh_t, S_hat)
    H, g, cost = torch.where(a2, H_t, H), torch.where(a1, g_t, g), torch.where(accept, cost_t, cost)
    lam = torch.where(accept, (lam * (1 / 3)).clamp_min(1e-12), lam * 8)
    done = act & (small | (cost < cost_tol) | (lam > max_damping))
    return mu, R, log_s, H, g, cost, lam, z, uv, S_hat, act & ~done, conv | done
