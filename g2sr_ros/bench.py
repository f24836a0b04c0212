"""g2sr-bench: throughput and memory of detect–track–triangulate on real frames, per stage.

    g2sr-bench [--bag BAG | --synthetic] --views 2|3 --width 512 --height 384 --device cpu|cuda [--json OUT]

Compiles the kernels first (``Reconstructor.warm_up``, as the node does; its time and peak memory
are reported apart), then runs windows of a bag (the generated demo bag by default; ``--synthetic``:
the demo bag's frames rendered in memory, without the JPEG round trip, so no bag reader, ROS
message package or Open3D is needed, e.g. on a GPU machine with only torch and OpenCV) after a
warm-up and prints medians:
RPS of the whole step, per-stage ms (detector, flow fwd+bwd, tracking, triangulation, rendering,
TSDF), peak memory (CUDA: peak allocated; CPU: peak resident growth, from the kernel's high-water
mark where it has one), weights size, splats per window — and, in the same run, the dense per-pixel
flow-triangulation baseline.
"""
from __future__ import annotations

import argparse
import math
import platform
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from g2sr_core.compiled import use_persistent_compile_cache
from g2sr_core.dense_baseline import DenseFlowTriangulator, render_points_depth
from g2sr_core.files import check_result_file, json_text, write_text_atomically
from g2sr_core.detect import weights_file
from g2sr_core.pipeline import Reconstructor, ReconstructorConfig, override_config
from g2sr_core.profiling import PeakMemory, median, synchronize
from g2sr_core.render import render_surfels
from g2sr_core.types import Camera
from g2sr_ros.cli_args import at_least, image_side
from g2sr_ros.demo import DEMO_BAG, ensure_demo_bag
from g2sr_ros.window_plan import Frame, plan_windows

SYNTHETIC_FRAMES = 40  # the demo bag's sequence (g2sr_ros.demo_bag.write_demo_bag: 40 frames, seed 0)


def synthetic_frames(width: int, height: int) -> list[Frame]:
    """The demo bag's frames rendered at width x height (g2sr_core.synthetic), without the JPEG round trip."""
    from g2sr_core.synthetic import make_sequence

    return [Frame(f.stamp_ns, f.rgb, Camera.from_arrays(f.K, f.T_world_cam, width, height), f.depth)
            for f in make_sequence(SYNTHETIC_FRAMES, width, height, seed=0)]


def bag_frames(bag: Path, views: int, width: int, height: int, device: str) -> list[Frame]:
    from g2sr_ros.replay import FrameLoader, ReplayOptions  # the bag reader and message decoders

    opts = ReplayOptions(bag=bag, out=Path("."), views=views, width=width, height=height, device=device, progress=False)
    return FrameLoader(opts).load()


def _tsdf_map():
    """A TSDF map for the TSDF stage, None where Open3D is not installed (the stage is then not timed)."""
    try:
        from g2sr_core.tsdf import TsdfConfig, TsdfMap
    except ImportError:
        return None
    return TsdfMap(TsdfConfig())


def machine_description(device: str) -> str:
    if device.startswith("cuda"):
        return torch.cuda.get_device_name(torch.device(device))
    return f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads"


def _per_s(count: float, ms: float) -> float:
    """count per second of ms; NaN for a stage that took no time (every window reused)."""
    return count / (ms / 1e3) if ms > 0 else math.nan


def run_bench(bag: Path | None, views: int, width: int, height: int, device: str, windows: int, warmup: int, gap: int,
              detector: str = "learned", three_view_mode: str = ReconstructorConfig.three_view_mode,
              flow_finest_scale: int | None = None, settings: Sequence[str] = (), sliding: bool = False) -> dict:
    """sliding: windows of consecutive keyframes (i, i+gap, i+2gap for i = 0, gap, 2gap, ...) with their
    frame indices as keys, as the node runs them: a view pair the previous window solved is reused (3-view
    pairs mode), so each window pays for what its new keyframe adds. bag None: ``synthetic_frames``."""
    cfg = override_config(ReconstructorConfig(detector=detector, device=device, three_view_mode=three_view_mode,
                                              flow_finest_scale=flow_finest_scale), settings)
    device = cfg.device  # after --set
    frames = synthetic_frames(width, height) if bag is None else bag_frames(bag, views, width, height, device)
    plan = plan_windows(len(frames), views, gap, stride=gap if sliding else 1)
    if not plan:
        raise ValueError(f"{bag or 'the synthetic sequence'} has {len(frames)} usable frames: too few for {views} views at gap {gap}")
    distinct = len(plan)  # a short bag's windows repeat to make up warmup + windows
    plan = [plan[i % distinct] for i in range(warmup + windows)]
    rec = Reconstructor(cfg)
    # as the node does at start-up: compile the kernels first, so that the first window's peak is a
    # reconstruction's working set, not the compiler's
    with PeakMemory(device) as pm_compile:
        compile_s = rec.warm_up(views)
    dense = DenseFlowTriangulator(cfg.flow_config(), device=device)  # the same flow
    tsdf = _tsdf_map()
    stages: dict[str, list[float]] = {}
    peaks, counts, new_counts, dense_ms, dense_render_ms, dense_points = [], [], [], [], [], []

    def add(name: str, ms: float) -> None:
        stages.setdefault(name, []).append(ms)

    for i, win in enumerate(plan):
        if sliding and i and i % distinct == 0:
            # a repeated window would be found whole in the reuse cache: start over as a fresh node would
            rec.clear_cache()
        ctx = [frames[j] for j in win.context]
        imgs, cams = [f.rgb for f in ctx], [f.camera for f in ctx]
        with PeakMemory(device) as pm:
            out = rec.reconstruct(imgs, cams, keys=list(win.context) if sliding else None)
        tgt = frames[win.targets[0]].camera.to(device)
        t0 = time.perf_counter()
        r = render_surfels(tgt, out.surfels)
        depth = r.depth.cpu().numpy()
        t1 = time.perf_counter()
        if tsdf is not None:
            tsdf.integrate(depth, frames[win.targets[0]].rgb, tgt.K.cpu().numpy().astype(np.float64),
                           tgt.T_world_cam.cpu().numpy().astype(np.float64))
        t2 = time.perf_counter()
        d0 = time.perf_counter()
        dp = dense.triangulate_window(imgs, cams)  # every consecutive pair, as g2sr-replay --method dense
        synchronize(device)
        d1 = time.perf_counter()
        render_points_depth(tgt, dp.points)
        synchronize(device)
        d2 = time.perf_counter()
        # The first (cold) call shows the step's real working set: later calls reuse allocator caches.
        peaks.append(pm.peak_mb)
        if i < warmup:
            continue
        for k, v in out.timings_ms.items():
            add(k, v)
        add("render", 1e3 * (t1 - t0))
        if tsdf is not None:
            add("tsdf", 1e3 * (t2 - t1))
        counts.append(len(out.surfels))
        new_counts.append(len(out.new_surfels))
        dense_ms.append(1e3 * (d1 - d0))
        dense_render_ms.append(1e3 * (d2 - d1))
        dense_points.append(float(len(dp.points)))
    total = median(stages["total"])
    n_tri = median([float(c) for c in counts])
    n_new = median([float(c) for c in new_counts])  # solved in this window (sliding: < all)
    wpath = weights_file(cfg.weights_path, cfg.block_size, cfg.splats_per_block)
    return {
        "machine": machine_description(device),
        "device": device,
        "frames": "synthetic" if bag is None else str(bag),
        "views": views,
        "three_view_mode": cfg.three_view_mode if views == 3 else None,
        "sliding": sliding,
        "size": f"{width}x{height}",
        "detector": cfg.detector,
        "weights": str(wpath) if cfg.detector == "learned" else None,
        "windows": windows,
        "warmup": warmup,
        "distinct_windows": min(distinct, warmup + windows),  # of the warmup + windows run (fewer: some repeat)
        "rps": 1e3 / total,
        "per_stage_ms": {k: median(v) for k, v in stages.items()},
        "peak_mem_mb": max(peaks),
        "peak_mem_method": pm.method,  # "cuda", "high-water mark" (exact) or "sampled" (1 ms thread: misses short peaks)
        "peak_mem_mb_warm_median": median(peaks[warmup:]),
        "compile_s": compile_s,
        "compile_peak_mem_mb": pm_compile.peak_mb,
        "weights_mb": wpath.stat().st_size / 2**20 if cfg.detector == "learned" and wpath.exists() else 0.0,
        "splats_per_window": n_tri,
        "new_splats_per_window": n_new,
        # the surfels this window solved (sliding: not the reused pair's) over the time it solved them in
        "triangulated_surfels_per_s": _per_s(n_new, median(stages["triangulate"])),
        "dense_baseline": {"rps": 1e3 / median(dense_ms), "total_ms": median(dense_ms), "render_ms": median(dense_render_ms),
                           "pairs": views - 1, "points_per_window": median(dense_points)},
        "g2sr_over_dense_rps": median(dense_ms) / total,
    }


def print_report(r: dict, out=None) -> None:
    out = out or sys.stdout  # looked up per call: a default bound at import would miss a redirected stdout
    print(f"g2sr-bench  {r['views']}-view {r['size']}  device {r['device']} ({r['machine']})  detector {r['detector']}", file=out)
    if r.get("sliding"):
        print("sliding keyframe windows: a view pair solved in the previous window is reused", file=out)
    print(f"{'stage':<24}{'median ms':>12}", file=out)
    for k, v in r["per_stage_ms"].items():
        print(f"{k:<24}{v:>12.2f}", file=out)
    rows = [
        ("RPS (detect-track-triangulate)", f"{r['rps']:.2f}"),
        ("windows timed (distinct of all run)", f"{r['windows']} ({r['distinct_windows']} of {r['warmup'] + r['windows']})"),
        ("peak memory [MB] (cold / warm median)", f"{r['peak_mem_mb']:.1f} / {r['peak_mem_mb_warm_median']:.1f}"),
        ("peak memory measured by", r["peak_mem_method"]),
        ("kernel compilation first [s / MB]", f"{r['compile_s']:.1f} / {r['compile_peak_mem_mb']:.0f}"),
        ("weights [MB]", f"{r['weights_mb']:.2f}"),
        ("surfels per window", f"{r['splats_per_window']:.0f}"),
        ("triangulated surfels / s", f"{r['triangulated_surfels_per_s']:.0f}"),
        ("rasterizer fps", f"{1e3 / r['per_stage_ms']['render']:.1f}"),
        ("dense baseline RPS", f"{r['dense_baseline']['rps']:.2f}"),
        ("g2sr / dense RPS ratio", f"{r['g2sr_over_dense_rps']:.2f}"),
    ]
    for k, v in rows:
        print(f"{k:<34}{v:>12}", file=out)


def main(argv: Sequence[str] | None = None) -> int:
    use_persistent_compile_cache()
    p = argparse.ArgumentParser(prog="g2sr-bench", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    source = p.add_mutually_exclusive_group()
    source.add_argument("--bag", type=Path, default=None, help=f"bag to read (default: the demo bag, generated at {DEMO_BAG})")
    source.add_argument("--synthetic", action="store_true",
                        help="the demo bag's frames rendered in memory (no bag reader, ROS messages or Open3D needed)")
    p.add_argument("--views", type=int, choices=(2, 3), default=2)
    p.add_argument("--width", type=image_side(), default=512)
    p.add_argument("--height", type=image_side(), default=384)
    p.add_argument("--device", default="cpu")
    p.add_argument("--windows", type=at_least(1), default=20, help="timed windows (after warm-up)")
    p.add_argument("--warmup", type=at_least(0), default=3, help="untimed windows first")
    p.add_argument("--context-gap", type=int, default=4)
    p.add_argument("--detector", choices=("learned", "grid"), default="learned")
    p.add_argument("--three-view-mode", choices=("joint", "pairs"), default=ReconstructorConfig.three_view_mode)
    p.add_argument("--flow-finest-scale", type=int, default=None, help="DIS finest pyramid level (default: the preset's)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="a reconstruction setting (as g2sr-replay --set)")
    p.add_argument("--sliding", action="store_true",
                   help="consecutive keyframe windows with keys, as the node runs them (3-view pairs reuse the shared pair)")
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    a = p.parse_args(argv)
    if a.device.startswith("cuda") and not torch.cuda.is_available():
        print("g2sr-bench: CUDA requested but not available", file=sys.stderr)
        return 1
    try:
        if a.json is not None:
            check_result_file(a.json, "--json", protect=[] if a.synthetic else [a.bag or DEMO_BAG], json_file=True)
    except ValueError as exc:
        print(f"g2sr-bench: {exc}", file=sys.stderr)
        return 2
    try:
        bag = None if a.synthetic else a.bag if a.bag is not None else ensure_demo_bag()
        r = run_bench(bag, a.views, a.width, a.height, a.device, a.windows, a.warmup, a.context_gap, a.detector,
                      a.three_view_mode, a.flow_finest_scale, a.set, a.sliding)
    except (ValueError, OSError) as exc:  # bad settings, too few frames, a bag that is missing or no bag
        print(f"g2sr-bench: {exc}", file=sys.stderr)
        return 2
    print_report(r)
    if a.json:
        write_text_atomically(a.json, json_text(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
