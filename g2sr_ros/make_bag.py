"""g2sr-make-bag: convert a posed RGB-D folder into a rosbag2 (MCAP) bag of the G2SR input topics.

Layouts:
- ``g2sr`` (DESIGN.md): color/NNNNNN.jpg|png, depth/NNNNNN.png (uint16), intrinsics.txt (3x3),
  poses.txt (one row-major 4x4 camera-to-world per line, line i = frame i), meta.json (depth_scale,
  depth_invalid, fps; all optional).
- ``tum`` (TUM RGB-D): rgb.txt, depth.txt, groundtruth.txt ("t tx ty tz qx qy qz qw"), each image
  associated with the nearest depth and pose by timestamp; depth scale 5000; intrinsics from
  --intrinsics or the Freiburg calibration named by the folder (fr1/fr2/fr3), else TUM's ROS default.

Output topics: /camera/color/image_raw (rgb8 Image, or JPEG CompressedImage with --compressed),
/camera/color/camera_info, /camera/pose (PoseStamped in ``map``), /camera/depth/image_raw (16UC1 mm).
Stamps are t0 + i/fps over the frames kept by --stride/--max-frames (fps defaults to the source rate
divided by the stride, so motion keeps its real speed). Frames with a missing/unreadable colour
image or a missing/non-finite pose are skipped and counted; depth is resized (nearest) to the colour
size when the two differ.

Depth not registered to colour (Kinect v1, e.g. the 7-Scenes data): give the colour camera with
--intrinsics and the depth camera with --depth-intrinsics; the depth image is resampled into the
colour camera. Without --depth-extrinsic both cameras are assumed to share one optical centre. With
--depth-extrinsic (the colour-from-depth rigid transform, X_colour = R X_depth + t) the source poses
are taken as the depth camera's: depth is forward-projected into the colour camera (nearest, z-buffer)
and the pose written is the colour optical frame's, T_world_colour = T_world_depth T_colour_depth^-1.
--distortion undistorts the colour images to the pinhole --intrinsics model (OpenCV k1,k2,p1,p2[,k3]).
--color-poses replaces the folder's poses with colour-camera poses from a file (e.g. written by
g2sr-refine-poses, which makes them consistent with the colour images); they are written as given.
"""
from __future__ import annotations

import argparse
import json
import math
import re
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional, Sequence

import cv2
import numpy as np
from tqdm import tqdm

from g2sr_core.types import intrinsics_range_problem
from g2sr_ros.bagio import BagWriter
from g2sr_ros.cli_args import at_least, topic_name
from g2sr_ros.demo_bag import COLOR_TOPIC, BagFrame, write_frames_to_bag
from msg_adapters.camera_info import pinhole_problem
from msg_adapters.pose import ROTATION_TOL, quat_xyzw_to_rotmat

DEFAULT_T0_S = 1_700_000_000.0  # a fixed epoch keeps the output deterministic
MAX_T0_S = float(2**31 - 1)  # builtin_interfaces/Time.sec is an int32 (2038)
MIN_FPS, MAX_FPS = 1e-3, 1e6  # stamps at least a microsecond and at most 1,000 s apart
TUM_DEPTH_SCALE = 5000.0
TUM_MAX_DT_S = 0.02  # association window (TUM's associate.py default)
# TUM RGB-D colour calibrations (fx, fy, cx, cy); "ros" is the default TUM documents for unknown sets.
TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
    "ros": (525.0, 525.0, 319.5, 239.5),
}


@dataclass
class FrameSpec:
    """Where one frame's data lives before it is loaded."""

    color: Path
    depth: Optional[Path]
    T_world_cam: Optional[np.ndarray]  # [4, 4]; None = no pose


@dataclass
class Source:
    frames: list[FrameSpec]
    K: np.ndarray  # [3, 3]
    depth_scale: float  # raw units per metre
    depth_invalid: tuple[int, ...]
    fps: float
    depth_K: Optional[np.ndarray] = None  # [3, 3] depth camera, when it differs from the colour camera
    T_color_depth: Optional[np.ndarray] = None  # [4, 4] colour-from-depth; poses are then the depth camera's
    distortion: Optional[np.ndarray] = None  # [4|5] OpenCV k1,k2,p1,p2[,k3] of the colour camera
    color_poses: bool = False  # the frames' poses are the colour camera's even with T_color_depth (--color-poses)
    unposed_images: int = 0  # colour images beyond the last line of poses.txt (not written, counted)
    size: Optional[tuple[int, int]] = None  # (width, height) the intrinsics are for (meta.json), None = the first image's


def register_depth(raw: np.ndarray, depth_K: np.ndarray, color_K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Resample a depth image into a colour camera with the same optical centre: [h, w] -> [height, width].

    Without a baseline the pixel map is affine and independent of depth; nearest sampling keeps depth
    values unblended, pixels outside the depth image get 0 (invalid).
    """
    sx, sy = depth_K[0, 0] / color_K[0, 0], depth_K[1, 1] / color_K[1, 1]
    colour_to_depth = np.array([[sx, 0.0, depth_K[0, 2] - sx * color_K[0, 2]], [0.0, sy, depth_K[1, 2] - sy * color_K[1, 2]]])
    return cv2.warpAffine(raw, colour_to_depth, (width, height), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def register_depth_rigid(raw: np.ndarray, depth_K: np.ndarray, color_K: np.ndarray, T_color_depth: np.ndarray,
                         width: int, height: int, depth_scale: float, invalid: Sequence[int]) -> np.ndarray:
    """Forward-project a depth image into a colour camera offset by ``T_color_depth``: [h, w] -> [height, width].

    Every valid depth pixel is back-projected with ``depth_K``, moved into the colour frame and written
    (nearest pixel, nearest surface wins) with its colour-frame z in the same raw units; 0 = no depth.
    When the colour camera samples finer than the depth camera, the depth image is first upsampled
    (nearest, integer factor) so every colour pixel gets a sample; single empty pixels left by rounding
    (at least 5 of 8 neighbours filled) take the nearest neighbouring surface; disocclusions stay empty.
    """
    k = int(np.ceil(max(color_K[0, 0] / depth_K[0, 0], color_K[1, 1] / depth_K[1, 1]) - 1e-9))
    if k > 1:  # pixel centres: u_k = k (u + 0.5) - 0.5
        raw = np.repeat(np.repeat(raw, k, 0), k, 1)
        depth_K = np.array([[k * depth_K[0, 0], 0.0, k * (depth_K[0, 2] + 0.5) - 0.5],
                            [0.0, k * depth_K[1, 1], k * (depth_K[1, 2] + 0.5) - 0.5], [0.0, 0.0, 1.0]])
    v, u = np.nonzero(~np.isin(raw, tuple(invalid)) & (raw > 0))
    z = raw[v, u].astype(np.float64) / depth_scale
    X = np.stack([(u - depth_K[0, 2]) / depth_K[0, 0] * z, (v - depth_K[1, 2]) / depth_K[1, 1] * z, z], 1)
    X = X @ T_color_depth[:3, :3].T + T_color_depth[:3, 3]
    zc = X[:, 2]
    front = zc > 1e-6
    X, zc = X[front], zc[front]
    uc = np.floor(color_K[0, 0] * X[:, 0] / zc + color_K[0, 2] + 0.5).astype(np.int64)
    vc = np.floor(color_K[1, 1] * X[:, 1] / zc + color_K[1, 2] + 0.5).astype(np.int64)
    inside = (uc >= 0) & (uc < width) & (vc >= 0) & (vc < height)
    zbuf = np.full(height * width, np.inf)
    np.minimum.at(zbuf, vc[inside] * width + uc[inside], zc[inside])
    zbuf = zbuf.reshape(height, width)
    empty = ~np.isfinite(zbuf)
    padded = np.pad(zbuf, 1, constant_values=np.inf)
    neighbours = np.stack([padded[1 + dy:1 + dy + height, 1 + dx:1 + dx + width]
                           for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx])
    fill = empty & (np.isfinite(neighbours).sum(0) >= 5)
    zbuf[fill] = neighbours.min(0)[fill]
    out = np.rint(np.where(np.isfinite(zbuf), zbuf, 0.0) * depth_scale)
    return np.clip(out, 0, np.iinfo(np.uint16).max).astype(np.uint16)


def undistort_color(rgb: np.ndarray, K: np.ndarray, distortion: np.ndarray) -> np.ndarray:
    """Resample a colour image taken through OpenCV distortion ``distortion`` into the pinhole camera ``K``."""
    h, w = rgb.shape[:2]
    mx, my = cv2.initUndistortRectifyMap(K, distortion, None, K, (w, h), cv2.CV_32FC1)
    return cv2.remap(rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _K_from_values(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def detect_layout(folder: Path) -> str:
    if (folder / "rgb.txt").is_file() and (folder / "groundtruth.txt").is_file():
        return "tum"
    if (folder / "color").is_dir() and (folder / "poses.txt").is_file():
        return "g2sr"
    raise ValueError(f"{folder}: neither a g2sr folder (color/, poses.txt) nor a TUM RGB-D folder (rgb.txt, groundtruth.txt)")


def _first_existing(*paths: Path) -> Optional[Path]:
    return next((p for p in paths if p.is_file()), None)


def read_poses(path: Path) -> list[Optional[np.ndarray]]:
    """g2sr poses.txt: line i = frame i's camera-to-world 4x4, row-major; a frame without a pose is a
    blank line, one word, or NaNs only (e.g. nan); '#' comment lines and trailing blank lines are no
    frame. ValueError for a line of another count of numbers, or of several words: it would shift every
    later frame's pose (a header line once did)."""
    lines = path.read_text().splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    poses = []
    for n, line in enumerate(lines, 1):
        if line.lstrip().startswith("#"):
            continue
        words = line.split()
        try:
            vals = np.array([float(v) for v in words], dtype=np.float64)
        except ValueError:
            vals = None
        if vals is not None and vals.size not in (0, 16) and not np.isnan(vals).all():
            raise ValueError(f"{path}:{n}: expected 16 numbers (a row-major 4x4 pose), got {vals.size}")
        if vals is None and len(words) > 1:  # a header or a note, not one word marking a missing pose
            raise ValueError(f"{path}:{n}: not a pose line ({line.strip()[:40]!r}); mark comments with '#'")
        poses.append(vals.reshape(4, 4) if vals is not None and vals.size == 16 else None)
    return poses


def _positive_number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
        raise ValueError(f"{where} must be a positive number, got {value!r}")
    return float(value)


def load_g2sr(folder: Path) -> Source:
    meta_path = folder / "meta.json"
    try:
        meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    except (ValueError, UnicodeDecodeError) as err:  # the bare decode error named no file
        raise ValueError(f"{meta_path}: not valid JSON: {err}") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{meta_path}: expected a JSON object (depth_scale, depth_invalid, fps), got {type(meta).__name__}")
    K = np.loadtxt(folder / "intrinsics.txt", dtype=np.float64).reshape(-1)
    if K.size != 9:
        raise ValueError(f"{folder / 'intrinsics.txt'}: expected a 3x3 matrix, got {K.size} numbers")
    problem = pinhole_problem(K.reshape(3, 3))  # the bag's readers' own check (--intrinsics are valid by construction)
    if problem is not None:
        raise ValueError(f"{folder / 'intrinsics.txt'}: not a pinhole camera matrix: it {problem}")
    invalid = meta.get("depth_invalid", [0])
    invalid = invalid if isinstance(invalid, list) else [invalid]
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in invalid):
        raise ValueError(f"{meta_path}: depth_invalid must be an integer or a list of integers, got {meta['depth_invalid']!r}")
    invalid = tuple(invalid)
    depth_scale = _positive_number(meta.get("depth_scale", 1000.0), f"{meta_path}: depth_scale")
    fps = _positive_number(meta.get("fps", 30.0), f"{meta_path}: fps")
    size = None
    if "width" in meta or "height" in meta:
        size = tuple(int(_positive_number(meta.get(k), f"{meta_path}: {k}")) for k in ("width", "height"))
        if size != (meta.get("width"), meta.get("height")):  # 32.9 was read as 32
            raise ValueError(f"{meta_path}: width and height must be whole numbers, got {meta.get('width')!r}, {meta.get('height')!r}")
    frames = []
    poses = read_poses(folder / "poses.txt")
    unposed = sum(1 for f in (folder / "color").glob("*") if f.suffix in (".jpg", ".png") and f.stem.isdigit() and int(f.stem) >= len(poses))
    for i, T in enumerate(poses):
        stem = f"{i:06d}"
        color = _first_existing(folder / "color" / f"{stem}.jpg", folder / "color" / f"{stem}.png") or folder / "color" / f"{stem}.jpg"
        frames.append(FrameSpec(color, _first_existing(folder / "depth" / f"{stem}.png"), T))
    return Source(frames, K.reshape(3, 3), depth_scale, invalid, fps, unposed_images=unposed, size=size)


def _read_list(path: Path, min_columns: int = 2) -> tuple[np.ndarray, list[list[str]]]:
    """TUM list file -> (timestamps [N], remaining columns per line), sorted by timestamp (the lists are
    meant to be in time order; a shuffled one would otherwise play back and forth); '#' lines are comments.
    ValueError naming the file and line for a line with too few columns or an unreadable timestamp."""
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        try:
            stamp = float(tok[0])
        except ValueError:
            stamp = math.nan
        if len(tok) < min_columns or not math.isfinite(stamp):
            raise ValueError(f"{path}:{n}: expected a timestamp and {min_columns - 1} more column(s), got {line.strip()!r}")
        rows.append((stamp, tok[1:]))
    rows.sort(key=lambda r: r[0])
    return np.asarray([r[0] for r in rows], dtype=np.float64), [r[1] for r in rows]


def _nearest(stamps: np.ndarray, t: float) -> Optional[int]:
    if stamps.size == 0:
        return None
    j = int(np.abs(stamps - t).argmin())
    return j if abs(stamps[j] - t) <= TUM_MAX_DT_S else None


def tum_intrinsics(folder: Path, override: Optional[tuple[float, float, float, float]]) -> np.ndarray:
    if override is not None:
        return _K_from_values(*override)
    m = re.search(r"freiburg([123])", folder.resolve().name)
    return _K_from_values(*TUM_INTRINSICS[f"freiburg{m.group(1)}" if m else "ros"])


def load_tum(folder: Path, intrinsics: Optional[tuple[float, float, float, float]]) -> Source:
    rgb_t, rgb_rest = _read_list(folder / "rgb.txt")
    depth_t, depth_rest = _read_list(folder / "depth.txt") if (folder / "depth.txt").is_file() else (np.zeros(0), [])
    gt_t, gt_rest = _read_list(folder / "groundtruth.txt", min_columns=1)  # a short pose line: no pose, counted
    frames = []
    for t, rest in zip(rgb_t, rgb_rest):
        jd, jp = _nearest(depth_t, t), _nearest(gt_t, t)
        T, v = None, None
        if jp is not None and len(gt_rest[jp]) == 7:
            try:
                v = np.array([float(x) for x in gt_rest[jp]])
            except ValueError:  # an unreadable pose line: the frame has no usable pose (counted when loading)
                pass
        if v is not None:
            T = np.eye(4)
            q = v[3:]
            T[:3, :3] = quat_xyzw_to_rotmat(q / np.linalg.norm(q)) if np.all(np.isfinite(q)) and np.linalg.norm(q) > 0 else np.nan
            T[:3, 3] = v[:3]
        depth = folder / depth_rest[jd][0] if jd is not None else None
        frames.append(FrameSpec(folder / rest[0], depth, T))
    return Source(frames, tum_intrinsics(folder, intrinsics), TUM_DEPTH_SCALE, (0,), 30.0)


def _pose_ok(T: Optional[np.ndarray]) -> bool:
    if T is None or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return bool(np.abs(R.T @ R - np.eye(3)).max() <= ROTATION_TOL and np.linalg.det(R) > 0 and np.allclose(T[3], [0, 0, 0, 1]))


def color_pose(src: Source, T: np.ndarray) -> np.ndarray:
    """A frame's source pose [4, 4] as the colour camera's: with T_color_depth (and not --color-poses)
    the source poses are the depth camera's, T_world_colour = T_world_depth T_colour_depth^-1."""
    return T if src.T_color_depth is None or src.color_poses else T @ np.linalg.inv(src.T_color_depth)


def _check_principal_point(K: np.ndarray, size: tuple[int, int]) -> tuple[int, int]:
    problem = pinhole_problem(K, *size)  # what the bag's readers will check
    if problem is not None:
        raise ValueError(f"the colour camera's K {problem}")
    return size


def read_image(path: Path | None, flags: int) -> np.ndarray | None:
    """The image file at path, None when it is missing or does not wholly decode: cv2.imread fills the
    missing rows of a cut-short JPEG (an interrupted copy) with grey and says so only on stderr, where
    cv2.imdecode of the same bytes refuses them."""
    if path is None or not path.is_file():
        return None
    try:
        data = np.fromfile(path, np.uint8)
        return cv2.imdecode(data, flags) if data.size else None
    except (OSError, cv2.error):
        return None


def load_frames(src: Source, specs: list[FrameSpec], fps: float, t0_ns: int, problems: Counter) -> Iterator[BagFrame]:
    """Load frames lazily, counting in ``problems`` the frames skipped (and those kept without depth) by reason."""
    size = src.size  # (width, height) the intrinsics hold for: meta.json's, else the first frame's
    if size is not None:
        _check_principal_point(src.K, size)
    for i, spec in enumerate(specs):
        if not _pose_ok(spec.T_world_cam):
            problems["skipped: missing, non-finite or non-rotation pose"] += 1
            continue
        bgr = read_image(spec.color, cv2.IMREAD_COLOR)
        if bgr is None:
            problems["skipped: missing or unreadable image"] += 1
            continue
        if size is not None and (bgr.shape[1], bgr.shape[0]) != size:
            like = "as meta.json says" if src.size is not None else "like the first"
            problems[f"skipped: colour image not {size[0]}x{size[1]} {like}"] += 1
            continue
        if size is None:
            size = _check_principal_point(src.K, (bgr.shape[1], bgr.shape[0]))
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        if src.distortion is not None:
            rgb = undistort_color(rgb, src.K, src.distortion)
        depth = None
        raw = read_image(spec.depth, cv2.IMREAD_UNCHANGED)
        if raw is not None and raw.ndim == 2 and raw.dtype == np.uint16:
            if src.depth_K is not None and (problem := pinhole_problem(src.depth_K, raw.shape[1], raw.shape[0])):
                raise ValueError(f"the depth camera's K {problem}")  # else every depth pixel lands outside the colour image
            invalid = src.depth_invalid
            if src.T_color_depth is not None:
                depth_K = src.depth_K if src.depth_K is not None else src.K
                raw = register_depth_rigid(raw, depth_K, src.K, src.T_color_depth, rgb.shape[1], rgb.shape[0],
                                           src.depth_scale, src.depth_invalid)
                invalid = (*invalid, 0)  # 0 = nothing projected there
            elif src.depth_K is not None:
                raw = register_depth(raw, src.depth_K, src.K, rgb.shape[1], rgb.shape[0])
            elif raw.shape != rgb.shape[:2]:  # registered depth at another resolution
                raw = cv2.resize(raw, (rgb.shape[1], rgb.shape[0]), interpolation=cv2.INTER_NEAREST)
                problems["depth resized to the colour size"] += 1
            depth = raw.astype(np.float32) / np.float32(src.depth_scale)
            depth[np.isin(raw, invalid)] = np.nan
        else:
            problems["kept without depth"] += 1
        yield BagFrame(rgb, depth, src.K, color_pose(src, spec.T_world_cam), t0_ns + int(round(i * 1e9 / fps)))


def _intrinsics_arg(text: str) -> tuple[float, float, float, float]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 4 or not all(math.isfinite(v) for v in vals) or vals[0] <= 0 or vals[1] <= 0:
        raise argparse.ArgumentTypeError(f"wants fx,fy,cx,cy: finite, with positive focal lengths, got {text!r}")
    beyond = intrinsics_range_problem(*vals)
    if beyond is not None:
        raise argparse.ArgumentTypeError(f"{text!r}: {beyond}")
    return vals  # type: ignore[return-value]


def _floats_arg(text: str, name: str, counts: tuple[int, ...], what: str) -> np.ndarray:
    try:
        vals = np.array([float(v) for v in text.split(",")], dtype=np.float64)
    except ValueError:
        vals = np.zeros(0)
    if vals.size not in counts or not np.all(np.isfinite(vals)):
        raise argparse.ArgumentTypeError(f"{name} wants {what}, got {text!r}")
    return vals


def _distortion_arg(text: str) -> np.ndarray:
    return _floats_arg(text, "--distortion", (4, 5), "k1,k2,p1,p2 or k1,k2,p1,p2,k3 (OpenCV model)")


def _extrinsic_arg(text: str) -> np.ndarray:
    """tx,ty,tz[,rx,ry,rz] (metres; rotation vector in radians) -> [4, 4] colour-from-depth."""
    vals = _floats_arg(text, "--depth-extrinsic", (3, 6), "tx,ty,tz or tx,ty,tz,rx,ry,rz (metres, radians)")
    T = np.eye(4)
    T[:3, 3] = vals[:3]
    if vals.size == 6:
        T[:3, :3] = cv2.Rodrigues(vals[3:].reshape(3, 1))[0]
    return T


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="g2sr-make-bag", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("folder", type=Path, help="posed RGB-D folder")
    p.add_argument("out", type=Path, help="output rosbag2 directory")
    p.add_argument("--compressed", action="store_true", help="colour as JPEG sensor_msgs/CompressedImage")
    p.add_argument("--image-topic", type=topic_name, default=COLOR_TOPIC, help=f"colour topic (default {COLOR_TOPIC})")
    p.add_argument("--jpeg-quality", type=at_least(1, 100), default=90, help="with --compressed: 1..100 (default 90)")
    p.add_argument("--max-frames", type=at_least(1), default=None, help="keep at most N frames (after --stride)")
    p.add_argument("--stride", type=at_least(1), default=1, help="keep every K-th source frame")
    p.add_argument("--fps", type=float, default=None, help="output frame rate (default: source fps / stride)")
    p.add_argument("--t0", type=float, default=DEFAULT_T0_S, help="stamp of the first frame, seconds since the epoch")
    p.add_argument("--layout", choices=("auto", "g2sr", "tum"), default="auto")
    p.add_argument("--intrinsics", type=_intrinsics_arg, default=None,
                   help="colour camera fx,fy,cx,cy (default: intrinsics.txt, or the TUM calibration)")
    p.add_argument("--depth-intrinsics", type=_intrinsics_arg, default=None,
                   help="depth camera fx,fy,cx,cy when depth is not registered to colour (it is resampled into the colour camera)")
    p.add_argument("--depth-extrinsic", type=_extrinsic_arg, default=None, metavar="TX,TY,TZ[,RX,RY,RZ]",
                   help="colour-from-depth transform (X_colour = R X_depth + t; metres, rotation vector in radians): the source "
                        "poses are the depth camera's, depth is projected into the colour camera and the colour camera's pose "
                        "is written (depth camera defaults to the colour intrinsics without --depth-intrinsics; "
                        "write --depth-extrinsic=-0.02,... when the first value is negative)")
    p.add_argument("--distortion", type=_distortion_arg, default=None, metavar="K1,K2,P1,P2[,K3]",
                   help="colour lens distortion (OpenCV model): colour images are undistorted to the pinhole --intrinsics camera "
                        "(write --distortion=-0.1,... when the first value is negative)")
    p.add_argument("--color-poses", type=Path, default=None, metavar="POSES",
                   help="colour camera-to-world poses replacing the folder's (poses.txt layout, one line per source "
                        "frame, e.g. from g2sr-refine-poses); --depth-extrinsic then only registers the depth")
    p.add_argument("--overwrite", action="store_true", help="replace an existing bag at OUT")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    try:
        if not a.folder.is_dir():
            raise FileNotFoundError(f"{a.folder}: no such folder")
        layout = detect_layout(a.folder) if a.layout == "auto" else a.layout
        src = load_tum(a.folder, a.intrinsics) if layout == "tum" else load_g2sr(a.folder)
        if a.intrinsics is not None:
            src.K = _K_from_values(*a.intrinsics)
        if a.depth_intrinsics is not None:
            src.depth_K = _K_from_values(*a.depth_intrinsics)
        src.T_color_depth, src.distortion = a.depth_extrinsic, a.distortion
        if a.color_poses is not None:
            poses = read_poses(a.color_poses)
            if len(poses) != len(src.frames):
                raise ValueError(f"{a.color_poses}: {len(poses)} poses for {len(src.frames)} source frames")
            for spec, T in zip(src.frames, poses):
                spec.T_world_cam = T
            src.color_poses = True
        specs = src.frames[:: a.stride][: a.max_frames]
        fps = a.fps if a.fps is not None else src.fps / a.stride
        if not (math.isfinite(fps) and MIN_FPS <= fps <= MAX_FPS):  # 1e12 gave every frame one stamp; 1e-300 overflowed
            raise ValueError(f"--fps (or the source fps / --stride) must be in {MIN_FPS:g}..{MAX_FPS:g}, got {fps}")
        if not (math.isfinite(a.t0) and 0 <= a.t0 <= MAX_T0_S):
            raise ValueError(f"--t0 must be a time since the epoch, 0..{MAX_T0_S:g} s, got {a.t0}")
        last_s = a.t0 + max(0, len(specs) - 1) / fps
        if last_s > MAX_T0_S:
            raise ValueError(f"the last frame's stamp would be {last_s:.6g} s, past {MAX_T0_S:g} s: raise --fps or lower --t0")
        BagWriter.check_target(a.out, a.overwrite, "--overwrite")  # before the work (the writer checks again)
        problems: Counter = Counter()
        if src.unposed_images:
            problems["skipped: colour image without a line in poses.txt"] += src.unposed_images
        frames = tqdm(load_frames(src, specs, fps, int(round(a.t0 * 1e9)), problems), total=len(specs), unit="frame",
                      desc="g2sr-make-bag", disable=None)
        counts = write_frames_to_bag(frames, a.out, compressed=a.compressed, overwrite=a.overwrite, image_topic=a.image_topic,
                                     jpeg_quality=a.jpeg_quality)
    except (FileNotFoundError, FileExistsError, ValueError, OSError) as err:
        print(f"g2sr-make-bag: error: {err}", file=sys.stderr)
        return 2
    written = counts.get(a.image_topic, 0)
    if not written:
        print(f"g2sr-make-bag: no frame could be written; {a.out} left as it was", file=sys.stderr)
    print(f"{layout} layout, {len(specs)} frames selected, {written} written to {a.out}")
    for topic, n in sorted(counts.items()):
        print(f"  {topic}: {n}")
    for reason, n in sorted(problems.items()):
        print(f"  {reason}: {n}")
    return 0 if written else 1


if __name__ == "__main__":
    sys.exit(main())
