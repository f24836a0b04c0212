"""Depth metrics of the evaluation protocol (DESIGN.md): no scale alignment, GT > 0.5 m, opacity >= 0.5."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

METRIC_KEYS = ("abs_diff_m", "abs_rel", "delta_125", "coverage")


@dataclass
class DepthMetrics:
    abs_diff_m: float  # mean |gt - pred| in metres over scored pixels
    abs_rel: float  # mean |gt - pred| / gt
    delta_125: float  # fraction with max(gt/pred, pred/gt) < 1.25
    coverage: float  # fraction of GT-valid pixels with opacity >= min_opacity
    scored_pixels: int
    gt_pixels: int

    def as_dict(self) -> dict:
        return asdict(self)


def depth_metrics(
    pred_depth: np.ndarray,  # [H, W] metres, NaN where empty
    opacity: np.ndarray,  # [H, W] accumulated opacity
    gt_depth: np.ndarray,  # [H, W] metres, NaN or <= 0 invalid
    min_gt_m: float = 0.5,
    min_opacity: float = 0.5,
) -> DepthMetrics:
    if pred_depth.shape != gt_depth.shape or opacity.shape != gt_depth.shape:
        raise ValueError(f"shape mismatch: pred {pred_depth.shape}, opacity {opacity.shape}, gt {gt_depth.shape}")
    gt = np.asarray(gt_depth, dtype=np.float64)
    pred = np.asarray(pred_depth, dtype=np.float64)
    gt_valid = np.isfinite(gt) & (gt > min_gt_m)
    covered = gt_valid & (np.asarray(opacity) >= min_opacity)
    scored = covered & np.isfinite(pred) & (pred > 0)
    n_gt, n = int(gt_valid.sum()), int(scored.sum())
    coverage = covered.sum() / n_gt if n_gt else math.nan
    if n == 0:
        return DepthMetrics(math.nan, math.nan, math.nan, float(coverage), 0, n_gt)
    g, p = gt[scored], pred[scored]
    err = np.abs(g - p)
    ratio = np.maximum(g / p, p / g)
    return DepthMetrics(float(err.mean()), float((err / g).mean()), float((ratio < 1.25).mean()), float(coverage), n, n_gt)


def mean_metrics(items: list[DepthMetrics]) -> dict[str, float]:
    """Mean over windows of each metric (NaN windows ignored), as the protocol reports."""
    out = {}
    for key in METRIC_KEYS:
        vals = [getattr(m, key) for m in items if not math.isnan(getattr(m, key))]
        out[key] = float(np.mean(vals)) if vals else math.nan
    return out
