"""g2sr-replay: run a recorded bag through the reconstruction, score it, write results.

    g2sr-replay BAG --out DIR [--views 2|3] [--context-gap N] [--width W --height H] ...

Reads rosbag2 (MCAP or sqlite3) or a plain .mcap, pairs each image with camera_info and an
interpolated pose, reconstructs windows of context frames, renders depth at the target frames in
between, and writes metrics.json, splats.ply, mesh.ply and an MCAP bag of the output topics.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
from tqdm import tqdm

from g2sr_core.compiled import use_persistent_compile_cache
from g2sr_core.dense_baseline import DenseFlowTriangulator, render_points_depth
from g2sr_core.files import json_text, write_text_atomically
from g2sr_core.image import resize_and_crop
from g2sr_core.metrics import DepthMetrics, depth_metrics, mean_metrics
from g2sr_core.pipeline import UNIFORM_VIEW_CAUSES, Reconstructor, ReconstructorConfig, override_config
from g2sr_core.ply import write_splat_ply
from g2sr_core.profiling import PeakMemory, median
from g2sr_core.render import RenderConfig, render_surfels
from g2sr_core.tsdf import TsdfConfig, TsdfMap, write_mesh_ply
from g2sr_core.types import Camera, Surfels
from g2sr_ros.bagio import BagReader, BagWriter
from g2sr_ros.cli_args import at_least, finite_number, image_side
from g2sr_ros.keyframes import Keyframe, KeyframeWindow
from g2sr_ros.node_config import NodeConfig
from g2sr_ros.pose_buffer import PoseBuffer
from g2sr_ros.window_plan import Frame, Window, plan_windows
from msg_adapters.camera_info import camera_info_msg, intrinsics_from_camera_info
from msg_adapters.errors import MessageDecodeError
from msg_adapters.image import color_to_image_msg, decode_color, decode_depth, decode_if_size, depth_to_image_msg
from msg_adapters.markers import serialize_mesh_blocks
from msg_adapters.pointcloud import surfels_to_pointcloud2
from msg_adapters.pose import matrix_to_pose_stamped, pose_to_matrix
from msg_adapters.time import stamp_to_ns

WORLD_FRAME = "map"
OPTICAL_FRAME = "camera_color_optical_frame"


@dataclass
class ReplayOptions:
    bag: Path
    out: Path
    image_topic: str = "/camera/color/image_raw"
    camera_info_topic: str = "/camera/color/camera_info"
    pose_topic: str = "/camera/pose"
    gt_depth_topic: str = "/camera/depth/image_raw"
    views: int = 2
    context_gap: int | None = None
    window_stride: int = 1
    width: int | None = None
    height: int | None = None
    device: str = "cpu"
    max_windows: int | None = None
    method: str = "g2sr"  # "g2sr" | "dense"
    map_every: int | None = None  # add every n-th window to the map/mesh/output bag (default: the context gap)
    pose_tolerance_s: float = 0.5  # bracketing poses farther apart than this: frame dropped
    depth_tolerance_s: float = 0.02
    check_camera_info_frame: bool = True  # drop an image whose nearest camera_info has another frame_id
    # the poses' frame, which the outputs are labelled with; None: the first pose's (WORLD_FRAME if it names none).
    # A pose in another frame is dropped (pose_wrong_frame), as in the node.
    world_frame: str | None = None
    write_bag: bool = True
    progress: bool = True
    reconstructor: ReconstructorConfig = field(default_factory=ReconstructorConfig)
    tsdf: TsdfConfig = field(default_factory=TsdfConfig)


def keyframe_windows(frames: Sequence[Frame], views: int, min_translation_m: float, min_rotation_deg: float) -> list[Window]:
    """Windows of consecutive keyframes chosen by the node's motion policy; targets midway by index."""
    policy = KeyframeWindow(min_translation_m, min_rotation_deg, views)
    keys = []
    for i, f in enumerate(frames):
        T = f.camera.T_world_cam.cpu().numpy().astype(np.float64)
        if policy.decide(f.stamp_ns, T) == "keyframe":
            policy.add(Keyframe(f.stamp_ns, f.rgb, f.camera.K.cpu().numpy(), T, OPTICAL_FRAME))
            keys.append(i)
    wins = []
    for j in range(len(keys) - views + 1):
        ctx = keys[j : j + views]
        targets = [(a + b) // 2 for a, b in zip(ctx[:-1], ctx[1:])]
        if all(t not in ctx for t in targets):
            wins.append(Window(ctx, targets))
    return wins


# what each input topic may carry (pose_to_matrix reads all four pose types; decode_color/decode_depth both image types)
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
CAMERA_INFO_TYPES = ("sensor_msgs/msg/CameraInfo",)
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseWithCovarianceStamped",
              "geometry_msgs/msg/TransformStamped")


class FrameLoader:
    """One pass over the bag: images paired with camera_info, interpolated pose and GT depth."""

    def __init__(self, opts: ReplayOptions):
        self.opts = opts
        self.drops: Counter[str] = Counter()
        self.drop_reasons: dict[str, str] = {}  # drop category -> the first message's error (what to fix)
        self.read_error: str | None = None  # why the bag could not be read to its end, if it could not
        self.images_read = 0
        self.has_gt = False
        self.world_frame: str | None = None if opts.world_frame is None else opts.world_frame.lstrip("/")

    def _drop(self, category: str, err: Exception | None = None) -> None:
        self.drops[category] += 1
        if err is not None:
            self.drop_reasons.setdefault(category, str(err) or type(err).__name__)

    def _check_topics(self, topics: dict[str, str]) -> bool:
        """ValueError naming a missing topic or one of the wrong type (with what the bag has); -> GT depth present."""
        o = self.opts
        listing = "\n  ".join(f"{t} [{ty}]" for t, ty in sorted(topics.items())) or "(none)"
        missing = [t for t in (o.image_topic, o.camera_info_topic, o.pose_topic) if t not in topics]
        if missing:
            raise ValueError(f"topic(s) {', '.join(missing)} not in {o.bag}; the bag has:\n  {listing}")
        has_gt = o.gt_depth_topic in topics
        for topic, accepted in ((o.image_topic, IMAGE_TYPES), (o.camera_info_topic, CAMERA_INFO_TYPES),
                                (o.pose_topic, POSE_TYPES)) + (((o.gt_depth_topic, IMAGE_TYPES),) if has_gt else ()):
            if topics[topic] not in accepted:
                raise ValueError(f"topic {topic} carries {topics[topic]}, expected {' or '.join(accepted)}; the bag has:\n  {listing}")
        return has_gt

    def _check_all_topics_read(self, bag: BagReader, topics: list[str], read: Counter) -> None:
        """ValueError for a required topic the bag's index lists messages on but whose reading gave none,
        not even one that failed to deserialise: rosbags skips storage channels whose type is not the one
        metadata.yaml names, without a word, and the replay would blame the poses or the images instead."""
        for topic in topics:
            listed = bag.message_count([topic])
            if listed and not read[topic] and not bag.decode_errors_by_topic[topic]:
                raise ValueError(
                    f"{self.opts.bag}: its index lists {listed} messages on {topic} [{bag.topics()[topic]}] but none could be "
                    "read: the metadata.yaml may name another type than the recording holds (for an MCAP bag, "
                    "g2sr-recover-bag SRC OUT rebuilds it from the recorded schemas)")

    def load(self) -> list[Frame]:
        o = self.opts
        with BagReader(o.bag) as bag:
            has_gt = self.has_gt = self._check_topics(bag.topics())
            wanted = [o.image_topic, o.camera_info_topic, o.pose_topic] + ([o.gt_depth_topic] if has_gt else [])
            # the whole bag is buffered (a pose with a wild stamp clears nothing); max_gap_s is how far apart
            # bracketing poses may be
            poses = PoseBuffer(history_s=None, tolerance_s=0.0, max_gap_s=o.pose_tolerance_s)
            infos: list[tuple[int, np.ndarray, int, int]] = []
            images: list[tuple[int, object]] = []
            depths: dict[int, object] = {}
            read: Counter[str] = Counter()
            for topic, _type, _t, msg in bag.messages(wanted):
                read[topic] += 1
                try:
                    stamp = stamp_to_ns(msg.header.stamp)
                    if topic == o.pose_topic:
                        frame = msg.header.frame_id.lstrip("/")
                        if frame and self.world_frame is None:
                            self.world_frame = frame
                        if frame and frame != self.world_frame:  # its splats would go out in the wrong frame
                            self._drop("pose_wrong_frame", ValueError(f"pose in frame {frame!r}, the map's is {self.world_frame!r}"))
                            continue
                        status = poses.add(stamp, pose_to_matrix(msg))
                        if status != "ok":
                            self._drop(f"pose_{status}")
                    elif topic == o.camera_info_topic:
                        infos.append((stamp, *intrinsics_from_camera_info(msg), msg.header.frame_id.lstrip("/")))
                    elif topic == o.image_topic:
                        images.append((stamp, msg))
                    else:
                        depths[stamp] = msg
                except (MessageDecodeError, AttributeError, ValueError) as err:
                    self._drop(f"bad_{topic.strip('/').replace('/', '_')}", err)
            self.drops["bag_decode_errors"] += bag.decode_errors
            if bag.read_error is not None:  # a damaged chunk: the rest of the bag could not be read
                self.drops["bag_unread_messages"] += max(0, bag.message_count(wanted) - sum(read.values()) - bag.decode_errors)
                self.read_error = bag.read_error
            else:
                self._check_all_topics_read(bag, [o.image_topic, o.camera_info_topic, o.pose_topic], read)
        if not infos:
            raise ValueError(f"no valid camera_info on {o.camera_info_topic}")
        info_stamps = np.array([s for s, *_ in infos])
        depth_stamps = np.array(sorted(depths)) if depths else np.zeros(0, dtype=np.int64)
        frames = []
        self.images_read = len(images)
        previous = None
        for stamp, msg in sorted(images, key=lambda x: x[0]):
            if stamp == previous:  # a message recorded twice, or a stuck clock: one pose for both, so one frame
                self._drop("image_duplicate_stamp")
                continue
            previous = stamp
            found = poses.lookup(stamp)
            if found.status != "ok":
                self._drop(f"no_pose_{found.status}")
                continue
            T = found.T_world_cam
            _, K, w, h, info_frame = infos[int(np.abs(info_stamps - stamp).argmin())]
            image_frame = msg.header.frame_id.lstrip("/")
            if o.check_camera_info_frame and image_frame and info_frame and image_frame != info_frame:  # another camera's intrinsics
                self._drop("camera_info_other_frame", ValueError(f"image in frame {image_frame!r}, camera_info in {info_frame!r}"))
                continue
            try:
                rgb, size = decode_if_size(decode_color, msg, w, h)  # a huge claim is not decoded
            except MessageDecodeError as err:
                self._drop("bad_image", err)
                continue
            if size != (w, h):
                self._drop("image_size_mismatch", ValueError(f"image {size[0]}x{size[1]}, camera_info {w}x{h}"))
                continue
            cam = Camera.from_arrays(K, T, w, h)
            gt = None
            if depth_stamps.size:
                j = int(np.abs(depth_stamps - stamp).argmin())
                if abs(int(depth_stamps[j]) - stamp) <= o.depth_tolerance_s * 1e9:
                    try:
                        gt, size = decode_if_size(decode_depth, depths[int(depth_stamps[j])], w, h)
                    except MessageDecodeError as err:
                        self._drop("bad_gt_depth", err)
                        size = None
                    if size is not None and size != (w, h):  # not registered to the colour image: cannot score
                        self._drop("gt_depth_size_mismatch", ValueError(f"depth {size[0]}x{size[1]}, image {w}x{h}"))
                        gt = None
            if o.width and o.height:
                gt = None if gt is None else resize_and_crop(gt, cam, o.width, o.height, interpolation=cv2.INTER_NEAREST)[0]
                rgb, cam = resize_and_crop(rgb, cam, o.width, o.height)
            frames.append(Frame(stamp, rgb, cam, gt))
        return frames


class Replay:
    def __init__(self, opts: ReplayOptions):
        if opts.views not in (2, 3):
            raise ValueError(f"--views must be 2 or 3, got {opts.views}")
        if opts.method not in ("g2sr", "dense"):
            raise ValueError(f"--method must be 'g2sr' or 'dense', got {opts.method!r}")
        self.opts = opts
        self.render_cfg = RenderConfig()
        self.reconstructor = Reconstructor(opts.reconstructor) if opts.method == "g2sr" else None
        self.dense = (
            DenseFlowTriangulator(opts.reconstructor.flow_config(), device=opts.device) if opts.method == "dense" else None
        )
        self.metrics: list[DepthMetrics] = []
        self.stage_ms: dict[str, list[float]] = {}
        self.peak_mb: list[float] = []
        self.splat_counts: list[int] = []
        self.empty_windows = 0  # reconstructed, but no surfel (zero baseline, uniform views, nothing tracked)
        self.uniform_view_windows = 0  # with a view whose pixels all but agree (its problems give no surfel)
        self.map_parts: list[Surfels] = []
        self.failures: Counter[str] = Counter()

    def _reconstruct(self, frames: list[Frame]) -> tuple[object, dict[str, float]]:
        imgs, cams = [f.rgb for f in frames], [f.camera for f in frames]
        if self.reconstructor is not None:
            rec = self.reconstructor.reconstruct(imgs, cams)
            self.uniform_view_windows += bool(rec.uniform_views)
            return rec.surfels, rec.timings_ms
        t0 = time.perf_counter()
        dp = self.dense.triangulate_window(imgs, cams)
        return dp.points, {**dp.timings_ms, "total": 1e3 * (time.perf_counter() - t0)}

    def _render(self, result, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
        cam = cam.to(self.opts.device)
        if isinstance(result, Surfels):
            r = render_surfels(cam, result, self.render_cfg)
            return r.depth.cpu().numpy(), r.opacity.cpu().numpy()
        depth, opacity = render_points_depth(cam, result)
        return depth.cpu().numpy(), opacity.cpu().numpy()

    def run_window(self, frames: list[Frame], win: Window) -> tuple[object, float]:
        ctx = [frames[i] for i in win.context]
        with PeakMemory(self.opts.device) as pm:
            result, timings = self._reconstruct(ctx)
        self.peak_mb.append(pm.peak_mb)
        for k, v in timings.items():
            self.stage_ms.setdefault(k, []).append(v)
        self.splat_counts.append(len(result))
        self.empty_windows += len(result) == 0
        t0 = time.perf_counter()
        for ti in win.targets:
            tgt = frames[ti]
            depth, opacity = self._render(result, tgt.camera)
            if tgt.gt_depth is not None:
                self.metrics.append(depth_metrics(depth, opacity, tgt.gt_depth))
        self.stage_ms.setdefault("render", []).append(1e3 * (time.perf_counter() - t0) / max(1, len(win.targets)))
        return result, timings["total"]

    def summary(self, frames_loaded: int, windows_planned: int, drops: Counter) -> dict:
        m = mean_metrics(self.metrics)
        total = self.stage_ms.get("total", [])
        return {
            "bag": str(self.opts.bag),
            "method": self.opts.method if self.opts.method == "dense" else f"g2sr-{self.opts.reconstructor.detector}",
            "views": self.opts.views,
            "three_view_mode": self.opts.reconstructor.three_view_mode if self.opts.views == 3 else None,
            "context_gap": self.opts.context_gap,
            "device": self.opts.device,
            "frames": frames_loaded,
            "windows": len(total),
            "windows_planned": windows_planned,
            "windows_empty": self.empty_windows,
            "windows_uniform_view": self.uniform_view_windows,
            "windows_scored": len(self.metrics),
            **m,
            "rps": 1e3 / median(total) if total else math.nan,
            "peak_mem_mb": max(self.peak_mb) if self.peak_mb else math.nan,
            "per_stage_ms": {k: median(v) for k, v in self.stage_ms.items()},
            "splats_per_window": median([float(c) for c in self.splat_counts]),
            "dropped": {**drops, **{f"window_{k}": v for k, v in self.failures.items()}},
        }


def print_table(summary: dict, out=None) -> None:
    out = sys.stdout if out is None else out  # at call time: a redirected stdout is the one to use
    rows = [
        ("method", summary["method"]),
        ("windows (scored targets)", f"{summary['windows']} ({summary['windows_scored']})"
         + (f", {summary['windows_empty']} with no surfel" if summary.get("windows_empty") else "")
         + (f", {summary['windows_uniform_view']} with a uniform view ({UNIFORM_VIEW_CAUSES}?)"
            if summary.get("windows_uniform_view") else "")),
        ("AbsDiff [m]", f"{summary['abs_diff_m']:.4f}"),
        ("AbsRel [%]", f"{100 * summary['abs_rel']:.2f}"),
        ("delta<1.25 [%]", f"{100 * summary['delta_125']:.2f}"),
        ("coverage [%]", f"{100 * summary['coverage']:.2f}"),
        ("RPS", f"{summary['rps']:.2f}"),
        ("peak mem [MB]", f"{summary['peak_mem_mb']:.1f}"),
        ("splats / window", f"{summary['splats_per_window']:.0f}"),
        ("per stage [ms]", ", ".join(f"{k} {v:.1f}" for k, v in summary["per_stage_ms"].items())),
        ("dropped", ", ".join(f"{k} {v}" for k, v in summary["dropped"].items() if v) or "none"),
    ]
    rows += [(f"  first {k}", v) for k, v in summary.get("drop_reasons", {}).items()]
    width = max(len(k) for k, _ in rows)
    print("-" * 64, file=out)
    for k, v in rows:
        print(f"{k:<{width}}  {v}", file=out)
    print("-" * 64, file=out)


OUTPUT_FILES = ("splats.ply", "mesh.ply", "output")  # output: the bag of the node's topics


OUTPUT_TOPIC_PREFIX = "/g2sr/"  # every topic of the output bag


def _output_bag_problem(bag_path: Path) -> str | None:
    """Why the bag at bag_path is not an earlier replay's output bag, which may be replaced: it holds topics
    no replay writes (a user's recording saved as DIR/output), or it cannot be read to tell."""
    try:
        with BagReader(bag_path) as bag:
            foreign = sorted(t for t in bag.topics() if not t.startswith(OUTPUT_TOPIC_PREFIX))
    except (ValueError, OSError) as err:
        return f"cannot be read to tell whether this replay wrote it ({err})"
    return f"is a bag this replay did not write (it holds {', '.join(foreign)})" if foreign else None


def _check_out(opts: ReplayOptions) -> None:
    """Before any work: --out must be a folder (or not yet exist), and its output/ a bag or absent."""
    out, bag_path = opts.out, opts.out / "output"
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")
    source = opts.bag.resolve()
    for name in (*OUTPUT_FILES, "metrics.json"):
        target = (out / name).resolve()
        if target == source or target in source.parents:  # e.g. a recording made with `ros2 bag record -o output`
            raise ValueError(f"--out {out}: writing {out / name} would replace the input bag {opts.bag}; choose another --out")
    if opts.write_bag:
        try:
            BagWriter.check_target(bag_path, overwrite=True)
        except FileExistsError:
            raise ValueError(f"{bag_path} exists and is not a rosbag2 bag: not replacing it (move it, or pass --no-output-bag)") from None
        problem = _output_bag_problem(bag_path) if bag_path.exists() else None
        if problem is not None:
            raise ValueError(f"{bag_path} {problem}: not replacing it (move it, choose another --out, or pass --no-output-bag)")


def _check_frames(opts: ReplayOptions, loader: FrameLoader, frames: list[Frame]) -> None:
    """After loading, before any work: ValueError when no frame is usable or a stamp cannot be written."""
    if not frames:
        dropped = ", ".join(f"{k} {v}" for k, v in loader.drops.items() if v) or "none"
        reasons = "".join(f"\n  {k}: {v}" for k, v in loader.drop_reasons.items())
        raise ValueError(f"no usable image: {loader.images_read} on {opts.image_topic}, dropped: {dropped}{reasons}")
    first = frames[0].stamp_ns  # frames are sorted by stamp
    if opts.write_bag and first < 0:
        raise ValueError(f"image stamps before 1970 (the first: {first} ns) cannot be an output bag's log times; "
                         "pass --no-output-bag, or fix the camera driver's clock")
    if not loader.has_gt:
        print(f"g2sr-replay: {opts.gt_depth_topic} is not in the bag: no depth is scored (--gt-depth-topic)", file=sys.stderr)


def run_replay(opts: ReplayOptions) -> dict:
    out = opts.out
    if opts.window_stride < 1 or (opts.max_windows is not None and opts.max_windows < 0):
        raise ValueError(f"window_stride must be >= 1 and max_windows >= 0, got {opts.window_stride}, {opts.max_windows}")
    _check_out(opts)
    out.mkdir(parents=True, exist_ok=True)
    loader = FrameLoader(opts)
    frames = loader.load()
    world = loader.world_frame or WORLD_FRAME
    _check_frames(opts, loader, frames)
    if opts.context_gap is not None:
        windows = plan_windows(len(frames), opts.views, opts.context_gap, opts.window_stride)
    else:
        node = NodeConfig()
        windows = keyframe_windows(frames, opts.views, node.keyframe_min_translation_m, node.keyframe_min_rotation_deg)
        windows = windows[:: opts.window_stride]
    if opts.max_windows is not None:
        windows = windows[: opts.max_windows]
    if not windows and opts.max_windows != 0:
        how = (f"--context-gap {opts.context_gap} needs {(opts.views - 1) * opts.context_gap + 1} frames" if opts.context_gap
               else "the keyframe policy found too few keyframes (pass --context-gap N to choose frames by index)")
        raise ValueError(f"{len(frames)} usable frames make no {opts.views}-view window: {how}")
    map_every = opts.map_every or opts.context_gap or 1
    replay = Replay(opts)
    if replay.reconstructor is not None and replay.reconstructor.compiles_kernels:  # before the progress bar, saying so
        if opts.progress:
            print("compiling kernels (once per process; minutes the first time on a machine) ...", file=sys.stderr, flush=True)
        seconds = replay.reconstructor.warm_up(opts.views)
        if opts.progress:
            print(f"kernels compiled in {seconds:.1f} s", file=sys.stderr)
    tsdf = TsdfMap(opts.tsdf)
    bag_path = out / "output"
    writer = BagWriter(bag_path, overwrite=True) if opts.write_bag else None
    summary: dict = {}
    crashed = False
    try:
        for wi, win in enumerate(tqdm(windows, desc="windows", unit="win", disable=not opts.progress)):
            try:
                result, _ = replay.run_window(frames, win)
            except (ValueError, RuntimeError) as exc:
                replay.failures[type(exc).__name__] += 1
                tqdm.write(f"window {wi} failed: {exc}")
                continue
            if wi % map_every or not isinstance(result, Surfels):
                continue
            ref = frames[win.context[0]]
            depth, _ = replay._render(result, ref.camera)
            replay.map_parts.append(result.to("cpu"))
            K, T = ref.camera.K.cpu().numpy().astype(np.float64), ref.camera.T_world_cam.cpu().numpy().astype(np.float64)
            tsdf.integrate(depth.astype(np.float32), ref.rgb, K, T)
            if writer is not None:
                w, h = ref.camera.width, ref.camera.height
                writer.write("/g2sr/splats", surfels_to_pointcloud2(result.to("cpu"), ref.stamp_ns, world), ref.stamp_ns)
                writer.write("/g2sr/depth", depth_to_image_msg(depth.astype(np.float32), ref.stamp_ns, OPTICAL_FRAME), ref.stamp_ns)
                writer.write("/g2sr/depth/camera_info", camera_info_msg(K, w, h, ref.stamp_ns, OPTICAL_FRAME), ref.stamp_ns)
                writer.write("/g2sr/image", color_to_image_msg(ref.rgb, ref.stamp_ns, OPTICAL_FRAME), ref.stamp_ns)
                writer.write("/g2sr/pose", matrix_to_pose_stamped(T, ref.stamp_ns, world), ref.stamp_ns)
    except KeyboardInterrupt:
        tqdm.write("interrupted: writing what was reconstructed so far")
    except BaseException:
        crashed = True
        raise
    finally:
        # every output gets its own attempt: one that fails (a full disk) must not cost the others, and
        # the bag must be closed (its metadata written) whatever happened
        summary = replay.summary(len(frames), len(windows), loader.drops)
        summary["world_frame"] = world
        if loader.read_error is not None:
            summary["bag_read_error"] = loader.read_error
        if loader.drop_reasons:
            summary["drop_reasons"] = loader.drop_reasons
        errors, written = [], []

        def attempt(name: str, write) -> None:
            try:
                if write() is not None:
                    written.append(name)
            except Exception as exc:  # noqa: BLE001 - reported in metrics.json and on the console
                errors.append(f"{name}: {type(exc).__name__}: {exc}")
                tqdm.write(f"could not write {out / name}: {exc}")

        # no surfel in the mapped windows (a camera that never moved): an earlier run's outputs stay (named
        # stale below); with none there, the empty ones are written
        empty = not any(len(part) for part in replay.map_parts)

        def earlier(name: str) -> bool:
            return empty and ((out / name).exists() or (out / name).is_symlink())

        if replay.map_parts:
            if not earlier("splats.ply"):
                attempt("splats.ply", lambda: write_splat_ply(out / "splats.ply", Surfels.cat(replay.map_parts)))
            if not earlier("mesh.ply"):
                attempt("mesh.ply", lambda: write_mesh_ply(out / "mesh.ply", tsdf.extract_mesh()))
            if writer is not None and frames:
                stamp = frames[-1].stamp_ns
                attempt("output (mesh)", lambda: writer.write_raw("/g2sr/mesh", "visualization_msgs/msg/MarkerArray",
                                                                  serialize_mesh_blocks(tsdf.mesh_blocks(), [], stamp, world), stamp))
        if writer is not None:
            def close_output() -> Path | None:
                # no window made it, or the run crashed or mapped no surfel with an earlier run's bag there:
                # that bag stays (named stale below); otherwise it is replaced only now, by this run's closed bag
                if not writer.counts or (crashed and (bag_path.exists() or bag_path.is_symlink())) or earlier("output"):
                    writer.discard()
                    return None
                writer.close()
                return bag_path

            attempt("output", close_output)
        summary["outputs"] = written
        stale = [name for name in OUTPUT_FILES if name not in written and (out / name).exists()]
        if stale:  # from an earlier run into this folder: say so rather than let them pass for this run's
            summary["stale_outputs"] = stale
            tqdm.write(f"{', '.join(stale)} in {out} are from an earlier run (this run wrote none)")
        if errors:
            summary["output_errors"] = errors
        write_text_atomically(out / "metrics.json", json_text(summary))
    return summary


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="g2sr-replay", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bag", type=Path, help="rosbag2 directory (MCAP or sqlite3) or a .mcap file")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--image-topic", default="/camera/color/image_raw")
    p.add_argument("--camera-info-topic", default="/camera/color/camera_info")
    p.add_argument("--pose-topic", default="/camera/pose")
    p.add_argument("--gt-depth-topic", default="/camera/depth/image_raw")
    p.add_argument("--no-camera-info-frame-check", action="store_true",
                   help="use the camera_info whatever its frame_id (a bag that names the one camera in two ways); by "
                        "default an image whose camera_info has another frame_id is dropped: another camera's intrinsics")
    p.add_argument("--world-frame", default=None,
                   help="the poses' frame, which the outputs are labelled with (default: the first pose's, else map); "
                        "poses in another frame are dropped")
    p.add_argument("--views", type=int, choices=(2, 3), default=2)
    p.add_argument("--context-gap", type=at_least(2), default=None, help="frames between context views (default: keyframe policy)")
    p.add_argument("--window-stride", type=at_least(1), default=1,
                   help="first frames of consecutive windows differ by this (keyframe policy: every N-th window)")
    p.add_argument("--width", type=image_side(), default=None)
    p.add_argument("--height", type=image_side(), default=None)
    p.add_argument("--device", default="cpu", help="cpu | cuda")
    p.add_argument("--max-windows", type=at_least(0), default=None)
    p.add_argument("--method", choices=("g2sr", "dense"), default="g2sr", help="dense: per-pixel DIS-flow triangulation baseline")
    p.add_argument("--detector", choices=("learned", "grid"), default="learned")
    p.add_argument("--weights", default=None, help="detector weights (default: shipped)")
    p.add_argument("--three-view-mode", choices=("joint", "pairs"), default=ReconstructorConfig.three_view_mode)
    p.add_argument("--flow-preset", default=ReconstructorConfig.flow_preset)
    p.add_argument("--flow-finest-scale", type=int, default=None,
                   help="DIS finest pyramid level (default: the preset's; 0 = full resolution, more accurate, ~3x the flow time)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="any reconstruction setting, e.g. fb_threshold_px=2 or triangulation.min_parallax_deg=1 (repeatable)")
    p.add_argument("--map-every", type=at_least(1), default=None, help="add every n-th window to splats.ply/mesh.ply (default: context gap)")
    p.add_argument("--voxel-size", type=finite_number(0.0, 10.0, above_minimum=True), default=TsdfConfig.voxel_size,
                   help="TSDF voxel edge in metres (the truncation is 4 voxels)")
    p.add_argument("--no-output-bag", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    use_persistent_compile_cache()
    a = build_parser().parse_args(argv)
    if (a.width is None) != (a.height is None):
        print("g2sr-replay: --width and --height go together", file=sys.stderr)
        return 2
    try:
        reconstructor = override_config(
            ReconstructorConfig(detector=a.detector, weights_path=a.weights, three_view_mode=a.three_view_mode,
                                flow_preset=a.flow_preset, flow_finest_scale=a.flow_finest_scale, device=a.device), a.set)
    except ValueError as exc:
        print(f"g2sr-replay: {exc}", file=sys.stderr)
        return 2
    opts = ReplayOptions(
        bag=a.bag, out=a.out, image_topic=a.image_topic, camera_info_topic=a.camera_info_topic, pose_topic=a.pose_topic,
        gt_depth_topic=a.gt_depth_topic, check_camera_info_frame=not a.no_camera_info_frame_check, world_frame=a.world_frame, views=a.views, context_gap=a.context_gap, window_stride=a.window_stride,
        width=a.width, height=a.height, device=reconstructor.device, max_windows=a.max_windows, method=a.method,
        map_every=a.map_every, write_bag=not a.no_output_bag, progress=not a.quiet,
        reconstructor=reconstructor,
        tsdf=TsdfConfig(voxel_size=a.voxel_size, sdf_trunc=4 * a.voxel_size),
    )
    try:
        summary = run_replay(opts)
    except (ValueError, OSError) as exc:  # a bad bag, topic or output folder
        print(f"g2sr-replay: {exc}", file=sys.stderr)
        return 1
    print_table(summary)
    print(f"wrote {opts.out / 'metrics.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
