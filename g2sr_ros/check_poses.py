"""g2sr-check-poses: are a bag's poses, intrinsics and depth consistent with its images?

    g2sr-check-poses BAG [--gap N] [--every K] [--width W --height H] [--json OUT]

For frame pairs (i, i+N), i = 0, K, 2K, ..., every sampled pixel with depth is carried into the
other frame through depth + camera_info + poses and compared with DIS optical flow (see
``g2sr_core.pose_check``). Prints the median disagreement per pair and overall. A few tenths of a
pixel is consistent; a few pixels means the poses (or intrinsics, or the depth registration) are off
by more than the triangulation can tolerate — fix the bag before tuning the mapper. Needs the depth
topic (16UC1 mm or 32FC1 m, registered to the colour camera, as ``g2sr-make-bag`` writes it).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from g2sr_core.files import check_result_file, json_text, write_text_atomically
from g2sr_core.flow import FlowConfig, build_flow
from g2sr_core.pose_check import flow_pose_consistency
from g2sr_ros.cli_args import image_side
from g2sr_ros.replay import FrameLoader, ReplayOptions


def check_poses(opts: ReplayOptions, gap: int, every: int) -> dict:
    if gap < 1 or every < 1:
        raise ValueError(f"--gap and --every must be >= 1, got {gap}, {every}")
    frames = FrameLoader(opts).load()
    if not any(f.gt_depth is not None for f in frames):
        raise ValueError(f"{opts.bag}: no depth on {opts.gt_depth_topic} matched to the images")
    flow = build_flow(FlowConfig())
    pairs = []
    for i in range(0, len(frames) - gap, every):
        a, b = frames[i], frames[i + gap]
        if a.gt_depth is None:
            continue
        r = flow_pose_consistency(a.rgb, b.rgb, a.gt_depth, b.gt_depth, a.camera, b.camera, flow)
        pairs.append({"frames": [i, i + gap], "points": r.points, "median_px": r.median_px, "p90_px": r.p90_px,
                      "median_motion_px": r.median_motion_px})
    scored = [p["median_px"] for p in pairs if p["points"] > 0]
    if not scored:
        raise ValueError(f"{opts.bag}: no frame pair {gap} frames apart could be checked ({len(frames)} frames with a pose; "
                         "a shorter --gap, or a longer bag)")
    return {"bag": str(opts.bag), "gap": gap, "pairs": pairs, "median_px": float(np.median(scored))}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="g2sr-check-poses", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bag", type=Path)
    p.add_argument("--gap", type=int, default=20, help="frames between the two frames of a pair")
    p.add_argument("--every", type=int, default=20, help="first frames of consecutive pairs differ by this")
    p.add_argument("--width", type=image_side(), default=None)
    p.add_argument("--height", type=image_side(), default=None)
    p.add_argument("--image-topic", default="/camera/color/image_raw")
    p.add_argument("--camera-info-topic", default="/camera/color/camera_info")
    p.add_argument("--pose-topic", default="/camera/pose")
    p.add_argument("--depth-topic", default="/camera/depth/image_raw")
    p.add_argument("--json", type=Path, default=None, help="write the per-pair results here")
    a = p.parse_args(argv)
    if (a.width is None) != (a.height is None):
        print("g2sr-check-poses: --width and --height go together", file=sys.stderr)
        return 2
    opts = ReplayOptions(bag=a.bag, out=Path("."), image_topic=a.image_topic, camera_info_topic=a.camera_info_topic,
                         pose_topic=a.pose_topic, gt_depth_topic=a.depth_topic, width=a.width, height=a.height, progress=False)
    try:
        if a.json is not None:
            check_result_file(a.json, "--json", protect=[a.bag], json_file=True)  # before the work, not after it
    except ValueError as err:
        print(f"g2sr-check-poses: {err}", file=sys.stderr)
        return 2
    try:
        result = check_poses(opts, a.gap, a.every)
    except (ValueError, OSError) as err:
        print(f"g2sr-check-poses: {err}", file=sys.stderr)
        return 2
    print(f"{'frames':>12}  {'points':>7}  {'median px':>9}  {'p90 px':>7}  {'motion px':>9}")
    for r in result["pairs"]:
        print(f"{r['frames'][0]:>5}-{r['frames'][1]:<6}  {r['points']:>7}  {r['median_px']:>9.2f}  {r['p90_px']:>7.2f}  {r['median_motion_px']:>9.1f}")
    print(f"median over pairs: {result['median_px']:.2f} px (consistent data: a few tenths)")
    if a.json is not None:
        write_text_atomically(a.json, json_text(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
