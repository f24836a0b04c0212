"""Surfel rasterizer: depth, colour and opacity of Gaussian surfels at any camera (DESIGN.md, "Rendering").

Footprint: the projected 2D Gaussian of ``geometry.project_surfels`` (EWA, the same affine model the
triangulation fits), dilated by a small pixel-space low-pass so edge-on surfels still cover a pixel.
Depth: where the pixel's ray meets the surfel's plane (2DGS), clamped to the depth range the surfel's
disc can span, so near-grazing planes cannot shoot to infinity.

Compositing is front-to-back and tile-based: surfels are sorted once by centre depth, each tile gets
the depth-ordered list of surfels whose pixel box touches it, and tiles with similar list lengths are
blended together as dense [tiles, slots, tile pixels] tensors (cumulative product of 1 - α over the
slots), in chunks of bounded size, by one compiled kernel per chunk (``_blend``, g2sr_core.compiled).
Transmittance carries across slot chunks, so the result is exact. The per-surfel quantities the blend
reads come from one compiled kernel too (``_footprints``), and the output from the per-tile sums from a
third (``_finish``).
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import torch
from torch import Tensor

from g2sr_core.compiled import Kernels
from g2sr_core.geometry import project_surfels_with, quat_to_rotmat
from g2sr_core.types import Camera, Surfels, camera_problem


@dataclass
class RenderConfig:
    min_opacity: float = 0.5  # depth reported only where accumulated opacity >= this (and > 0)
    sigma_cutoff: float = 3.0  # footprint radius in std-devs
    near: float = 0.05  # surfels whose centre is nearer than this (metres, camera z) are dropped
    blur_px2: float = 0.3  # isotropic pixel-space variance added to every footprint (3DGS low-pass)
    max_alpha: float = 0.99  # alpha = min(opacity, max_alpha) exp(-q/2): one surfel never hides all behind it
    min_alpha: float = 1.0 / 255.0  # (surfel, pixel) pairs fainter than this are skipped
    tile: int = 8  # tile side in pixels: smaller tiles waste less on surfel boxes, larger ones batch better
    # (surfel slot, pixel) elements per dense batch on CPU: the compiled blend keeps no batch-sized
    # temporaries, so fewer, larger calls win (docs/performance-log.md, session 10); ~12 MB transient eagerly
    chunk_pairs: int = 524_288
    chunk_pairs_cuda: int = 4_194_304  # the same on CUDA, where fewer, larger kernels win
    group_pairs: int = 2_000_000  # (surfel, tile) pairs per depth-ordered surfel group: bounds memory
    compile_kernels: bool = True  # footprints, per-batch blend and output through torch.compile (g2sr_core.compiled)

    def validate(self) -> None:
        # written as "not (x > 0)" so that NaN fails too: a NaN cutoff or opacity rendered a blank image
        counts = (self.tile, self.chunk_pairs, self.chunk_pairs_cuda, self.group_pairs)
        if not all(isinstance(c, numbers.Integral) and not isinstance(c, bool) and c > 0 for c in counts):
            raise ValueError(f"RenderConfig needs integer tile, chunk_pairs(_cuda), group_pairs > 0; got {counts}")
        if not (math.isfinite(self.sigma_cutoff) and self.sigma_cutoff > 0):
            raise ValueError(f"RenderConfig needs a finite sigma_cutoff > 0, got {self.sigma_cutoff}")
        if not (0 < self.min_alpha <= self.max_alpha < 1):
            raise ValueError(f"RenderConfig needs 0 < min_alpha <= max_alpha < 1, got {self.min_alpha}, {self.max_alpha}")
        if not (0 <= self.min_opacity <= 1 and math.isfinite(self.near) and self.near >= 0
                and math.isfinite(self.blur_px2) and self.blur_px2 >= 0):
            raise ValueError(f"RenderConfig needs min_opacity in [0, 1] and finite near, blur_px2 >= 0; "
                             f"got {self.min_opacity}, {self.near}, {self.blur_px2}")


@dataclass
class RenderOutput:
    depth: Tensor  # [H, W] metres, NaN where opacity < min_opacity
    color: Tensor  # [H, W, 3] in [0, 1] (blend normalised by opacity where opacity>0, else 0)
    opacity: Tensor  # [H, W] accumulated opacity in [0, 1]


@dataclass
class _Projected:
    """Per-surfel quantities for the surfels that reach the image, sorted front to back."""

    params: Tensor  # [16, M + 1] packed fields per surfel (layout in _footprints); the last is a no-op padding surfel
    box: Tensor  # [M, 4] long: x0, y0, width, height of the clipped pixel box


def render_surfels(cam: Camera, surfels: Surfels, config: RenderConfig = RenderConfig()) -> RenderOutput:
    """Render ``surfels`` at ``cam``; CPU or CUDA, following the device and float dtype of ``surfels.means``."""
    problem = camera_problem(cam)
    if problem is not None:
        raise ValueError(f"render_surfels: {problem}")
    if surfels.means.dtype.is_floating_point and surfels.means.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"render_surfels: surfels must be float32 or float64, got {surfels.means.dtype}")
    config.validate()
    problem = surfels.shape_problem()
    if problem is not None:
        raise ValueError(f"render_surfels: {problem}")
    W, H = cam.width, cam.height
    device = surfels.means.device
    dtype = surfels.means.dtype if surfels.means.dtype.is_floating_point else torch.float32
    cam = cam.to(device=device, dtype=dtype)
    if surfels.valid is not None:
        surfels = surfels.select(surfels.valid.to(device=device, dtype=torch.bool))

    proj = _project(cam, surfels, config, dtype)
    if proj is None:
        return RenderOutput(torch.full((H, W), float("nan"), dtype=dtype, device=device),
                            torch.zeros(H, W, 3, dtype=dtype, device=device), torch.zeros(H, W, dtype=dtype, device=device))
    return RenderOutput(*_composite(proj, W, H, config))


def _finish(trans: Tensor, acc_depth: Tensor, acc_color: Tensor, min_opacity: float) -> tuple[Tensor, Tensor, Tensor]:
    """Transmittance [T, P], depth and colour sums [T, P], [T, P, 3] -> depth (NaN below min_opacity),
    colour normalised by opacity, opacity; one kernel."""
    opacity = (1.0 - trans).clamp(0.0, 1.0)
    has = opacity > 0
    denom = torch.where(has, opacity, torch.ones_like(opacity))
    color = torch.where(has[..., None], acc_color / denom[..., None], torch.zeros_like(acc_color)).clamp(0.0, 1.0)
    shown = has & (opacity >= min_opacity)
    depth = torch.where(shown, acc_depth / denom, torch.full_like(acc_depth, float("nan")))
    return depth, color, opacity


def _project(cam: Camera, surfels: Surfels, config: RenderConfig, dtype: torch.dtype) -> _Projected | None:
    """EWA-project, cull (behind camera, off-image, non-finite, transparent) and sort by centre depth."""
    if len(surfels) == 0:
        return None
    means = surfels.means.to(dtype)
    colors, opac = surfels.colors.to(device=means.device, dtype=dtype), surfels.opacities.to(device=means.device, dtype=dtype)
    bounds = torch.tensor([cam.width - 1, cam.height - 1], dtype=dtype, device=means.device)
    # one compiled loop over the surfels: eagerly, ~150 small batched ops (7 of a 2-view render's ~45 ms)
    fields, box, sort_key, keep = Kernels(config.compile_kernels).run(
        _footprints, len(surfels), means, surfels.quats.to(dtype), surfels.scales.to(dtype), colors, opac,
        cam.T_cam_world, cam.K, bounds, config.blur_px2, config.sigma_cutoff, config.near, config.max_alpha,
        math.log(config.min_alpha))
    kept = int(keep.sum())
    if kept == 0:
        return None
    order = torch.argsort(sort_key)[:kept]  # [M] front to back
    pad = torch.zeros_like(fields[:, :1])
    pad[6, 0], pad[11, 0], pad[12, 0] = float("inf"), 1.0, 1.0  # never passes the alpha threshold
    return _Projected(torch.cat([fields.index_select(1, order), pad], 1), box[order].long())


def _footprints(means: Tensor, quats: Tensor, scales: Tensor, colors: Tensor, opac: Tensor, Tcw: Tensor, K: Tensor,
                bounds: Tensor, blur_px2: float, sigma_cutoff: float, near: float, max_alpha: float, log_min_alpha: float):
    """Every surfel's footprint, plane and colour at one camera; one kernel.

    means [N, 3], quats [N, 4], scales [N, 2], colors [N, 3], opac [N]; camera Tcw [4, 4] (world to
    camera), K [3, 3], bounds [2] = (width - 1, height - 1) -> fields [16, N] (the packed layout below;
    field-major, so that a gather by slot table yields one contiguous [n, K] tensor per field),
    box [N, 4] = (x0, y0, width, height) of the clipped pixel box, sort_key [N] (centre depth; inf
    where culled), keep [N].
    """
    scales = scales.abs()
    mu2, S2, z, _ = project_surfels_with(Tcw, K, means, quats, scales)  # [N, 2], [N, 2, 2], [N]
    a = S2[:, 0, 0] + blur_px2
    b = S2[:, 0, 1]
    c = S2[:, 1, 1] + blur_px2
    det = a * c - b * b
    r = sigma_cutoff
    ru, rv = r * a.clamp_min(0).sqrt(), r * c.clamp_min(0).sqrt()  # exact half-extents of the cutoff ellipse
    x0 = torch.ceil(mu2[:, 0] - ru).clamp_min(0)
    x1 = torch.minimum(torch.floor(mu2[:, 0] + ru), bounds[0])
    y0 = torch.ceil(mu2[:, 1] - rv).clamp_min(0)
    y1 = torch.minimum(torch.floor(mu2[:, 1] + rv), bounds[1])
    finite = torch.isfinite(mu2).all(-1) & torch.isfinite(S2).flatten(1).all(-1) & torch.isfinite(colors).all(-1)
    keep = finite & (z > near) & (det > 0) & (x1 >= x0) & (y1 >= y0) & (opac > 0)

    # Plane through the mean with normal n, camera coordinates: the ray of pixel (u, v), (x, y, 1) z,
    # meets it at z = (n·p) / (n_x (u - cx)/fx + n_y (v - cy)/fy + n_z) = p3 / (p0 u + p1 v + p2).
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    R_cw = Tcw[:3, :3]
    n = quat_to_rotmat(quats)[:, :, 2] @ R_cw.T  # [N, 3]
    p = means @ R_cw.T + Tcw[:3, 3]  # [N, 3]
    n = n * torch.where((n * p).sum(-1) < 0, -1.0, 1.0)[:, None]  # orient so p3 > 0; z is sign-free
    p3 = (n * p).sum(-1).clamp_min(1e-12)
    # Any point of the disc within the cutoff lies within r·s_max of the mean, hence within that much in
    # z; the factor 2 covers the affine footprint reaching slightly past the disc under perspective.
    # Clamping the denominator to [p3/z_max, p3/z_min] keeps grazing rays on the disc's depth range.
    reach = 2.0 * r * scales.max(-1).values
    z_min, z_max = (z - reach).clamp_min(near), z + reach
    log_o = torch.log(opac.clamp(max=max_alpha))  # caps alpha = o exp(-q/2) at max_alpha
    # alpha = exp(Q), Q = log o - q/2 with q = (c du² - 2 b du dv + a dv²) / det; the pair counts when
    # q <= r² and alpha >= min_alpha, i.e. Q >= thr.
    thr = torch.clamp_min(log_o - 0.5 * r * r, log_min_alpha)
    fields = torch.stack(
        [
            mu2[:, 0], mu2[:, 1], -0.5 * c / det, b / det, -0.5 * a / det, log_o, thr,  # 0-6 footprint
            n[:, 0] / fx, n[:, 1] / fy, n[:, 2] - n[:, 0] * cx / fx - n[:, 1] * cy / fy, p3,  # 7-10 plane
            p3 / z_max, p3 / z_min,  # 11-12 denominator range
            colors[:, 0], colors[:, 1], colors[:, 2],  # 13-15 rgb
        ]
    )
    box = torch.stack([x0, y0, x1 - x0 + 1, y1 - y0 + 1], -1)
    return fields, box, torch.where(keep, z, torch.full_like(z, float("inf"))), keep


def _composite(proj: _Projected, W: int, H: int, config: RenderConfig) -> tuple[Tensor, Tensor, Tensor]:
    """Blend all surfels tile by tile -> depth [H, W], colour [H, W, 3], opacity [H, W] (as RenderOutput)."""
    device, dtype = proj.params.device, proj.params.dtype
    ts = config.tile
    ntx = -(-W // ts)
    n_tiles, n_px = ntx * -(-H // ts), ts * ts
    tx0, ty0 = proj.box[:, 0] // ts, proj.box[:, 1] // ts
    tw = (proj.box[:, 0] + proj.box[:, 2] - 1) // ts - tx0 + 1
    th = (proj.box[:, 1] + proj.box[:, 3] - 1) // ts - ty0 + 1
    counts = tw * th  # [M] tiles touched per surfel
    # Depth-ordered groups of surfels with at most ~group_pairs (surfel, tile) pairs each bound the
    # memory for huge surfels; transmittance carries from group to group, so the blend stays exact.
    group = torch.div(torch.cumsum(counts, 0) - counts, config.group_pairs, rounding_mode="floor")
    bounds = [0] + torch.cumsum(torch.bincount(group), 0).tolist()
    acc = (
        torch.ones(n_tiles, n_px, dtype=dtype, device=device),  # transmittance
        torch.zeros(n_tiles, n_px, dtype=dtype, device=device),  # depth sum
        torch.zeros(n_tiles, n_px, 3, dtype=dtype, device=device),  # colour sum
    )
    for s0, s1 in zip(bounds[:-1], bounds[1:]):
        if s1 > s0:
            _composite_group(proj, s0, s1, (tx0, ty0, tw, counts), ntx, config, acc)
    outputs = Kernels(config.compile_kernels).run(_finish, n_tiles, *acc, config.min_opacity)  # on the tiles, then rows

    def to_image(x: Tensor) -> Tensor:  # [T, ts*ts, ...] -> [H, W, ...]; tiles may overhang right and bottom
        x = x.reshape(-1, ntx, ts, ts, *x.shape[2:]).transpose(1, 2).reshape(-1, ntx * ts, *x.shape[2:])
        return x[:H, :W].contiguous()

    return tuple(to_image(x) for x in outputs)


def _composite_group(
    proj: _Projected, s0: int, s1: int, tiling: tuple[Tensor, ...], ntx: int, config: RenderConfig, acc: tuple[Tensor, Tensor, Tensor]
) -> None:
    """Blend surfels s0:s1 (depth order) into the per-tile accumulators ``acc`` (updated in place)."""
    device, dtype = proj.params.device, proj.params.dtype
    ts, n_px = config.tile, config.tile * config.tile
    M = proj.params.shape[1] - 1  # index of the padding surfel
    tx0, ty0, tw, counts = (x[s0:s1] for x in tiling)
    trans, acc_depth, acc_color = acc

    # (surfel, tile) pairs, surfel-major in depth order.
    n_pairs = int(counts.sum())
    sid = torch.repeat_interleave(torch.arange(s0, s1, device=device), counts, output_size=n_pairs)  # [Q]
    local = torch.arange(n_pairs, device=device) - torch.repeat_interleave(torch.cumsum(counts, 0) - counts, counts, output_size=n_pairs)
    j = sid - s0
    tw_j = tw[j]
    tile = (ty0[j] + local // tw_j) * ntx + tx0[j] + local % tw_j  # [Q]
    per_tile = torch.bincount(tile, minlength=trans.shape[0])  # [T]
    # Tiles ordered by list length, cut into batches of similar length, bound the padding waste; a stable
    # sort of the pairs by that order groups them per tile and keeps the depth order inside each tile.
    tile_order = torch.argsort(per_tile, descending=True)
    tile_order = tile_order[: int((per_tile > 0).sum())]
    lengths = per_tile[tile_order]
    starts = torch.cumsum(lengths, 0) - lengths
    rank = torch.empty_like(per_tile)
    rank[tile_order] = torch.arange(tile_order.numel(), device=device)
    pair_rank, perm = torch.sort(rank[tile], stable=True)
    sid = sid[perm]
    slot = torch.arange(n_pairs, device=device) - starts[pair_rank]  # [Q] position in its tile's list
    lengths, starts = lengths.tolist(), starts.tolist()  # host copies: the loop below walks batches of tiles

    kernels = Kernels(config.compile_kernels)
    off = torch.arange(ts, device=device, dtype=dtype)
    chunk = config.chunk_pairs_cuda if device.type == "cuda" else config.chunk_pairs
    k_step = max(1, chunk // n_px)
    r0 = 0
    while r0 < len(lengths):
        k = lengths[r0]
        r1 = min(len(lengths), r0 + max(1, chunk // (min(k, k_step) * n_px)))
        q0, q1 = starts[r0], starts[r1 - 1] + lengths[r1 - 1]
        table = torch.full((r1 - r0, k), M, dtype=torch.long, device=device)  # [n, K] surfel ids, padded
        table[pair_rank[q0:q1] - r0, slot[q0:q1]] = sid[q0:q1]
        tid = tile_order[r0:r1]  # [n]
        xs = ((tid % ntx) * ts).to(dtype)[:, None, None, None] + off  # [n, 1, 1, ts]
        ys = ((tid // ntx) * ts).to(dtype)[:, None, None, None] + off[:, None]  # [n, 1, ts, 1]
        t_in, d_sum, c_sum = trans[tid], acc_depth[tid], acc_color[tid]
        for k0 in range(0, k, k_step):
            ids = table[:, k0 : k0 + k_step]
            prm = proj.params.index_select(1, ids.reshape(-1)).view(-1, *ids.shape)  # [16, n, K]
            # batch size min(tiles, slots): a batch of one tile or one slot runs eagerly (a size of 1
            # would specialise the compiled program)
            d, c, t_out = kernels.run(_blend, min(ids.shape), prm, xs, ys, t_in)
            d_sum, c_sum, t_in = d_sum + d, c_sum + c, t_out
        trans[tid], acc_depth[tid], acc_color[tid] = t_in, d_sum, c_sum
        r0 = r1


def _blend(prm: Tensor, xs: Tensor, ys: Tensor, t_in: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Front-to-back blend of K depth-ordered surfels over n tiles.

    prm [16, n, K] packed surfels, xs [n, 1, 1, ts] and ys [n, 1, ts, 1] pixel coordinates, t_in [n, P]
    incoming transmittance (P = ts²) -> depth sum [n, P], colour sum [n, P, 3], outgoing transmittance [n, P].
    Terms that depend on one pixel axis only are formed on [n, K, 1, ts] / [n, K, ts, 1] and broadcast
    once; compiled, the rest fuses into a few loops (no in-place or out= ops, which dynamo cannot capture).
    """
    n, K = prm.shape[1:]
    f = prm[..., None, None]  # [16, n, K, 1, 1]
    du, dv = xs - f[0], ys - f[1]  # [n, K, 1, ts], [n, K, ts, 1]
    Q = torch.addcmul((f[5] + f[2] * du * du) + f[4] * dv * dv, f[3] * dv, du)  # [n, K, ts, ts] log alpha
    # Culled pairs get exp(-80) ~ 1e-35, which leaves 1 - alpha == 1 exactly; exp of -inf or of values
    # that underflow to denormals runs two orders of magnitude slower on CPU.
    alpha = Q.masked_fill(Q < f[6], -80.0).exp().reshape(n, K, -1)  # [n, K, P]
    C = torch.cumprod(1.0 - alpha, dim=1)  # [n, K, P] transmittance after each slot
    w = torch.cat([1.0 - C[:, :1], C[:, :-1] - C[:, 1:]], 1)  # blending weight = transmittance before - after
    den = ((f[7] * xs + f[9]) + f[8] * ys).clamp(f[11], f[12]).reshape(n, K, -1)
    # Sums over the slots, not bmm: compiled, they fuse with the weights (0.72x the blend's time, 2026-12-22)
    depth = (w * (prm[10, :, :, None] / den)).sum(1)  # [n, P]: sum_k w p3 / den
    color = torch.stack([(w * prm[13 + i, :, :, None]).sum(1) for i in range(3)], -1)  # [n, P, 3]
    return t_in * depth, t_in[..., None] * color, t_in * C[:, -1]
