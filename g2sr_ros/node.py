"""The ``g2sr`` mapping node: posed camera stream in, splats / depth / mesh out.

Thin ROS layer (nvblox_ros style): subscription callbacks only pair, look up poses, decide keyframes,
decode keyframes and enqueue windows; one worker thread reconstructs, renders, fuses and publishes
(another compiles the kernels at start-up).
The maths lives in ``g2sr_core``; message conversion in ``msg_adapters``; the logic in the small
modules next to this one (sync, pose_buffer, keyframes, map_store, node_config).
"""
from __future__ import annotations

import os
import sys
import threading
import time
from collections import Counter, deque
from contextlib import nullcontext
from dataclasses import dataclass, fields
from datetime import datetime
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import (DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data,
                       qos_profile_system_default)
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_srvs.srv import SetBool, Trigger
from visualization_msgs.msg import MarkerArray

from g2sr_core.compiled import Kernels, eager_kernels, kernel_store_dir, use_persistent_compile_cache
from g2sr_core.pipeline import UNIFORM_VIEW_CAUSES  # already loaded through node_config
from g2sr_core.types import Camera, Surfels
from g2sr_ros.keyframes import Keyframe, KeyframeWindow
from g2sr_ros.map_store import MapStore
from g2sr_ros.node_config import PARAMETER_NAMES, READ_ONLY, RECONSTRUCTOR_FIELDS, TSDF_FIELDS, NodeConfig, unknown_parameters
from g2sr_ros.pose_buffer import PoseBuffer
from g2sr_ros.ros_domain import domain_id_problem
from g2sr_ros.sync import ApproxTimeSync, Pair
from g2sr_ros.transport_loss import PublicationGaps
from msg_adapters.camera_info import camera_info_msg, intrinsics_from_camera_info
from msg_adapters.errors import MessageDecodeError
from msg_adapters.image import decode_color, decode_if_size, depth_to_image_msg
from msg_adapters.markers import MeshBlockDiff, serialize_mesh_blocks
from msg_adapters.pointcloud import surfels_to_pointcloud2
from msg_adapters.pose import pose_to_matrix
from msg_adapters.time import stamp_to_ns

HOUSEKEEPING_PERIOD_S = 0.1
STREAM_RESTART_S = 1.0  # stamps going back by more than this (or sync_timeout_s): the stream restarted
LATENCY_HISTORY = 200  # windows kept for the latency percentiles


class ReconstructorLike(Protocol):
    def reconstruct(self, images: Sequence[np.ndarray], cameras: Sequence[Camera], keys: Sequence[Any] | None = None) -> Any:
        """-> an object with ``surfels`` (the window), ``new_surfels`` (without reused problems) and optionally
        ``uniform_views`` (indices of views too uniform to reconstruct, as g2sr_core's Reconstruction)."""
        ...

    def clear_cache(self) -> None: ...


def build_reconstructor(config: NodeConfig) -> ReconstructorLike:
    from g2sr_core.pipeline import Reconstructor  # heavy (torch models): only when a node is built

    return Reconstructor(config.reconstructor_config())


@dataclass(frozen=True)
class _Info:
    K: np.ndarray  # [3, 3]
    width: int
    height: int
    frame_id: str


@dataclass
class _Job:
    window: list[Keyframe]
    enqueued_s: float  # monotonic time the window's newest keyframe was enqueued
    epoch: int = 0  # the node's map epoch when the window was made: ~/reset starts a new one


_DESCRIPTIONS = {  # one line each; config/g2sr.yaml documents them in full
    "image_transport": "raw (sensor_msgs/Image) or compressed (sensor_msgs/CompressedImage) on 'image'",
    "pose_type": "pose (geometry_msgs/PoseStamped) or odometry (nav_msgs/Odometry) on 'pose'",
    "T_pose_camera": "camera optical frame in the pose's child frame: x y z qx qy qz qw",
    "input_qos": "sensor_data | reliable | system_default",
    "window_size": "keyframes per reconstruction window: 2 or 3",
}


def _qos_in(config: NodeConfig) -> QoSProfile:
    base = {"sensor_data": qos_profile_sensor_data, "system_default": qos_profile_system_default}.get(config.input_qos)
    if base is None:
        return QoSProfile(depth=config.input_qos_depth, reliability=ReliabilityPolicy.RELIABLE)
    qos = QoSProfile(depth=config.input_qos_depth)
    qos.reliability, qos.durability, qos.history = base.reliability, base.durability, base.history
    return qos


_QOS_OUT = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
_QOS_LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


class G2srNode(Node):
    """``reconstructor_factory`` builds the reconstruction step from the config (tests pass a double)."""

    def __init__(self, *, reconstructor_factory: Callable[[NodeConfig], ReconstructorLike] = build_reconstructor, **node_kwargs) -> None:
        super().__init__("g2sr", **node_kwargs)
        for f in fields(NodeConfig):
            default = NodeConfig().as_parameters()[f.name]
            self.declare_parameter(
                f.name, default, ParameterDescriptor(description=_DESCRIPTIONS.get(f.name, f.name), dynamic_typing=True)
            )
        values = {f.name: self.get_parameter(f.name).value for f in fields(NodeConfig)}
        self.config = NodeConfig.from_mapping(values)  # ValueError with every reason: main() exits non-zero
        # overrides (parameters file, -p) of names never declared are ignored by rclpy without a word
        unknown = unknown_parameters(getattr(self, "_parameter_overrides", {}))
        if unknown:
            self.get_logger().warning(f"ignoring parameters this node does not have (misspelt?): {', '.join(unknown)}")
        self._factory = reconstructor_factory
        self._reconstructor = reconstructor_factory(self.config)

        self._lock = threading.Lock()  # front end: sync, poses, keyframes, counters
        self._map_lock = threading.Lock()  # map store and TSDF (worker vs services)
        self._cond = threading.Condition()
        self.counts: Counter[str] = Counter()
        self.drops: Counter[str] = Counter()
        self._latencies_ms: deque[float] = deque(maxlen=LATENCY_HISTORY)
        self._last_processing_ms = float("nan")
        self._busy = False  # the worker is reconstructing a window (queue_depth excludes it)
        self._last_window_splats = 0
        self._paused = False
        self._epoch = 0  # ~/reset counts up; windows carry the epoch they were made in
        self._images_behind = 0  # consecutive images far behind the stream (two: it restarted)
        self._last_image_stamp: int | None = None
        self._pending: list[tuple[Pair, float]] = []  # paired frames waiting for a pose
        self._queue: deque[_Job] = deque()
        self._mesh_diff = MeshBlockDiff()  # mesh updates carry only the blocks that changed
        self._mesh_subscribers: frozenset[tuple[int, ...]] = frozenset()  # their endpoint ids
        self._mesh_dirty = self._map_dirty = False
        self._last_mesh_s = self._last_map_s = 0.0
        self._build_state(self.config)

        cfg = self.config
        qos_in = _qos_in(cfg)
        image_type = CompressedImage if cfg.image_transport == "compressed" else Image
        pose_type = Odometry if cfg.pose_type == "odometry" else PoseStamped
        self._sub_image = self._subscribe(image_type, "image", self._on_image, qos_in)
        self._sub_info = self._subscribe(CameraInfo, "camera_info", self._on_info, qos_in)
        self._sub_pose = self._subscribe(pose_type, "pose", self._on_pose, qos_in)
        self.pub_splats = self.create_publisher(PointCloud2, "~/splats", _QOS_OUT)
        self.pub_map = self.create_publisher(PointCloud2, "~/map_splats", _QOS_LATCHED)
        self.pub_depth = self.create_publisher(Image, "~/depth", _QOS_OUT)
        self.pub_depth_info = self.create_publisher(CameraInfo, "~/depth/camera_info", _QOS_OUT)
        self.pub_mesh = self.create_publisher(MarkerArray, "~/mesh", _QOS_LATCHED)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        services = MutuallyExclusiveCallbackGroup()  # saving must not wait behind a burst of images
        self.create_service(Trigger, "~/save", self._on_save, callback_group=services)
        self.create_service(Trigger, "~/reset", self._on_reset, callback_group=services)
        self.create_service(SetBool, "~/pause", self._on_pause, callback_group=services)
        self.create_timer(HOUSEKEEPING_PERIOD_S, self._housekeeping)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._start_s = time.monotonic()  # after the slow imports: the 5-s stall warning counts from here
        self._last_synced_s: float | None = None
        self._last_warn_s = self._last_diag_s = self._start_s
        self._rate_snapshot = (self._start_s, 0, 0)
        self._stop = False
        # kernel compilation (see _warm_up_if_needed): the reconstructor whose kernels are compiled (or need
        # none), and the background thread compiling the current one's
        self._warm_for: ReconstructorLike | None = None
        self._compile_thread: threading.Thread | None = None
        self._worker = threading.Thread(target=self._worker_loop, name="g2sr-worker", daemon=True)
        try:
            self._worker.start()
        except BaseException:  # SIGINT while starting: leave no thread holding a half-built node
            self._stop_worker()
            raise

    def describe(self) -> str:
        cfg = self.config
        return (f"image '{self._sub_image.topic_name}' ({cfg.image_transport}), camera_info '{self._sub_info.topic_name}', "
                f"pose '{self._sub_pose.topic_name}' ({cfg.pose_type}), window {cfg.window_size}, "
                f"detector {cfg.detector} on {cfg.device}")

    # ------------------------------------------------------------------ state and parameters
    def _build_state(self, cfg: NodeConfig) -> None:
        from g2sr_core.tsdf import TsdfMap

        self._sync: ApproxTimeSync[Any, _Info] = ApproxTimeSync(cfg.sync_slop_s, cfg.sync_timeout_s)
        self._poses = self._pose_buffer(cfg)
        self._keyframes = KeyframeWindow(cfg.keyframe_min_translation_m, cfg.keyframe_min_rotation_deg, cfg.window_size)
        self._T_pose_cam = cfg.T_pose_camera_matrix()
        self._map = MapStore(cfg.max_map_splats, cfg.map_drop_policy)
        self._tsdf = TsdfMap(cfg.tsdf_config())

    @staticmethod
    def _pose_buffer(cfg: NodeConfig) -> PoseBuffer:
        return PoseBuffer(cfg.pose_history_s, cfg.pose_tolerance_s, cfg.pose_max_gap_s)

    @staticmethod
    def _restart_ns(cfg: NodeConfig) -> int:
        """Images this far behind the stream, two in a row, are a restarted stream (a bag looping in less
        than pose_history_s was dropped as stamp_backwards on every later pass); one is a late image."""
        return int(min(cfg.pose_history_s, max(STREAM_RESTART_S, cfg.sync_timeout_s)) * 1e9)

    def _on_set_parameters(self, params) -> SetParametersResult:
        changes = {p.name: p.value for p in params if p.name in PARAMETER_NAMES}
        for name in changes:
            if name in READ_ONLY and changes[name] != self.config.as_parameters()[name]:
                return SetParametersResult(successful=False, reason=f"{name} is read-only at runtime: restart the node to change it")
        try:
            new = NodeConfig.from_mapping(changes, base=self.config)
            # only what differs: a parameter file loaded again (same values) must not restart poses or keyframes
            changed = {name for name in changes if getattr(new, name) != getattr(self.config, name)}
            rebuilt = self._factory(new) if RECONSTRUCTOR_FIELDS & changed else None
        except Exception as err:  # noqa: BLE001 - e.g. weights_path unreadable (PermissionError): refused, not raised
            return SetParametersResult(successful=False, reason=f"{type(err).__name__}: {err}")
        if changed:
            self._apply_config(new, rebuilt, changed)
        return SetParametersResult(successful=True)

    def _apply_config(self, new: NodeConfig, reconstructor: ReconstructorLike | None, changed) -> None:
        from g2sr_core.tsdf import TsdfMap

        with self._lock:
            self.config = new
            self._sync.slop_ns, self._sync.timeout_s = int(new.sync_slop_s * 1e9), new.sync_timeout_s
            # the buffer holds camera poses made with the old extrinsic: a new T_pose_camera starts it over
            self._poses = self._pose_buffer(new) if {
                "pose_history_s", "pose_tolerance_s", "pose_max_gap_s", "T_pose_camera"} & set(changed) else self._poses
            self._T_pose_cam = new.T_pose_camera_matrix()
            if {"keyframe_min_translation_m", "keyframe_min_rotation_deg", "window_size", "T_pose_camera"} & set(changed):
                self._keyframes = KeyframeWindow(new.keyframe_min_translation_m, new.keyframe_min_rotation_deg, new.window_size)
        with self._map_lock:
            if reconstructor is not None:
                self._reconstructor = reconstructor
            self._map.max_splats, self._map.drop_policy = new.max_map_splats, new.map_drop_policy
            if self._map.trim():  # a lowered cap holds now, not only from the next window on
                self._map_dirty = True
            if TSDF_FIELDS & set(changed):
                self._tsdf = TsdfMap(new.tsdf_config())  # a new voxel grid: the old mesh is gone
                self._mesh_dirty = True
            elif "mesh_enabled" in changed:
                # off: the latched mesh is taken down (DELETEs) and ~/save writes none; on: it grows from the next window
                self._tsdf.reset()
                self._mesh_dirty = True
        self.get_logger().info(f"parameters updated: {', '.join(sorted(changed))}")

    # ------------------------------------------------------------------ input callbacks
    def _subscribe(self, msg_type, topic: str, handle, qos: QoSProfile):
        """A subscription whose messages go to handle(msg), the ones lost before they arrived counted as
        ``{topic}_lost`` (``PublicationGaps``: a KEEP_LAST history overwritten, a best-effort sample lost)."""
        gaps, sub = PublicationGaps(), None

        def received(msg, info) -> None:  # two parameters: rclpy passes the message info
            lost = gaps.observe(info.get("publication_sequence_number"), sub.get_publisher_count())
            if lost:
                with self._lock:
                    self.drops[f"{topic}_lost"] += lost
                self.get_logger().warning(f"{lost} {topic} message(s) lost before they reached the node: its input history "
                                          f"(input_qos_depth {self.config.input_qos_depth}) overflowed on a loaded machine, or "
                                          "best-effort samples were lost on the network", throttle_duration_sec=5.0)
            handle(msg)

        sub = self.create_subscription(msg_type, topic, received, qos)
        return sub

    def _on_image(self, msg) -> None:
        now = time.monotonic()
        with self._lock:
            self.counts["image"] += 1
            if self._paused:
                self.counts["paused_frames"] += 1
                return
            try:
                stamp = stamp_to_ns(msg.header.stamp)
            except MessageDecodeError:
                self.drops["bad_stamp"] += 1
                return
            last, restart_ns = self._last_image_stamp, self._restart_ns(self.config)
            behind = last is not None and stamp < last - restart_ns
            self._images_behind = self._images_behind + 1 if behind else 0
            if behind and (stamp < last - self._poses.history_ns or self._images_behind >= 2):
                # time jumped back (a bag restarted, sim time reset): start the stream over
                self.get_logger().warning("image stamps jumped back: restarting synchronisation and keyframes")
                self.counts["time_jumps"] += 1
                self._images_behind = 0
                # forget the old timeline only: new-timeline poses / camera_infos may have arrived first (the
                # pose buffer then already restarted itself); old unpaired messages in the sync time out, counted
                cutoff = stamp + restart_ns
                kept = [e for e in self._pending if e[0].stamp_ns <= cutoff]
                self.drops["time_jump_discarded"] += len(self._pending) - len(kept)  # old-timeline frames awaiting a pose
                self._pending = kept
                if (self._poses.latest_stamp_ns or 0) > cutoff:
                    self._poses.clear()
                self._keyframes.reset()
            if not self._images_behind:  # a first image far behind is compared with the next against the same stamp
                self._last_image_stamp = stamp
            self._pending.extend((p, now) for p in self._sync.add_image(stamp, msg, now))
            self._process_pending(now)

    def _on_info(self, msg: CameraInfo) -> None:
        now = time.monotonic()
        with self._lock:
            self.counts["camera_info"] += 1
            try:
                K, w, h = intrinsics_from_camera_info(msg)
                stamp = stamp_to_ns(msg.header.stamp)
            except MessageDecodeError as err:
                self.drops["camera_info_invalid"] += 1
                self.get_logger().warning(f"camera_info dropped: {err}", throttle_duration_sec=5.0)
                return
            self._pending.extend((p, now) for p in self._sync.add_info(stamp, _Info(K, w, h, msg.header.frame_id), now))
            self._process_pending(now)

    def _on_pose(self, msg) -> None:
        now = time.monotonic()
        with self._lock:
            self.counts["pose"] += 1
            try:
                T_world_pose = pose_to_matrix(msg)
                stamp = stamp_to_ns(msg.header.stamp)
            except MessageDecodeError as err:
                self.drops["pose_invalid"] += 1
                self.get_logger().warning(f"pose dropped: {err}", throttle_duration_sec=5.0)
                return
            frame = msg.header.frame_id
            if frame and frame.lstrip("/") != self.config.world_frame.lstrip("/"):  # splats would go out labelled world_frame
                self.drops["pose_wrong_frame"] += 1
                self.get_logger().warning(f"pose dropped: it is in frame {frame!r}, but world_frame is "
                                          f"{self.config.world_frame!r}", throttle_duration_sec=5.0)
                return
            status = self._poses.add(stamp, T_world_pose @ self._T_pose_cam)
            if status in ("nan", "not_rigid"):
                self.drops["pose_invalid"] += 1
                return
            if status == "time_jump":
                self.counts["time_jumps"] += 1
            self._process_pending(now)

    def _process_pending(self, now: float) -> None:
        """Frames that got image + camera_info: interpolate their pose, or wait, or drop (lock held)."""
        keep: list[tuple[Pair, float]] = []
        for pair, received in sorted(self._pending, key=lambda e: e[0].stamp_ns):
            look = self._poses.lookup(pair.stamp_ns)
            if look.status == "ok":
                try:
                    self._on_synced_frame(pair, look.T_world_cam)
                except Exception as err:  # noqa: BLE001 - one bad frame must neither end spin() nor stay pending
                    self.drops["frame_error"] += 1
                    self.get_logger().error(f"frame dropped: {type(err).__name__}: {err}", throttle_duration_sec=5.0)
            elif look.status == "wait" and now - received <= self.config.pose_wait_s:
                keep.append((pair, received))
            else:
                self.drops["pose_timeout" if look.status == "wait" else f"pose_{look.status}"] += 1
        self._pending = keep[-self._sync.max_queue:]
        self.drops["pose_timeout"] += len(keep) - len(self._pending)

    def _on_synced_frame(self, pair: Pair, T_world_cam: np.ndarray) -> None:
        self.counts["synced"] += 1
        self._last_synced_s = time.monotonic()
        info: _Info = pair.info
        image_frame, info_frame = pair.image.header.frame_id.lstrip("/"), info.frame_id.lstrip("/")
        if self.config.camera_frame:
            image_frame = info_frame = self.config.camera_frame
        if image_frame and info_frame and image_frame != info_frame:
            # another camera's intrinsics (e.g. a RealSense remapped to its depth camera_info) reconstruct wrong depth
            self.drops["camera_info_other_frame"] += 1
            self.get_logger().warning(f"frame dropped: the image is in frame {image_frame!r} but its camera_info in "
                                      f"{info_frame!r}: remap camera_info to the image's camera, or set camera_frame if both are that camera",
                                      throttle_duration_sec=5.0)
            return
        frame_id = image_frame or info_frame
        if not frame_id:  # depth and camera_info would go out in frame '', which tf cannot place
            self.drops["no_frame_id"] += 1
            self.get_logger().warning("frame dropped: neither the image nor its camera_info has a header.frame_id "
                                      "(the camera's optical frame): set the parameter camera_frame", throttle_duration_sec=5.0)
            return
        decision = self._keyframes.decide(pair.stamp_ns, T_world_cam)
        if decision != "keyframe":
            if decision == "stamp_backwards":
                self.drops["stamp_backwards"] += 1
            else:
                self.counts["no_motion"] += 1
            return
        try:
            rgb, size = decode_if_size(decode_color, pair.image, info.width, info.height)  # a huge claim is not decoded
        except MessageDecodeError as err:
            self.drops["image_decode"] += 1
            self.get_logger().warning(f"image dropped: {err}", throttle_duration_sec=5.0)
            return
        if size != (info.width, info.height):
            self.drops["size_mismatch"] += 1
            self.get_logger().warning(
                f"image dropped: it is {size[0]}x{size[1]} but its camera_info says {info.width}x{info.height}",
                throttle_duration_sec=5.0,
            )
            return
        self.counts["keyframes"] += 1
        window = self._keyframes.add(Keyframe(pair.stamp_ns, rgb, info.K, T_world_cam, frame_id))
        if window is not None:
            self._enqueue(_Job(window, time.monotonic(), self._epoch))

    def _enqueue(self, job: _Job) -> None:
        with self._cond:
            self._queue.append(job)
            while len(self._queue) > self.config.queue_size:
                self._queue.popleft()  # under overload the freshest window matters most
                self.drops["queue_overflow"] += 1
            self._cond.notify()

    # ------------------------------------------------------------------ worker
    def _warm_up_if_needed(self) -> None:
        """Compile the current reconstructor's detector, triangulation and renderer kernels before
        windows need them (at start and after a parameter change rebuilds it). With ``map_while_compiling`` a
        background thread compiles and the worker reconstructs meanwhile with the same kernels
        uncompiled (eager_kernels: maps from the first keyframes, though slowly, as the compiler holds
        the interpreter lock most of the time); without it the worker compiles first and the callbacks
        keep queueing, and dropping when the queue is full."""
        reconstructor = self._reconstructor
        if reconstructor is self._warm_for or (self._compile_thread is not None and self._compile_thread.is_alive()):
            return  # done, or a compile is running (one at a time: the compiled programs are shared)
        if not getattr(reconstructor, "compiles_kernels", False):
            self._warm_for = reconstructor
        elif self.config.map_while_compiling:
            self._compile_thread = threading.Thread(target=self._warm_up, args=(reconstructor,), name="g2sr-compile", daemon=True)
            self._compile_thread.start()
        else:
            self._warm_up(reconstructor)

    def _warm_up(self, reconstructor: ReconstructorLike) -> None:
        t0 = time.monotonic()
        try:
            reconstructor.warm_up(self.config.window_size)  # type: ignore[attr-defined]
            error = None
        except Exception as err:  # noqa: BLE001 - windows compile the kernels as they run instead
            error = err
        self._warm_for = reconstructor
        if self._stop:
            return
        if error is not None:
            self.get_logger().warning(f"compiling the kernels failed ({type(error).__name__}: {error}); windows compile them as they run")
        else:
            store = kernel_store_dir()
            self.get_logger().info(f"detector, triangulation and renderer kernels compiled in {time.monotonic() - t0:.1f} s "
                                   f"({'kernel store ' + str(store) if store else 'no kernel store'})")
        for name, reason in Kernels.failed().items():
            self.get_logger().warning(f"compiling kernel {name} failed ({reason}); it runs uncompiled")

    @property
    def _compiling(self) -> bool:
        return self._reconstructor is not self._warm_for

    def _worker_loop(self) -> None:
        while True:
            self._warm_up_if_needed()
            with self._cond:
                self._cond.wait_for(lambda: self._stop or bool(self._queue), timeout=HOUSEKEEPING_PERIOD_S)
                if self._stop:
                    return
                job = self._queue.popleft() if self._queue else None
                self._busy = job is not None
            try:
                if job is not None:
                    reconstructor = self._reconstructor  # one for the whole window (parameters may rebuild it)
                    with eager_kernels() if reconstructor is not self._warm_for else nullcontext():
                        self._run_window(job, reconstructor)
                self._publish_maps_if_due()
            except Exception as err:  # noqa: BLE001 - the worker must outlive any bad window
                self._count_drop("reconstruction_error")
                self.get_logger().error(f"window failed: {type(err).__name__}: {err}", throttle_duration_sec=5.0)
            finally:
                self._busy = False

    def _run_window(self, job: _Job, reconstructor: ReconstructorLike) -> None:
        from g2sr_core.render import render_surfels

        t0 = time.monotonic()
        window = job.window
        cams = [Camera.from_arrays(k.K, k.T_world_cam, k.rgb.shape[1], k.rgb.shape[0]) for k in window]
        try:
            # keyframe identity: 3-view pairs windows share a view pair with the previous window
            keys = [(k.stamp_ns, k.frame_id, k.T_world_cam.tobytes()) for k in window]
            recon = reconstructor.reconstruct([k.rgb for k in window], cams, keys)
        except ValueError as err:
            self._count_drop("reconstruction_error")
            self.get_logger().warning(f"window dropped: {err}", throttle_duration_sec=5.0)
            return
        on_device: Surfels = recon.surfels.only_valid()
        new_on_device: Surfels = recon.new_surfels.only_valid()  # the map must not get a reused pair twice
        uniform = getattr(recon, "uniform_views", ())
        if uniform:
            self.get_logger().warning(
                f"window at {window[0].stamp_ns} ns: keyframe(s) {', '.join(str(window[i].stamp_ns) for i in uniform)} ns "
                f"nearly uniform (pixel std < 1/255), no surfels from them: {UNIFORM_VIEW_CAUSES}", throttle_duration_sec=5.0)
        depth = render_surfels(cams[0], on_device).depth.cpu().numpy().astype(np.float32)  # [H, W] NaN where empty
        surfels = on_device.to("cpu")
        ref, cfg = window[0], self.config
        splats_msg = surfels_to_pointcloud2(surfels, ref.stamp_ns, cfg.world_frame)
        with self._map_lock:
            # ~/reset came while this window was being reconstructed: nothing of it goes out. Checked and published
            # under the map lock, which the reset takes after the epoch: its cleared map always comes after this
            stale = job.epoch != self._epoch
            if stale:
                reconstructor.clear_cache()  # its problems were cached after the reset cleared the cache
            else:
                self.pub_splats.publish(splats_msg)
                if cfg.publish_depth:
                    h, w = depth.shape
                    self.pub_depth.publish(depth_to_image_msg(depth, ref.stamp_ns, ref.frame_id, "32FC1"))
                    self.pub_depth_info.publish(camera_info_msg(ref.K, w, h, ref.stamp_ns, ref.frame_id))
                self._map.add(new_on_device.to("cpu"), cams[-1].center)
                self._map_dirty = True
                if cfg.mesh_enabled:
                    self._tsdf.integrate(depth, ref.rgb, ref.K, ref.T_world_cam)
                    self._mesh_dirty = True
        if stale:
            self._count_drop("reset_discarded")
            return
        done = time.monotonic()
        with self._lock:
            self.counts["windows"] += 1
            self.counts["windows_empty"] += len(surfels) == 0
            self.counts["windows_uniform_view"] += bool(uniform)
            self._last_processing_ms = 1e3 * (done - t0)
            self._latencies_ms.append(1e3 * (done - job.enqueued_s))
            self._last_window_splats = len(surfels)

    def _publish_maps_if_due(self, force: bool = False) -> None:
        now, cfg = time.monotonic(), self.config
        stamp = self.get_clock().now().nanoseconds
        with self._map_lock:
            if self._map_dirty and (force or now - self._last_map_s >= cfg.map_period_s):
                self.pub_map.publish(surfels_to_pointcloud2(self._map.surfels(), stamp, cfg.world_frame))
                self._map_dirty, self._last_map_s = False, now
            # by identity, not count: one subscriber leaving as another joins must still send the newcomer every block
            # (the latched topic keeps only the last update)
            subscribers = frozenset(tuple(i.endpoint_gid) for i in self.get_subscriptions_info_by_topic(self.pub_mesh.topic_name))
            joined, self._mesh_subscribers = bool(subscribers - self._mesh_subscribers), subscribers
            if (self._mesh_dirty or joined) and (force or joined or now - self._last_mesh_s >= cfg.mesh_period_s):
                blocks = self._tsdf.mesh_blocks(cfg.mesh_block_size_m, cfg.max_triangles) if cfg.mesh_enabled else {}
                changed, removed, digests = self._mesh_diff.changes(blocks, full=joined)
                if changed or removed:
                    self.pub_mesh.publish(serialize_mesh_blocks(changed, removed, stamp, cfg.world_frame))
                self._mesh_diff.commit(digests)  # after a failed publish the same changes go out next time
                self._mesh_dirty, self._last_mesh_s = False, now

    # ------------------------------------------------------------------ services
    def _on_save(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        from g2sr_core.ply import write_splat_ply
        from g2sr_core.tsdf import write_mesh_ply

        tag = datetime.now().strftime("%Y%m%d-%H%M%S-%f")
        splat_path = None
        try:
            # absolute: the answer names files the caller can find (the default output_dir is relative to the node's cwd)
            out = Path(self.config.output_dir).expanduser().absolute()  # RuntimeError for "~user/..." of an unknown user
            with self._map_lock:
                surfels = self._map.surfels()
                mesh = self._tsdf.extract_mesh()
            if len(surfels) == 0:  # an empty file would pass for a saved map
                response.success, response.message = False, "nothing saved: the map is empty (no window since the start or ~/reset)"
                return response
            out.mkdir(parents=True, exist_ok=True)
            splat_path = write_splat_ply(out / f"g2sr_splats_{tag}.ply", surfels)
            mesh_path = write_mesh_ply(out / f"g2sr_mesh_{tag}.ply", mesh)  # checked: a full disk cannot cut it short
        except (OSError, RuntimeError) as err:
            saved = f" (the splats were saved: {splat_path})" if splat_path else ""
            response.success, response.message = False, f"save failed: {err}{saved}"
            return response
        response.success = True
        mesh_note = f"{mesh_path} ({len(mesh.triangles)} triangles)" if mesh_path else "no mesh yet (nothing fused): not written"
        response.message = f"{splat_path} ({len(surfels)} splats); {mesh_note}"
        self.get_logger().info(f"saved {response.message}")
        return response

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        with self._lock:  # first: no callback can enqueue a window of pre-reset keyframes after the queue is cleared
            self._epoch += 1  # a window in flight is not added to the cleared map (checked under _map_lock)
            self._discard_waiting_frames("reset_discarded")
            self._keyframes.reset()
            with self._cond:
                self.drops["reset_discarded"] += len(self._queue)
                self._queue.clear()
        with self._map_lock:
            self._map.reset()
            self._tsdf.reset()
            self._reconstructor.clear_cache()  # a reused view pair would otherwise never reach the new map
            self._map_dirty = self._mesh_dirty = True
        response.success, response.message = True, "map, mesh and keyframes cleared"
        try:
            self._publish_maps_if_due(force=True)  # subscribers see the empty map and the mesh DELETEs now
        except Exception as err:  # noqa: BLE001 - a service callback must not take the executor down
            self._count_drop("map_publish_error")
            response.message += f"; publishing the cleared map failed: {type(err).__name__}: {err}"
            self.get_logger().error(f"reset: publishing the cleared map failed: {type(err).__name__}: {err}")
        return response

    def _on_pause(self, request: SetBool.Request, response: SetBool.Response) -> SetBool.Response:
        with self._lock:
            self._paused = bool(request.data)
            if self._paused:
                self._discard_waiting_frames("paused_discarded")
        response.success, response.message = True, "paused" if request.data else "resumed"
        return response

    def _count_drop(self, reason: str) -> None:
        """A drop counted from the worker or a service: under the lock the diagnostics read the counters with."""
        with self._lock:
            self.drops[reason] += 1

    def _discard_waiting_frames(self, reason: str) -> None:
        """Forget frames awaiting their pose or their camera_info, counted (lock held)."""
        self.drops[reason] += len(self._pending) + self._sync.waiting[0]
        self._pending.clear()
        self._sync.clear()

    # ------------------------------------------------------------------ housekeeping and diagnostics
    def _housekeeping(self) -> None:
        now = time.monotonic()
        cfg = self.config
        with self._lock:
            self._sync.expire(now)
            self._process_pending(now)
            since = now - (self._last_synced_s if self._last_synced_s is not None else self._start_s)
            stalled = since >= cfg.sync_warn_after_s and not self._paused
            if stalled and now - self._last_warn_s >= cfg.sync_warn_after_s:
                self._last_warn_s = now
                self.get_logger().warning(
                    f"no synchronized frame for {since:.1f} s: received {self.counts['image']} on "
                    f"'{self._sub_image.topic_name}', {self.counts['camera_info']} on '{self._sub_info.topic_name}', "
                    f"{self.counts['pose']} on '{self._sub_pose.topic_name}'; drops {dict(self._all_drops())}"
                )
        if now - self._last_diag_s >= cfg.diagnostics_period_s:
            self._last_diag_s = now
            self.pub_diag.publish(self._diagnostics(now, stalled))

    def _all_drops(self) -> Counter[str]:
        return self.drops + self._sync.drops

    def _diagnostics(self, now: float, stalled: bool) -> DiagnosticArray:
        with self._lock:
            t_prev, img_prev, win_prev = self._rate_snapshot
            dt = max(now - t_prev, 1e-9)
            self._rate_snapshot = (now, self.counts["image"], self.counts["windows"])
            lat = np.array(self._latencies_ms) if self._latencies_ms else np.array([np.nan])
            drops = self._all_drops()
            values = {
                "images_received": self.counts["image"], "camera_infos_received": self.counts["camera_info"],
                "poses_received": self.counts["pose"], "frames_synced": self.counts["synced"],
                "frames_no_motion": self.counts["no_motion"], "keyframes": self.counts["keyframes"],
                "windows_reconstructed": self.counts["windows"], "windows_empty": self.counts["windows_empty"],
                "windows_uniform_view": self.counts["windows_uniform_view"],
                "image_rate_hz": f"{(self.counts['image'] - img_prev) / dt:.2f}",
                "window_rate_hz": f"{(self.counts['windows'] - win_prev) / dt:.2f}",
                "queue_depth": len(self._queue), "queue_size": self.config.queue_size, "worker_busy": self._busy,
                "latency_ms_last": f"{lat[-1]:.1f}", "latency_ms_p50": f"{np.percentile(lat, 50):.1f}",
                "latency_ms_p95": f"{np.percentile(lat, 95):.1f}", "processing_ms_last": f"{self._last_processing_ms:.1f}",
                "window_splats": self._last_window_splats, "map_splats": len(self._map),
                "map_splats_dropped": self._map.dropped_total, "paused": self._paused, "warming_up": self._compiling,
                "uncompiled_kernels": ",".join(sorted(Kernels.failed())),  # their compile failed: they run eagerly
                "drops_total": sum(drops.values()),
                **{f"drop_{reason}": n for reason, n in sorted(drops.items())},
            }
        level = DiagnosticStatus.WARN if stalled else DiagnosticStatus.OK
        message = "no synchronized frames" if stalled else (
            "paused" if values["paused"] else "mapping" if not values["warming_up"]
            else "mapping; kernels compiling (windows run uncompiled meanwhile)" if self.config.map_while_compiling
            else "warming up (compiling kernels)")
        status = DiagnosticStatus(level=level, name="g2sr: mapping", message=message, hardware_id=self.get_name(),
                                  values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        return msg

    def _stop_worker(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._worker.is_alive():
            # a compile cannot be interrupted and main leaves by os._exit under one: do not wait for it, nor
            # for a window slowed by it (up to ~25 s), only for a window of compiled kernels to finish
            self._worker.join(timeout=1.0 if self._compiling else 30.0)

    def destroy_node(self) -> None:
        self._stop_worker()
        with self._map_lock:
            # free Open3D's voxel blocks now: blocks still allocated at interpreter exit make it exit with status 1
            self._tsdf = None
        super().destroy_node()


def run_node(args: list[str] | None = None) -> tuple[int, MultiThreadedExecutor | None]:
    """Run the node until it is stopped -> (0 on a clean stop (SIGINT), 2 on a bad configuration; the
    executor, which the caller keeps until its process leaves: see ``cli``; None when ROS never started)."""
    problem = domain_id_problem()
    if problem is not None:  # Fast DDS would exit the process from inside node creation, unexplained
        print(f"g2sr: invalid configuration: {problem}", file=sys.stderr)
        return 2, None
    use_persistent_compile_cache()
    try:
        rclpy.init(args=args)
    except _rclpy.RCLError as err:  # rcl parses --ros-args: a params file it cannot read or parse, a bad -p value
        hint = (" (rcl wants every item of a list of one type: write numbers as floats, e.g. [0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0])"
                if "same type" in str(err) else "")
        print(f"g2sr: invalid ROS arguments: {' '.join(str(err).split())}{hint}", file=sys.stderr)
        return 2, None
    node: G2srNode | None = None
    executor = MultiThreadedExecutor(num_threads=2)  # services answer while the subscriptions are busy
    try:
        try:
            node = G2srNode()
        except (ValueError, OSError) as err:  # bad parameters, missing or unreadable detector weights
            print(f"g2sr: invalid configuration: {err}", file=sys.stderr)
            return 2, executor
        node.get_logger().info(f"g2sr ready: {node.describe()}")  # after construction: SIGINT from here is clean
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass  # SIGINT may land anywhere, even during start-up
    except _rclpy.RCLError:
        # SIGINT's shutdown of the context can land between the executor's check of the context and
        # its building a wait set on it, which then fails with "context is not valid": a clean stop
        if rclpy.ok():
            raise
    finally:
        # spin() has returned: let the callbacks it handed to the pool finish before shutdown() destroys the
        # guard condition they trigger and destroy_node() the publishers they use (rclpy's shutdown waits for none)
        pool = getattr(executor, "_executor", None)  # its ThreadPoolExecutor: rclpy has no public drain
        if pool is not None:
            pool.shutdown(wait=True)
        if node is None:
            executor.shutdown()
        else:
            # No Executor.shutdown() after a spin: it destroys the executor's SIGINT guard condition, which
            # rclpy's signal thread may still be triggering right after a SIGINT (a segfault in ~3 % of
            # stops, in shutdown() or moments later). ``cli`` leaves by os._exit with the executor alive.
            node.destroy_node()
        rclpy.try_shutdown()
    return 0, executor


def main(args: list[str] | None = None) -> int:
    """``run_node`` in-process (tests, embedding): its status; the executor is released on return."""
    return run_node(args)[0]


def cli() -> None:
    """``g2sr-node`` / ``python -m g2sr_ros.node``: exit status 0 on a clean stop (SIGINT), 2 on a bad
    configuration. ROS is shut down and nothing unsaved remains when ``run_node`` returns, so the process
    leaves without the interpreter's teardown: that would destroy the executor's SIGINT guard condition
    after all, and it aborts (SIGABRT) under a compile still running (a SIGINT in the first seconds)."""
    status, executor = run_node()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)  # ``executor`` is still referenced here


if __name__ == "__main__":
    cli()
