"""Are poses, intrinsics and depth consistent with the images? (a diagnostic, ``g2sr-check-poses``)

For a pair of posed RGB-D frames, every sampled pixel of frame 0 with depth is moved into frame 1
through depth, intrinsics and the two poses; DIS optical flow measures where it really went. With
consistent inputs the two agree to a few tenths of a pixel; a relative-pose error of 1° moves them
apart by ~f·π/180 ≈ 9 px at f = 525. The triangulation can be no better than this agreement, so a
bag that fails it cannot reach good depth scores whatever the method.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from g2sr_core.flow import FlowEstimator, flow_forward_backward
from g2sr_core.geometry import project_points, transform_points
from g2sr_core.image import to_rgb_float
from g2sr_core.track import sample_flow
from g2sr_core.types import Camera


@dataclass
class PairConsistency:
    points: int  # pixels compared (depth, smooth surface, visible in frame 1, flow forward-backward consistent)
    median_px: float  # median |measured - predicted| correspondence, pixels (NaN when points == 0)
    p90_px: float
    median_motion_px: float  # median predicted displacement, for scale


def _smooth_depth(depth: np.ndarray, ratio: float = 1.05) -> np.ndarray:
    """[H, W] bool: valid depth whose 5x5 neighbourhood spans less than ``ratio`` (no depth edge)."""
    valid = np.isfinite(depth) & (depth > 0)
    hi = cv2.dilate(np.where(valid, depth, 0.0).astype(np.float32), np.ones((5, 5), np.uint8))
    lo = cv2.erode(np.where(valid, depth, 1e6).astype(np.float32), np.ones((5, 5), np.uint8))  # 1e6 m: "no depth"
    return valid & (hi < ratio * lo)


def flow_pose_consistency(
    rgb0: np.ndarray, rgb1: np.ndarray,  # [H, W, 3] uint8
    depth0: np.ndarray, depth1: np.ndarray | None,  # [H, W] metres, NaN = none (registered to the colour camera)
    cam0: Camera, cam1: Camera, flow: FlowEstimator, step: int = 4, fb_max_px: float = 1.0,
) -> PairConsistency:
    H, W = depth0.shape
    if rgb0.shape[:2] != (H, W) or rgb1.shape[:2] != (H, W) or (depth1 is not None and depth1.shape != (H, W)):
        raise ValueError(f"images and depth must share one size, got {rgb0.shape[:2]}, {rgb1.shape[:2]}, {depth0.shape}")
    fwd, bwd = flow_forward_backward(flow, to_rgb_float(rgb0), to_rgb_float(rgb1))  # [H, W, 2] each
    v, u = np.mgrid[step // 2:H:step, step // 2:W:step]
    keep = _smooth_depth(depth0)[v, u]
    u, v = u[keep].astype(np.float64), v[keep].astype(np.float64)
    z = depth0[v.astype(int), u.astype(int)].astype(np.float64)
    K0 = cam0.K.double().numpy()
    X0 = np.stack([(u - K0[0, 2]) / K0[0, 0] * z, (v - K0[1, 2]) / K0[1, 1] * z, z], 1)  # [M, 3] camera 0
    Xw = transform_points(cam0.T_world_cam.double(), torch.from_numpy(X0))  # [M, 3] world
    uv1, z1, _ = project_points(cam1.to(dtype=torch.float64), Xw)
    u1, v1, z1 = uv1[:, 0].numpy(), uv1[:, 1].numpy(), z1.numpy()
    ok = (z1 > 1e-6) & (u1 >= 0) & (u1 <= W - 1) & (v1 >= 0) & (v1 <= H - 1)
    if depth1 is not None:  # occluded in frame 1: its own depth there is nearer
        seen = depth1[np.clip(np.rint(v1), 0, H - 1).astype(int), np.clip(np.rint(u1), 0, W - 1).astype(int)]
        ok &= np.isfinite(seen) & (np.abs(seen - z1) < 0.05 * z1)
    meas = fwd[v.astype(int), u.astype(int)].double().numpy()  # [M, 2]
    back = sample_flow(bwd.double(), torch.from_numpy(np.stack([u, v], 1) + meas)).numpy()
    ok &= np.isfinite(meas).all(1) & (np.linalg.norm(meas + back, axis=1) < fb_max_px)
    err = np.hypot(u + meas[:, 0] - u1, v + meas[:, 1] - v1)[ok]
    motion = np.hypot(u1 - u, v1 - v)[ok]
    if not err.size:
        return PairConsistency(0, float("nan"), float("nan"), float("nan"))
    return PairConsistency(int(err.size), float(np.median(err)), float(np.percentile(err, 90)), float(np.median(motion)))
