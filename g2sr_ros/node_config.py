"""The node's parameters as a plain, validated dataclass, and their mapping onto the core configs.

ROS parameters map 1:1 onto ``NodeConfig`` fields (same names); ``config/g2sr.yaml`` documents each.
The rclpy layer only declares them from ``NodeConfig`` defaults and calls ``from_mapping``.
"""
from __future__ import annotations

import array
import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from g2sr_core.geometry import quat_to_rotmat
from g2sr_core.pipeline import MAX_BLOCK_SIZE, MAX_WORLD_COORDINATE_M
from g2sr_core.tsdf import MESH_BLOCK_KEY_LIMIT
from g2sr_ros.cli_args import MAX_DURATION_S
from msg_adapters.pointcloud import MAX_SPLAT_POINTS

IMAGE_TRANSPORTS = ("raw", "compressed")
POSE_TYPES = ("pose", "odometry")
INPUT_QOS = ("sensor_data", "reliable", "system_default")
DETECTORS = ("learned", "grid")
THREE_VIEW_MODES = ("joint", "pairs")
MAP_DROP_POLICIES = ("oldest", "farthest")

# Smallest mesh block whose keys hold a map twice the cameras' reach from the origin (mesh_blocks' packing)
MIN_MESH_BLOCK_M = 2 * MAX_WORLD_COORDINATE_M / MESH_BLOCK_KEY_LIMIT
# Messages a subscription may hold: 10,000 VGA images are 9 GB already
MAX_INPUT_QOS_DEPTH = 10_000

# Parameters that shape subscriptions, threads or devices: changing them needs a restart.
READ_ONLY = frozenset({"image_transport", "pose_type", "input_qos", "input_qos_depth", "queue_size", "device", "world_frame"})

# Parameters every rclpy node has of its own (a parameters file may set them for every node: "/**")
ROS_NODE_PARAMETERS = frozenset({"use_sim_time", "start_type_description_service"})


def unknown_parameters(names: Any) -> list[str]:
    """The names among ``names`` that are neither NodeConfig fields nor parameters of rclpy's own (such as
    use_sim_time or qos_overrides.*), sorted: misspelt or stale names, which the node would not use."""
    known = PARAMETER_NAMES | ROS_NODE_PARAMETERS
    return sorted(str(n) for n in names if str(n) not in known and not str(n).startswith("qos_overrides."))


@dataclass(frozen=True)
class NodeConfig:
    # inputs
    image_transport: str = "raw"
    pose_type: str = "pose"
    T_pose_camera: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)  # x y z qx qy qz qw
    input_qos: str = "sensor_data"
    input_qos_depth: int = 10
    world_frame: str = "map"
    camera_frame: str = ""  # "" = the image's header.frame_id (checked against its camera_info's); else used as is
    # sync and poses
    sync_slop_s: float = 0.02
    sync_timeout_s: float = 1.0
    sync_warn_after_s: float = 5.0
    pose_history_s: float = 10.0
    pose_tolerance_s: float = 0.005
    pose_max_gap_s: float = 0.5
    pose_wait_s: float = 1.0
    # keyframes and the worker
    keyframe_min_translation_m: float = 0.05
    keyframe_min_rotation_deg: float = 5.0
    window_size: int = 2
    queue_size: int = 2
    map_while_compiling: bool = True  # windows run uncompiled while the kernels compile (node._warm_up_if_needed)
    # reconstruction (g2sr_core.pipeline.ReconstructorConfig)
    detector: str = "learned"
    weights_path: str = ""  # "": the weights shipped with the package
    block_size: int = 8
    splats_per_block: int = 4
    flow_preset: str = "medium"
    flow_finest_scale: int = -1  # -1: the preset's (ROS parameters have no None)
    fb_threshold_px: float = 3.0
    border_margin_px: float = 8.0
    three_view_mode: str = "pairs"
    detector_bf16: bool = True
    device: str = "cpu"
    # outputs
    publish_depth: bool = True
    max_map_splats: int = 500_000
    map_drop_policy: str = "oldest"
    map_period_s: float = 2.0
    mesh_enabled: bool = True
    mesh_period_s: float = 2.0
    mesh_block_size_m: float = 1.0
    max_triangles: int = 200_000
    tsdf_voxel_size_m: float = 0.02
    tsdf_sdf_trunc_m: float = 0.08
    tsdf_max_depth_m: float = 5.0
    tsdf_clear_radius_m: float = 8.0  # 0: never clear
    diagnostics_period_s: float = 1.0
    output_dir: str = "g2sr_output"

    def __post_init__(self) -> None:
        errors = self.errors()
        if errors:
            raise ValueError("; ".join(errors))

    def errors(self) -> list[str]:
        e: list[str] = []

        def choice(name: str, options: tuple[str, ...]) -> None:
            if getattr(self, name) not in options:
                e.append(f"{name} must be one of {list(options)}, got {getattr(self, name)!r}")

        def positive(*names: str, allow_zero: bool = False) -> None:
            for n in names:
                v = getattr(self, n)
                if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
                    e.append(f"{n} must be {'>= 0' if allow_zero else '> 0'} and finite, got {v}")

        choice("image_transport", IMAGE_TRANSPORTS)
        choice("pose_type", POSE_TYPES)
        choice("input_qos", INPUT_QOS)
        choice("detector", DETECTORS)
        choice("three_view_mode", THREE_VIEW_MODES)
        choice("map_drop_policy", MAP_DROP_POLICIES)
        if self.window_size not in (2, 3):
            e.append(f"window_size must be 2 or 3, got {self.window_size}")
        positive("sync_timeout_s", "sync_warn_after_s", "pose_history_s", "pose_max_gap_s", "pose_wait_s", "fb_threshold_px",
                 "map_period_s", "mesh_period_s", "mesh_block_size_m", "tsdf_voxel_size_m", "tsdf_sdf_trunc_m", "tsdf_max_depth_m",
                 "diagnostics_period_s")
        positive("sync_slop_s", "pose_tolerance_s", "keyframe_min_translation_m", "keyframe_min_rotation_deg",
                 "tsdf_clear_radius_m", "border_margin_px", allow_zero=True)
        for f in fields(self):  # durations become integer nanoseconds: 1e300 s overflowed at apply time
            v = getattr(self, f.name)
            if f.name.endswith("_s") and isinstance(v, float) and math.isfinite(v) and v > MAX_DURATION_S:
                e.append(f"{f.name} must be <= {MAX_DURATION_S:g} s, got {v}")
        if self.keyframe_min_translation_m == 0 and self.keyframe_min_rotation_deg == 0:
            e.append("keyframe_min_translation_m and keyframe_min_rotation_deg cannot both be 0")
        if self.keyframe_min_rotation_deg > 180:  # no rotation is larger: the test never fired (no keyframe at all without the other)
            e.append(f"keyframe_min_rotation_deg must be <= 180 (0 disables the test), got {self.keyframe_min_rotation_deg}")
        for n, lo in (("input_qos_depth", 1), ("queue_size", 1), ("block_size", 2), ("splats_per_block", 1),
                      ("max_map_splats", 1), ("max_triangles", 1)):
            if getattr(self, n) < lo:
                e.append(f"{n} must be >= {lo}, got {getattr(self, n)}")
        if self.flow_finest_scale < -1:
            e.append(f"flow_finest_scale must be -1 (the preset's) or >= 0, got {self.flow_finest_scale}")
        if self.block_size > MAX_BLOCK_SIZE:  # accepted before, then every window failed
            e.append(f"block_size must be <= {MAX_BLOCK_SIZE} px, got {self.block_size}")
        if self.splats_per_block > self.block_size ** 2:  # 10,000 made a million splats and 4 GB from a 128x96 window
            e.append(f"splats_per_block must be <= block_size² = {self.block_size ** 2} (a splat per pixel), got {self.splats_per_block}")
        if self.max_map_splats > MAX_SPLAT_POINTS:  # the map goes out as one PointCloud2: every publish would fail
            e.append(f"max_map_splats must be <= {MAX_SPLAT_POINTS} (one PointCloud2's 32-bit row_step), got {self.max_map_splats}")
        if self.input_qos_depth > MAX_INPUT_QOS_DEPTH:  # 2^31 failed inside rclpy with a TypeError at start
            e.append(f"input_qos_depth must be <= {MAX_INPUT_QOS_DEPTH}, got {self.input_qos_depth}")
        if self.mesh_block_size_m < MIN_MESH_BLOCK_M:  # a map within the world's bounds must fit the block keys
            e.append(f"mesh_block_size_m must be >= {MIN_MESH_BLOCK_M:.3g} m, got {self.mesh_block_size_m}")
        elif math.isfinite(self.mesh_block_size_m) and self.mesh_block_size_m < self.tsdf_voxel_size_m:
            # a block smaller than a voxel holds a triangle or none: one marker per triangle
            e.append(f"mesh_block_size_m ({self.mesh_block_size_m}) must be >= tsdf_voxel_size_m ({self.tsdf_voxel_size_m})")
        if self.tsdf_sdf_trunc_m < self.tsdf_voxel_size_m:
            e.append(f"tsdf_sdf_trunc_m ({self.tsdf_sdf_trunc_m}) must be >= tsdf_voxel_size_m ({self.tsdf_voxel_size_m})")
        if not (self.device == "cpu" or self.device.startswith("cuda")):
            e.append(f"device must be 'cpu' or 'cuda[:N]', got {self.device!r}")
        if not self.world_frame:
            e.append("world_frame must not be empty")
        elif self.world_frame.startswith("/"):  # tf2 refuses such frame ids: no output could be placed
            e.append(f"world_frame must not start with '/' (tf2 frame ids do not), got {self.world_frame!r}")
        if self.camera_frame.startswith("/"):
            e.append(f"camera_frame must not start with '/' (tf2 frame ids do not), got {self.camera_frame!r}")
        if not self.output_dir:
            e.append("output_dir must not be empty")
        else:
            try:
                Path(self.output_dir).expanduser()
            except RuntimeError as err:  # "~user/..." of an unknown user: ~/save would raise later
                e.append(f"output_dir {self.output_dir!r}: {err}")
        t = self.T_pose_camera
        if len(t) != 7 or not all(math.isfinite(x) for x in t):
            e.append(f"T_pose_camera must be 7 finite numbers (x y z qx qy qz qw), got {list(t)}")
        elif abs(math.sqrt(sum(x * x for x in t[3:])) - 1.0) > 1e-3:
            e.append(f"T_pose_camera quaternion (qx qy qz qw) must have unit norm, got {list(t[3:])}")
        return e

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], base: "NodeConfig | None" = None) -> "NodeConfig":
        """Typed config from ROS parameter values (names = fields). Unknown names and wrong types raise ValueError."""
        base = base or cls()
        types = {f.name: type(getattr(base, f.name)) for f in fields(cls)}
        changes: dict[str, Any] = {}
        for name, value in values.items():
            if name not in types:
                raise ValueError(f"unknown parameter {name!r}")
            changes[name] = _coerce(name, value, types[name])
        return replace(base, **changes)

    def as_parameters(self) -> dict[str, Any]:
        """Field values in ROS parameter types (tuples -> lists)."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    def T_pose_camera_matrix(self) -> np.ndarray:  # [4, 4] the camera's pose in the pose message's frame
        x, y, z, qx, qy, qz, qw = self.T_pose_camera
        T = np.eye(4)
        T[:3, :3] = quat_to_rotmat(torch.tensor([qw, qx, qy, qz], dtype=torch.float64)).numpy()
        T[:3, 3] = (x, y, z)
        return T

    def reconstructor_config(self):
        from g2sr_core.pipeline import ReconstructorConfig  # heavy import kept out of config parsing

        return ReconstructorConfig(
            detector=self.detector,
            weights_path=self.weights_path or None,
            block_size=self.block_size,
            splats_per_block=self.splats_per_block,
            flow_preset=self.flow_preset,
            flow_finest_scale=None if self.flow_finest_scale == -1 else self.flow_finest_scale,
            fb_threshold_px=self.fb_threshold_px,
            border_margin_px=self.border_margin_px,
            three_view_mode=self.three_view_mode,
            detector_bf16=self.detector_bf16,
            device=self.device,
        )

    def tsdf_config(self):
        from g2sr_core.tsdf import TsdfConfig

        return TsdfConfig(
            voxel_size=self.tsdf_voxel_size_m,
            sdf_trunc=self.tsdf_sdf_trunc_m,
            max_depth_m=self.tsdf_max_depth_m,
            clear_radius_m=self.tsdf_clear_radius_m or None,
        )


PARAMETER_NAMES = frozenset(f.name for f in fields(NodeConfig))  # the node's own parameters

RECONSTRUCTOR_FIELDS = frozenset({"detector", "weights_path", "block_size", "splats_per_block", "flow_preset",
                                  "flow_finest_scale", "fb_threshold_px", "border_margin_px", "three_view_mode", "detector_bf16",
                                  "device"})
TSDF_FIELDS = frozenset({"tsdf_voxel_size_m", "tsdf_sdf_trunc_m", "tsdf_max_depth_m", "tsdf_clear_radius_m"})


def _coerce(name: str, value: Any, want: type) -> Any:
    """ROS parameter value -> field type; ints are accepted for floats (``-p x:=1``), nothing else is guessed."""
    if want is bool:
        if isinstance(value, bool):
            return value
    elif want is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif want is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif want is str:
        if isinstance(value, str):
            return value
    elif want is tuple:
        # array.array: how rclpy hands over a double array set at run time (ros2 param set, SetParameters)
        if isinstance(value, (list, tuple, np.ndarray, array.array)) and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            return tuple(float(v) for v in value)
    raise ValueError(f"parameter {name!r} must be of type {_TYPE_NAMES[want]}, got {value!r} ({type(value).__name__})")


_TYPE_NAMES = {bool: "bool", int: "integer", float: "double", str: "string", tuple: "double array"}
