"""Baseline a user could pick instead of splats: triangulate every pixel from the same DIS flow.

Per-pixel two-view DLT (closed-form midpoint of the two rays), forward-backward checked, then
z-buffered into any target camera. It shares the flow estimator with the splat pipeline so the
comparison isolates what splats add.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from g2sr_core.flow import FlowConfig, build_flow, flow_forward_backward
from g2sr_core.geometry import transform_points
from g2sr_core.image import to_rgb_float
from g2sr_core.track import sample_flow
from g2sr_core.types import Camera


@dataclass
class DensePoints:
    points: Tensor  # [M, 3] world
    colors: Tensor  # [M, 3]
    timings_ms: dict[str, float]


def _rays(cam: Camera, uv: Tensor) -> tuple[Tensor, Tensor]:
    """Pixels uv [M, 2] -> world ray origin [3] and unit directions [M, 3]."""
    K = cam.K.to(uv)
    x = (uv[:, 0] - K[0, 2]) / K[0, 0]
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    d_cam = torch.stack([x, y, torch.ones_like(x)], -1)
    R = cam.T_world_cam[:3, :3].to(uv)
    d = d_cam @ R.T
    return cam.T_world_cam[:3, 3].to(uv), d / d.norm(dim=-1, keepdim=True)


class DenseFlowTriangulator:
    def __init__(self, flow: FlowConfig | None = None, fb_threshold_px: float = 1.0, min_parallax_deg: float = 0.5, device: str = "cpu"):
        self.flow = build_flow(flow or FlowConfig())
        self.fb = fb_threshold_px
        self.min_cos = float(np.cos(np.deg2rad(min_parallax_deg)))
        self.device = torch.device(device)

    def triangulate_window(self, images: Sequence[np.ndarray | Tensor], cams: Sequence[Camera]) -> DensePoints:
        """Every consecutive view pair of a window ((0,1), then (1,2) for 3 views: the pairs G2SR's
        3-view pairs mode solves) -> their points concatenated, stage times summed."""
        if len(images) != len(cams) or len(images) < 2:
            raise ValueError(f"a dense window needs >= 2 views with one camera each, got {len(images)} images and {len(cams)} cameras")
        parts = [self.triangulate(images[a], images[a + 1], cams[a].to(self.device), cams[a + 1].to(self.device))
                 for a in range(len(images) - 1)]
        timings = {k: sum(p.timings_ms[k] for p in parts) for k in parts[0].timings_ms}
        return DensePoints(torch.cat([p.points for p in parts]), torch.cat([p.colors for p in parts]), timings)

    @torch.inference_mode()
    def triangulate(self, image0: np.ndarray, image1: np.ndarray, cam0: Camera, cam1: Camera) -> DensePoints:
        t0 = time.perf_counter()
        i0, i1 = to_rgb_float(image0, self.device), to_rgb_float(image1, self.device)
        fwd, bwd = flow_forward_backward(self.flow, i0, i1)  # [H, W, 2] each
        t1 = time.perf_counter()
        h, w = fwd.shape[:2]
        vv, uu = torch.meshgrid(torch.arange(h, device=self.device), torch.arange(w, device=self.device), indexing="ij")
        uv0 = torch.stack([uu, vv], -1).reshape(-1, 2).to(torch.float64)  # [P, 2]
        uv1 = uv0 + fwd.reshape(-1, 2).to(torch.float64)
        back = sample_flow(bwd.to(torch.float64), uv1)
        ok = torch.isfinite(back).all(-1) & ((uv1 + back - uv0).norm(dim=-1) < self.fb)
        o0, d0 = _rays(cam0.to(dtype=torch.float64), uv0)
        o1, d1 = _rays(cam1.to(dtype=torch.float64), uv1)
        # closest points of the two rays (midpoint triangulation)
        b = o1 - o0
        dd = (d0 * d1).sum(-1)
        denom = 1 - dd * dd
        ok &= dd < self.min_cos
        s = ((b * d0).sum(-1) - dd * (b * d1).sum(-1)) / denom.clamp_min(1e-12)
        t = (dd * (b * d0).sum(-1) - (b * d1).sum(-1)) / denom.clamp_min(1e-12)
        ok &= (s > 0) & (t > 0)
        X = 0.5 * ((o0 + s[:, None] * d0) + (o1 + t[:, None] * d1))
        ok &= torch.isfinite(X).all(-1)
        colors = i0.permute(1, 2, 0).reshape(-1, 3)
        t2 = time.perf_counter()
        return DensePoints(X[ok].float(), colors[ok], {"flow": 1e3 * (t1 - t0), "triangulate": 1e3 * (t2 - t1)})


def render_points_depth(cam: Camera, points: Tensor, radius_px: int = 1) -> tuple[Tensor, Tensor]:
    """Z-buffer points [M, 3] into cam with a (2r+1)^2 footprint -> depth [H, W] (NaN empty), opacity [H, W] (0/1)."""
    h, w = cam.height, cam.width
    depth = torch.full((h * w,), float("inf"), dtype=torch.float32, device=points.device)
    if points.shape[0]:
        xc = transform_points(cam.T_cam_world.to(points), points)
        z = xc[:, 2]
        K = cam.K.to(points)
        front = z > 1e-3
        xc, z = xc[front], z[front]
        u = torch.round(K[0, 0] * xc[:, 0] / z + K[0, 2]).long()
        v = torch.round(K[1, 1] * xc[:, 1] / z + K[1, 2]).long()
        for dv in range(-radius_px, radius_px + 1):
            for du in range(-radius_px, radius_px + 1):
                uu, vv = u + du, v + dv
                inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
                depth.scatter_reduce_(0, (vv * w + uu)[inside], z[inside].float(), reduce="amin")
    depth = depth.reshape(h, w)
    hit = torch.isfinite(depth)
    return torch.where(hit, depth, torch.full_like(depth, float("nan"))), hit.float()
