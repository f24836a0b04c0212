"""The g2sr node in-process over real DDS: a synthetic posed stream in, splats / depth / mesh out."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
import torch
import pytest

os.environ["ROS_DOMAIN_ID"] = str(101 + os.getpid() % 100)  # no cross-talk with other test runs
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

import rclpy  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from geometry_msgs.msg import PoseStamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rcl_interfaces.msg import Log  # noqa: E402
from rcl_interfaces.srv import SetParameters  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import MultiThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2  # noqa: E402
from std_srvs.srv import SetBool, Trigger  # noqa: E402
from visualization_msgs.msg import Marker, MarkerArray  # noqa: E402

from g2sr_core.ply import read_splat_ply  # noqa: E402
from g2sr_ros.node import G2srNode, build_reconstructor  # noqa: E402
from msg_adapters.camera_info import camera_info_msg  # noqa: E402
from msg_adapters.image import color_to_compressed_msg, color_to_image_msg  # noqa: E402
from msg_adapters.markers import block_marker_id  # noqa: E402
from msg_adapters.pointcloud import SPLAT_FIELDS, pointcloud2_to_array  # noqa: E402
from msg_adapters.pose import matrix_to_odometry, matrix_to_pose_stamped  # noqa: E402
from msg_adapters.time import stamp_to_ns  # noqa: E402

W, H, FPS = 256, 192, 10.0
FAST = {  # small, cheap reconstruction: the grid detector with coarse blocks
    "detector": "grid", "block_size": 8, "splats_per_block": 1, "input_qos": "reliable",
    "keyframe_min_translation_m": 0.06, "keyframe_min_rotation_deg": 30.0, "mesh_period_s": 0.2, "map_period_s": 0.2,
    "queue_size": 10,  # every window runs, however slow this machine is
}


@dataclass
class Frame:
    rgb: np.ndarray  # [H, W, 3] uint8
    depth: np.ndarray  # [H, W] metres
    K: np.ndarray
    T_world_cam: np.ndarray
    stamp_ns: int


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    from g2sr_core.synthetic import make_sequence

    return [Frame(np.asarray(f.rgb), np.asarray(f.depth), np.asarray(f.K, dtype=np.float64),
                  np.asarray(f.T_world_cam, dtype=np.float64), int(f.stamp_ns))
            for f in make_sequence(num_frames=8, width=W, height=H, fps=FPS, seed=3)]


@pytest.fixture(scope="module")
def ctx():
    context = Context()
    rclpy.init(context=context)
    yield context
    rclpy.shutdown(context=context)


@pytest.fixture(autouse=True)
def no_callback_failed_unseen(capsys):
    """A callback that fails inside rclpy's executor leaves its error in a Task that nobody reads; rclpy
    prints it when the Task is collected ("The following exception was never retrieved: ..."). Collect
    after each test, so that such a failure fails the test that caused it (Rig.close's shutdown order
    once left 2-4 per run of this module)."""
    yield
    import gc

    gc.collect()
    err = capsys.readouterr().err
    assert "exception was never retrieved" not in err, err


def wait_until(cond, timeout: float) -> bool:
    """Poll cond every 50 ms until it holds or timeout seconds pass -> whether it holds."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.05)
    return cond()


class Rig:
    """The node under test plus a peer node that feeds it and records what it publishes."""

    def __init__(self, ctx: Context, params: dict, factory=build_reconstructor):
        overrides = [Parameter(k, value=v) for k, v in {**FAST, **params}.items()]
        self.node = G2srNode(context=ctx, parameter_overrides=overrides, reconstructor_factory=factory)
        self.compressed = self.node.config.image_transport == "compressed"
        self.odometry = self.node.config.pose_type == "odometry"
        self.T_cam_pose = np.linalg.inv(self.node.config.T_pose_camera_matrix())
        self.peer = Node("g2sr_test_peer", context=ctx)
        q = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.pub_image = self.peer.create_publisher(CompressedImage if self.compressed else Image, "image", q)
        self.pub_info = self.peer.create_publisher(CameraInfo, "camera_info", q)
        self.pub_pose = self.peer.create_publisher(Odometry if self.odometry else PoseStamped, "pose", q)
        self.got: dict[str, list] = {k: [] for k in ("splats", "depth", "depth_info", "mesh", "map", "diag")}
        self._lock = threading.Lock()
        for key, typ, topic, qos in (("splats", PointCloud2, "/g2sr/splats", q), ("depth", Image, "/g2sr/depth", q),
                                     ("depth_info", CameraInfo, "/g2sr/depth/camera_info", q),
                                     ("mesh", MarkerArray, "/g2sr/mesh", latched), ("map", PointCloud2, "/g2sr/map_splats", latched),
                                     ("diag", DiagnosticArray, "/diagnostics", q)):
            self.peer.create_subscription(typ, topic, lambda m, k=key: self._record(k, m), qos)
        self.executor = MultiThreadedExecutor(num_threads=3, context=ctx)
        self.executor.add_node(self.node)
        self.executor.add_node(self.peer)
        self._spinning = threading.Event()
        self._spinning.set()
        self._spin = threading.Thread(target=self._spin_loop, daemon=True)
        self._spin.start()
        self.wait(lambda: all(p.get_subscription_count() > 0 for p in (self.pub_image, self.pub_info, self.pub_pose)), 10)

    def _spin_loop(self):
        while self._spinning.is_set():  # not executor.spin(): only executor.shutdown() ends that (see close)
            self.executor.spin_once(timeout_sec=0.1)

    def pause_spinning(self):
        """Stop taking messages (a starved executor): the node's reader histories fill up meanwhile."""
        self._spinning.clear()
        self._spin.join(timeout=5.0)

    def resume_spinning(self):
        self._spinning.set()
        self._spin = threading.Thread(target=self._spin_loop, daemon=True)
        self._spin.start()

    def _record(self, key, msg):
        with self._lock:
            self.got[key].append(msg)

    def state(self) -> str:
        """What the node has received, paired and dropped: the message of a failed wait."""
        n = self.node
        return (f"counts {dict(n.counts)}, drops {dict(n.drops)}, sync drops {dict(n._sync.drops)}, "
                f"sync waiting (images, infos) {n._sync.waiting}, awaiting a pose {len(n._pending)}")

    def wait(self, cond, timeout: float) -> bool:
        return wait_until(cond, timeout)

    def send(self, f: Frame, image: Image | None = None, info: CameraInfo | None = None, pose: PoseStamped | None = None,
             frame_id: str = "cam_optical"):
        T_world_pose = f.T_world_cam @ self.T_cam_pose  # what a robot's odometry reports: its body, not the camera
        if pose is None:
            pose = (matrix_to_odometry(T_world_pose, f.stamp_ns, "map", "base_link") if self.odometry
                    else matrix_to_pose_stamped(T_world_pose, f.stamp_ns, "map"))
        self.pub_pose.publish(pose)
        self.pub_info.publish(info or camera_info_msg(f.K, W, H, f.stamp_ns, frame_id))
        if image is None:
            image = (color_to_compressed_msg(f.rgb, f.stamp_ns, frame_id, quality=95) if self.compressed
                     else color_to_image_msg(f.rgb, f.stamp_ns, frame_id))
        self.pub_image.publish(image)

    def call(self, srv_type, name: str, request, timeout: float = 30.0):
        client = self.peer.create_client(srv_type, name)
        assert client.wait_for_service(timeout_sec=10.0), name
        future = client.call_async(request)
        assert self.wait(future.done, timeout), f"{name} did not answer"
        return future.result()

    def diag(self, cond=lambda d: True) -> dict[str, str]:
        """The latest /diagnostics values once they satisfy ``cond`` (they are published once a second)."""
        last = lambda: {kv.key: kv.value for kv in self.got["diag"][-1].status[0].values} if self.got["diag"] else None  # noqa: E731
        assert self.wait(lambda: last() is not None and cond(last()), 5.0), last()
        return last()

    def close(self):
        # rclpy's (Jazzy) Executor.shutdown() neither waits for the callbacks already handed to the thread pool
        # (its wait sits behind "if not self._is_shutdown", just set) nor keeps the guard condition each of them
        # triggers once it has taken its message (executors.py, handler, outside the try that catches
        # InvalidHandle): such a callback fails in its Task, "The following exception was never retrieved:
        # cannot use Destroyable because destruction was requested" at garbage collection. So: stop spinning,
        # let the pool finish what it was given (nodes still alive), then shut down and destroy
        self._spinning.clear()
        self._spin.join(timeout=5.0)
        self.executor._executor.shutdown(wait=True)  # its ThreadPoolExecutor: rclpy has no public drain
        self.executor.shutdown()
        self.node.destroy_node()
        self.peer.destroy_node()


@pytest.fixture
def rig_factory(ctx):
    rigs = []

    def make(params: dict | None = None, factory=build_reconstructor) -> Rig:
        rigs.append(Rig(ctx, params or {}, factory))
        return rigs[-1]

    yield make
    for r in rigs:
        r.close()


def keyframe_subset(frames: list[Frame], step: float) -> list[Frame]:
    """Frames the node will take as keyframes (moved >= step since the previous one)."""
    out = [frames[0]]
    for f in frames[1:]:
        if np.linalg.norm(f.T_world_cam[:3, 3] - out[-1].T_world_cam[:3, 3]) >= step:
            out.append(f)
    return out


def assert_on_surface(pts: np.ndarray, ref: Frame) -> None:
    """Splat centres (world) seen from the reference camera sit at its ground-truth depth."""
    assert len(pts) > 20
    X = np.stack([pts["x"], pts["y"], pts["z"]], -1).astype(np.float64)
    Xc = (X - ref.T_world_cam[:3, 3]) @ ref.T_world_cam[:3, :3]  # world -> camera
    uv = Xc[:, :2] / Xc[:, 2:] * ref.K[[0, 1], [0, 1]] + ref.K[:2, 2]
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1) & (Xc[:, 2] > 0)
    assert inside.mean() > 0.95
    gt = ref.depth[np.round(uv[inside, 1]).astype(int), np.round(uv[inside, 0]).astype(int)]
    assert np.isfinite(gt).mean() > 0.95
    err = np.abs(Xc[inside, 2] - gt) / gt
    err = err[np.isfinite(err)]
    assert np.median(err) < 0.03 and np.mean(err < 0.1) > 0.9, (np.median(err), np.mean(err < 0.1))


def test_stream_in_splats_depth_mesh_out(rig_factory, frames, tmp_path):
    # the checks below run on after the stream ends: no "no synchronized frames" warning meanwhile (its
    # default 5 s elapsed there on a slow run; test_stalled_sync_warns_naming_topics_and_counts tests it);
    # nor a partner or pose given up on after the default 1 s while a window holds the interpreter (a CI
    # run under load dropped 2 frames so; the timeouts have tests of their own)
    rig = rig_factory({"output_dir": str(tmp_path), "sync_warn_after_s": 120.0, "sync_timeout_s": 10.0, "pose_wait_s": 10.0})
    for f in frames:
        rig.send(f)
        time.sleep(0.02)
    kfs = keyframe_subset(frames, FAST["keyframe_min_translation_m"])
    n_windows = len(kfs) - 1
    assert n_windows >= 2, "the synthetic camera must move enough for two windows"
    assert rig.wait(lambda: len(rig.got["splats"]) >= 1 and len(rig.got["depth"]) >= 1, 60.0)

    # splats: world frame, reference keyframe stamp, 3DGS field order plus rgb, positions on the surface
    cloud = rig.got["splats"][0]
    ref = next(f for f in kfs if f.stamp_ns == stamp_to_ns(cloud.header.stamp))
    assert ref is kfs[0]
    assert cloud.header.frame_id == "map"
    assert [f.name for f in cloud.fields] == SPLAT_FIELDS
    pts = pointcloud2_to_array(cloud)
    assert_on_surface(pts, ref)

    # depth: 32FC1 at the reference keyframe's optical frame and stamp, metres, NaN where empty
    depth_msg = rig.got["depth"][0]
    assert depth_msg.encoding == "32FC1" and depth_msg.header.frame_id == "cam_optical"
    assert stamp_to_ns(depth_msg.header.stamp) == ref.stamp_ns and (depth_msg.width, depth_msg.height) == (W, H)
    depth = np.frombuffer(bytes(depth_msg.data), dtype="<f4").reshape(H, W)
    ok = np.isfinite(depth) & np.isfinite(ref.depth)
    assert 0.2 < ok.mean() and np.median(np.abs(depth[ok] - ref.depth[ok]) / ref.depth[ok]) < 0.05
    assert rig.wait(lambda: len(rig.got["depth_info"]) >= 1, 5.0)
    info = rig.got["depth_info"][0]
    assert info.header.frame_id == "cam_optical" and stamp_to_ns(info.header.stamp) == ref.stamp_ns
    np.testing.assert_allclose(np.asarray(info.k).reshape(3, 3), ref.K)

    # every window arrives; the mesh and the map follow
    assert rig.wait(lambda: len(rig.got["splats"]) >= n_windows, 90.0)
    assert [stamp_to_ns(c.header.stamp) for c in rig.got["splats"]] == [f.stamp_ns for f in kfs[:-1]]
    assert rig.wait(lambda: bool(rig.got["mesh"]) and bool(rig.got["map"]), 20.0)
    markers = rig.got["mesh"][-1].markers
    assert markers and all(m.type == Marker.TRIANGLE_LIST and m.header.frame_id == "map" for m in markers)
    assert all(len(m.points) % 3 == 0 and len(m.points) == len(m.colors) for m in markers)
    corners = np.array([[p.x, p.y, p.z] for m in markers for p in m.points[:300]])
    cc = (corners - ref.T_world_cam[:3, 3]) @ ref.T_world_cam[:3, :3]
    uvm = cc[:, :2] / cc[:, 2:] * ref.K[[0, 1], [0, 1]] + ref.K[:2, 2]
    vis = (uvm[:, 0] >= 0) & (uvm[:, 0] <= W - 1) & (uvm[:, 1] >= 0) & (uvm[:, 1] <= H - 1)
    gtm = ref.depth[np.round(uvm[vis, 1]).astype(int), np.round(uvm[vis, 0]).astype(int)]
    assert vis.sum() > 10 and np.nanmedian(np.abs(cc[vis, 2] - gtm)) < 0.1
    assert rig.wait(lambda: len(pointcloud2_to_array(rig.got["map"][-1])) >= len(pts), 10.0)
    # updates carry only changed blocks, yet a late subscriber to the latched mesh gets every block
    late: list = []
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    rig.peer.create_subscription(MarkerArray, "/g2sr/mesh", late.append, latched)
    assert rig.wait(lambda: {m.id for a in late for m in a.markers if m.action == Marker.ADD}
                    >= {block_marker_id(k) for k in rig.node._mesh_diff.sent} != set(), 10.0)

    d = rig.diag(lambda d: int(d["windows_reconstructed"]) == n_windows)
    assert int(d["windows_reconstructed"]) == n_windows and int(d["keyframes"]) == len(kfs)
    assert float(d["latency_ms_p50"]) > 0 and d["drops_total"] == "0", d
    assert d["windows_empty"] == "0" and d["windows_uniform_view"] == "0"
    assert d["warming_up"] == "False" and rig.got["diag"][-1].status[0].message == "mapping"

    # services: save writes both PLYs and names them; pause stops intake; reset empties the map
    res = rig.call(Trigger, "/g2sr/save", Trigger.Request())
    assert res.success, res.message
    splat_ply = next(p for p in tmp_path.glob("g2sr_splats_*.ply"))
    mesh_ply = next(p for p in tmp_path.glob("g2sr_mesh_*.ply"))
    assert str(splat_ply) in res.message and str(mesh_ply) in res.message
    assert len(read_splat_ply(splat_ply)) == len(rig.node._map) > 0 and mesh_ply.stat().st_size > 1000

    assert rig.call(SetBool, "/g2sr/pause", SetBool.Request(data=True)).success
    before = rig.node.counts["synced"]
    rig.send(frames[-1])
    assert rig.wait(lambda: rig.node.counts["paused_frames"] >= 1, 5.0) and rig.node.counts["synced"] == before
    assert rig.call(SetBool, "/g2sr/pause", SetBool.Request(data=False)).message == "resumed"

    n_mesh = len(rig.got["mesh"])
    assert rig.call(Trigger, "/g2sr/reset", Trigger.Request()).success
    assert len(rig.node._map) == 0
    assert rig.wait(lambda: len(rig.got["mesh"]) > n_mesh, 5.0)
    assert all(m.action == Marker.DELETE for m in rig.got["mesh"][-1].markers)
    assert rig.wait(lambda: len(pointcloud2_to_array(rig.got["map"][-1])) == 0, 5.0)


def test_compressed_images_odometry_of_the_body_and_a_restarted_stream(rig_factory, frames):
    T_pose_camera = [0.1, 0.0, 0.2, -0.5, 0.5, -0.5, 0.5]  # optical frame in a body frame (x forward, z up)
    # sync_timeout_s: one clean-clone CI run missed the keyframe at 1.3 s of the first stream without a
    # node-level drop; the likeliest cause, its image and camera_info handled more than the default 1 s
    # apart on a loaded box, then drops it unpaired (the sync's drops are in the failure message now)
    rig = rig_factory({"image_transport": "compressed", "pose_type": "odometry", "T_pose_camera": T_pose_camera,
                       "pose_history_s": 0.5, "mesh_enabled": False, "sync_timeout_s": 5.0})
    kfs = keyframe_subset(frames, FAST["keyframe_min_translation_m"])
    for f in frames:
        rig.send(f)
        time.sleep(0.02)
    assert rig.wait(lambda: len(rig.got["splats"]) >= len(kfs) - 1, 60.0)
    assert_on_surface(pointcloud2_to_array(rig.got["splats"][0]), kfs[0])
    # the stream starts over (a bag loops): stamps jump back further than pose_history_s
    for f in frames:
        rig.send(f)
        time.sleep(0.02)
    assert rig.wait(lambda: len(rig.got["splats"]) >= 2 * (len(kfs) - 1), 60.0)
    assert rig.node.counts["time_jumps"] >= 1
    stamps = [stamp_to_ns(c.header.stamp) for c in rig.got["splats"]]
    assert stamps == 2 * [f.stamp_ns for f in kfs[:-1]], (stamps, rig.node.counts, rig.node.drops, rig.node._sync.drops)


def test_three_view_windows(rig_factory, frames):
    rig = rig_factory({"window_size": 3, "mesh_enabled": False, "keyframe_min_translation_m": 0.03})
    kfs = keyframe_subset(frames, 0.03)
    assert len(kfs) >= 4
    for f in frames:
        rig.send(f)
        time.sleep(0.02)
    assert rig.wait(lambda: len(rig.got["splats"]) >= len(kfs) - 2, 60.0)
    assert [stamp_to_ns(c.header.stamp) for c in rig.got["splats"]] == [f.stamp_ns for f in kfs[:-2]]
    assert_on_surface(pointcloud2_to_array(rig.got["splats"][0]), kfs[0])
    # consecutive pairs-mode windows share a view pair: it is solved once and reaches the map once
    xyz = lambda a: np.stack([a["x"], a["y"], a["z"]], 1)  # noqa: E731
    windows = np.concatenate([xyz(pointcloud2_to_array(c)) for c in rig.got["splats"]])
    assert len(np.unique(windows, axis=0)) < len(windows)  # the shared pair is in both windows' ~/splats
    in_map = rig.node._map.surfels().means.numpy()
    assert len(np.unique(in_map, axis=0)) == len(in_map) == len(np.unique(windows, axis=0))


def test_parameters_validated_at_runtime(rig_factory, frames):
    rig = rig_factory()
    client = rig.peer.create_client(SetParameters, "/g2sr/set_parameters")
    assert client.wait_for_service(timeout_sec=10.0)

    def set_params(**kv):
        req = SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in kv.items()])
        fut = client.call_async(req)
        assert rig.wait(fut.done, 20.0)
        return fut.result().results[0]

    bad = set_params(window_size=7)
    assert not bad.successful and "window_size must be 2 or 3" in bad.reason
    bad = set_params(sync_slop_s="wide")
    assert not bad.successful and "double" in bad.reason
    bad = set_params(image_transport="compressed")
    assert not bad.successful and "read-only" in bad.reason
    assert rig.node.get_parameter("window_size").value == 2
    ok = set_params(keyframe_min_translation_m=0.2)
    assert ok.successful and rig.node.config.keyframe_min_translation_m == 0.2


def test_bad_start_up_parameter_is_a_clear_error(ctx):
    with pytest.raises(ValueError, match="window_size must be 2 or 3"):
        G2srNode(context=ctx, parameter_overrides=[Parameter("window_size", value=9)], reconstructor_factory=lambda c: None)


def test_module_entry_point_takes_ros_args_and_stops_on_sigint(tmp_path):
    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    cmd = [sys.executable, "-m", "g2sr_ros.node", "--ros-args", "--params-file", os.path.join(repo, "config", "g2sr.yaml"),
           "-p", "max_map_splat:=5", "-p", "use_sim_time:=false",
           "-p", "detector:=grid", "-p", "window_size:=3", "-r", "image:=/cam/image_raw"]
    proc = subprocess.Popen(cmd, cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    for line in proc.stdout:  # wait for the ready line, then interrupt
        lines.append(line)
        if "g2sr ready" in line:
            break
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=30)
    text = "".join(lines) + out
    assert proc.returncode == 0, text
    assert "image '/cam/image_raw'" in text and "window 3" in text and "detector grid" in text
    # a misspelt name (max_map_splats) is named; rclpy's own use_sim_time is no stranger
    warned = [line for line in text.splitlines() if "ignoring parameters this node does not have" in line]
    assert len(warned) == 1 and warned[0].endswith("(misspelt?): max_map_splat"), text
    bad = subprocess.run(cmd[:-6] + ["-p", "window_size:=4"], cwd=repo, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "window_size must be 2 or 3" in bad.stderr


def test_ros_arguments_rcl_cannot_parse_are_a_configuration_error(tmp_path, capsys):
    """rcl refuses a list mixing integers and floats (the yaml's own T_pose_camera example did), a params
    file it cannot read or a malformed -p: that was a traceback from rclpy.init and exit status 1."""
    import g2sr_ros.node as N

    mixed = tmp_path / "mixed.yaml"
    mixed.write_text("g2sr:\n  ros__parameters:\n    T_pose_camera: [0, 0, 0.1, 0, 0, 0, 1]\n")
    for args in (["--params-file", str(mixed)], ["--params-file", str(tmp_path / "none.yaml")], ["-p", "window_size:=[2"]):
        assert N.main(["--ros-args", *args]) == 2, args
        err = capsys.readouterr().err
        assert "g2sr: invalid ROS arguments: failed to initialize rcl" in err, err
        assert ("write numbers as floats" in err) == (args[1] == str(mixed)), err  # the hint where it applies
    assert not rclpy.ok()


def test_main_treats_the_sigint_shutdown_race_as_a_clean_stop(monkeypatch):
    """SIGINT shuts the context down; if that lands while the executor builds its wait set, rclpy
    raises RCLError ("context is not valid"): a clean stop. The same error on a live context is not."""
    import g2sr_ros.node as N
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

    def spin_into_shutdown(self):
        rclpy.shutdown()  # what the SIGINT handler does
        raise _rclpy.RCLError("failed to initialize wait set: the given context is not valid")

    monkeypatch.setattr(N.MultiThreadedExecutor, "spin", spin_into_shutdown)
    assert N.main(["--ros-args", "-p", "detector:=grid"]) == 0

    def spin_fails(self):
        raise _rclpy.RCLError("a real failure")

    monkeypatch.setattr(N.MultiThreadedExecutor, "spin", spin_fails)
    with pytest.raises(_rclpy.RCLError, match="a real failure"):
        N.main(["--ros-args", "-p", "detector:=grid"])
    assert not rclpy.ok()  # shut down on the way out all the same


def test_bad_input_is_counted_and_the_node_survives(rig_factory, frames):
    # sync_timeout_s 5.0: at 0.3 (session 13) and 1.0 (session 14) an image and its camera_info published back to
    # back timed out unpaired, now and then, in full runs of the suite on a loaded box (image_unpaired 1,
    # camera_info_unpaired 1): one of them reached the node seconds late. Suspected: a reliable sample lost
    # in the transport waits for the writer's next heartbeat (3 s in Fast DDS) to be sent again
    rig = rig_factory({"sync_timeout_s": 5.0, "pose_wait_s": 0.3})
    f0, f1 = frames[0], frames[-1]
    # wrong encoding
    bad_enc = color_to_image_msg(f0.rgb, f0.stamp_ns, "cam_optical")
    bad_enc.encoding = "yuv422_yuy2"
    rig.send(f0, image=bad_enc)
    assert rig.wait(lambda: rig.node.drops["image_decode"] == 1, 10.0), rig.state()
    # image of the wrong size for its camera_info
    rig.send(f0, info=camera_info_msg(f0.K, W * 2, H, f0.stamp_ns, "cam_optical"))
    assert rig.wait(lambda: rig.node.drops["size_mismatch"] == 1, 10.0), rig.state()
    # missing camera_info: the image times out unpaired
    rig.pub_pose.publish(matrix_to_pose_stamped(f0.T_world_cam, f0.stamp_ns + 1000, "map"))
    rig.pub_image.publish(color_to_image_msg(f0.rgb, f0.stamp_ns + 1000, "cam_optical"))
    assert rig.wait(lambda: rig.node._sync.drops["image_unpaired"] >= 1, 15.0), rig.state()
    # NaN and non-unit quaternions
    nan_pose = matrix_to_pose_stamped(f0.T_world_cam, f0.stamp_ns, "map")
    nan_pose.pose.orientation.x = float("nan")
    rig.pub_pose.publish(nan_pose)
    long_pose = matrix_to_pose_stamped(f0.T_world_cam, f0.stamp_ns, "map")
    long_pose.pose.orientation.w = 3.0
    rig.pub_pose.publish(long_pose)
    assert rig.wait(lambda: rig.node.drops["pose_invalid"] == 2, 5.0)
    # no motion at all: a keyframe, then the same pose again and again, never a window
    for k in range(5):
        g = Frame(f0.rgb, f0.depth, f0.K, f0.T_world_cam, f0.stamp_ns + (k + 1) * 100_000_000)
        rig.send(g)
    assert rig.wait(lambda: rig.node.counts["no_motion"] >= 4, 5.0)
    assert rig.node.counts["windows"] == 0 and not rig.node._queue
    # stamps going backwards (a little: out of order, not a restart)
    g = Frame(f1.rgb, f1.depth, f1.K, f1.T_world_cam, f0.stamp_ns + 50_000_000)
    rig.pub_pose.publish(matrix_to_pose_stamped(f1.T_world_cam, g.stamp_ns - 1, "map"))
    rig.send(g)
    assert rig.wait(lambda: rig.node.drops["stamp_backwards"] >= 1, 5.0)
    d = rig.diag(lambda d: d.get("drop_stamp_backwards") == "1")
    assert int(d["drops_total"]) >= 6 and d["drop_pose_invalid"] == "2"
    assert rig.node._worker.is_alive()


def test_a_black_keyframe_is_named_and_counted(rig_factory, frames):
    """A uniform view gives no surfel (g2sr_core): the node says which keyframe and what it may be."""
    rig = rig_factory({})
    logs: list[str] = []
    rig.peer.create_subscription(Log, "/rosout", lambda m: logs.append(m.msg),
                                 QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    kfs = keyframe_subset(frames, FAST["keyframe_min_translation_m"])
    black = kfs[1]
    for f in frames:
        rig.send(Frame(np.zeros_like(f.rgb), f.depth, f.K, f.T_world_cam, f.stamp_ns) if f is black else f)
        time.sleep(0.02)
    assert rig.wait(lambda: rig.node.counts["windows"] >= len(kfs) - 1, 90.0), rig.state()
    assert rig.wait(lambda: any("nearly uniform" in m and f"{black.stamp_ns}" in m for m in logs), 10.0), logs
    d = rig.diag(lambda d: int(d["windows_reconstructed"]) == len(kfs) - 1)
    assert d["windows_uniform_view"] == "2" and d["windows_empty"] == "2"  # the two windows with that keyframe


def test_stalled_sync_warns_naming_topics_and_counts(rig_factory, frames):
    rig = rig_factory({"sync_warn_after_s": 0.5, "diagnostics_period_s": 0.2})
    logs: list[str] = []
    rig.peer.create_subscription(Log, "/rosout", lambda m: logs.append(m.msg),
                                 QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    f = frames[0]
    for k in range(3):  # images and poses but no camera_info at all
        rig.pub_pose.publish(matrix_to_pose_stamped(f.T_world_cam, f.stamp_ns + k, "map"))
        rig.pub_image.publish(color_to_image_msg(f.rgb, f.stamp_ns + k, "cam_optical"))
    assert rig.wait(lambda: any("no synchronized frame" in m and "received 3 on '/image', 0 on '/camera_info'" in m
                                for m in logs), 10.0), logs
    # the warning and the WARN diagnostics come from the same tick, but /rosout may arrive first
    stalled = lambda: rig.got["diag"] and rig.got["diag"][-1].status[0].message == "no synchronized frames"  # noqa: E731
    assert rig.wait(stalled, 5.0), rig.got["diag"][-1].status[0].message
    d = rig.diag(lambda d: int(d["images_received"]) == 3)
    assert rig.got["diag"][-1].status[0].level == DiagnosticStatus.WARN
    assert d["camera_infos_received"] == "0" and d["frames_synced"] == "0"


def test_messages_a_full_reader_history_overwrote_are_counted(rig_factory, frames):
    """KEEP_LAST: messages that arrive while the executor takes none overwrite each other without any DDS
    event; the gap in their publication sequence numbers is counted and logged."""
    rig = rig_factory({"input_qos_depth": 2, "mesh_enabled": False})
    f = frames[0]
    rig.pub_pose.publish(matrix_to_pose_stamped(f.T_world_cam @ rig.T_cam_pose, f.stamp_ns, "map"))
    assert rig.wait(lambda: rig.node.counts["pose"] == 1, 10.0), rig.state()
    rig.pause_spinning()
    for k in range(1, 21):
        rig.pub_pose.publish(matrix_to_pose_stamped(f.T_world_cam @ rig.T_cam_pose, f.stamp_ns + k * 1_000_000, "map"))
    time.sleep(0.5)  # delivered into the node's depth-2 history, which keeps the last two
    rig.resume_spinning()
    n = rig.node
    # every pose either arrived or is counted lost (18 when all 20 reached the history before it was read)
    assert rig.wait(lambda: n.counts["pose"] + n.drops["pose_lost"] == 21, 10.0), rig.state()
    assert n.drops["pose_lost"] >= 1 and n.drops["image_lost"] == 0, rig.state()
    lost = str(n.drops["pose_lost"])
    assert rig.diag(lambda d: d.get("drop_pose_lost") == lost)


class SlowReconstructor:
    """A worker slower than the stream (the real pipeline's surfels are not the point here)."""

    def __init__(self, config):
        self.calls = 0

    def reconstruct(self, images, cameras, keys=None):
        from g2sr_core.types import Surfels

        self.calls += 1
        time.sleep(0.5)
        return type("R", (), {"surfels": Surfels.empty(), "new_surfels": Surfels.empty(), "timings_ms": {}})()

    def clear_cache(self):
        pass


def test_flood_faster_than_the_worker_is_bounded_and_counted(rig_factory, frames):
    rig = rig_factory({"queue_size": 1, "keyframe_min_translation_m": 0.001, "input_qos": "sensor_data", "mesh_enabled": False},
                      factory=SlowReconstructor)
    base = frames[0]
    n = 30
    for k in range(n):
        T = base.T_world_cam.copy()
        T[0, 3] += 0.01 * k
        rig.send(Frame(base.rgb, base.depth, base.K, T, base.stamp_ns + k * 10_000_000))
        time.sleep(0.005)
    assert rig.wait(lambda: rig.node.counts["keyframes"] >= n // 2, 10.0)
    c, d = rig.node.counts, rig.node.drops
    # every window either ran or was dropped, and counted
    assert rig.wait(lambda: c["windows"] + d["queue_overflow"] == c["keyframes"] - 1
                    and not rig.node._queue, 20.0), (c, d)
    assert rig.node.drops["queue_overflow"] > 0 and rig.node.counts["windows"] >= 1
    assert rig.node._worker.is_alive()


class HeldWarmUp:
    """The real (grid-detector) reconstructor whose kernel warm-up waits until the test releases it."""

    release = threading.Event()
    warm_ups: list[str] = []

    def __init__(self, config):
        self.inner = build_reconstructor(config)
        self.compiles_kernels = self.inner.compiles_kernels

    def warm_up(self, views):
        assert HeldWarmUp.release.wait(60.0)
        HeldWarmUp.warm_ups.append(threading.current_thread().name)
        return self.inner.warm_up(views)

    def reconstruct(self, images, cameras, keys=None):
        return self.inner.reconstruct(images, cameras, keys)

    def clear_cache(self):
        self.inner.clear_cache()


def test_windows_run_uncompiled_while_the_kernels_compile_in_the_background(rig_factory, frames, recording_compile):
    HeldWarmUp.release.clear()
    HeldWarmUp.warm_ups.clear()
    rig = rig_factory({"mesh_enabled": False}, factory=HeldWarmUp)
    kfs = keyframe_subset(frames, FAST["keyframe_min_translation_m"])
    for f in frames[:5]:
        rig.send(f)
        time.sleep(0.02)
    # the compile is held, yet windows are reconstructed (uncompiled: no kernel ran through torch.compile)
    assert rig.wait(lambda: len(rig.got["splats"]) >= 1, 60.0)
    assert_on_surface(pointcloud2_to_array(rig.got["splats"][0]), kfs[0])
    assert recording_compile == [] and HeldWarmUp.warm_ups == []
    d = rig.diag(lambda d: d["warming_up"] == "True" and d["windows_reconstructed"] != "0")
    assert "kernels compiling" in rig.got["diag"][-1].status[0].message and d["drops_total"] == "0"
    HeldWarmUp.release.set()
    assert rig.wait(lambda: not rig.node._compiling, 60.0)
    assert HeldWarmUp.warm_ups == ["g2sr-compile"] and set(recording_compile) == {"g2sr-compile"}
    n_before = len(rig.got["splats"])
    for f in frames[5:]:
        rig.send(f)
        time.sleep(0.02)
    # later windows run the compiled kernels in the worker; every keyframe's window arrived, in order
    assert rig.wait(lambda: len(rig.got["splats"]) >= len(kfs) - 1, 60.0)
    assert len(rig.got["splats"]) > n_before and "g2sr-worker" in recording_compile
    assert [stamp_to_ns(c.header.stamp) for c in rig.got["splats"]] == [f.stamp_ns for f in kfs[:-1]]
    assert rig.diag(lambda d: d["warming_up"] == "False")["drops_total"] == "0"
    # a parameter that rebuilds the reconstructor compiles its kernels again, in the background
    result = rig.node.set_parameters([Parameter("fb_threshold_px", value=2.5)])[0]
    assert result.successful, result.reason
    assert rig.wait(lambda: HeldWarmUp.warm_ups == ["g2sr-compile"] * 2 and not rig.node._compiling, 60.0), HeldWarmUp.warm_ups


def test_a_kernel_that_fails_to_compile_is_named_in_the_diagnostics(rig_factory, frames, failing_compile):
    failing_compile("g2sr_core.render._blend", "no kernel for this operator")
    rig = rig_factory({"mesh_enabled": False})
    d = rig.diag(lambda d: d["warming_up"] == "False" and d["uncompiled_kernels"] != "")
    assert d["uncompiled_kernels"] == "g2sr_core.render._blend"
    for f in frames[:5]:  # it runs eagerly; the node maps on
        rig.send(f)
        time.sleep(0.02)
    assert rig.wait(lambda: len(rig.got["splats"]) >= 1, 60.0)


def test_without_map_while_compiling_windows_wait_for_the_compile(rig_factory, frames, recording_compile):
    HeldWarmUp.release.clear()
    HeldWarmUp.warm_ups.clear()
    rig = rig_factory({"mesh_enabled": False, "map_while_compiling": False}, factory=HeldWarmUp)
    kfs = keyframe_subset(frames, FAST["keyframe_min_translation_m"])
    for f in frames:
        rig.send(f)
        time.sleep(0.02)
    assert rig.wait(lambda: rig.node.counts["keyframes"] == len(kfs), 20.0)
    time.sleep(1.0)
    assert rig.got["splats"] == [] and rig.node.counts["windows"] == 0
    assert rig.diag(lambda d: d["warming_up"] == "True")
    assert rig.got["diag"][-1].status[0].message == "warming up (compiling kernels)"
    HeldWarmUp.release.set()
    assert rig.wait(lambda: len(rig.got["splats"]) >= len(kfs) - 1, 60.0)
    assert HeldWarmUp.warm_ups == ["g2sr-worker"] and "g2sr-worker" in recording_compile


@pytest.mark.parametrize("mode", [[], ["-p", "map_while_compiling:=false"]], ids=["compile-thread", "worker-compiles"])
def test_sigint_while_the_kernels_compile_stops_cleanly(tmp_path, mode):
    """The compile cannot be interrupted and the interpreter's exit under it aborts (SIGABRT): the
    node shuts ROS down and leaves with status 0, promptly, whichever thread compiles (without
    map_while_compiling the worker does, and the exit once waited 30 s for it)."""
    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env = {**os.environ, "G2SR_COMPILE_KERNELS": "1", "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "cache")}  # empty: minutes
    proc = subprocess.Popen([sys.executable, "-m", "g2sr_ros.node", "--ros-args", "-p", "detector:=grid", *mode], cwd=repo, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if "g2sr ready" in line:
            break
    time.sleep(3.0)  # the compile thread is tracing the triangulation kernels by now
    proc.send_signal(signal.SIGINT)
    t0 = time.monotonic()
    out, _ = proc.communicate(timeout=60)
    text = "".join(lines) + out
    assert proc.returncode == 0, text
    assert "kernels compiled" not in text and time.monotonic() - t0 < 10.0, text


def test_a_frame_awaiting_its_pose_when_stamps_jump_back_is_counted(ctx, frames):
    """Callbacks called directly (no spinning): the old timeline's frame that still waits for its pose
    is discarded by the time jump, and counted, so every image is accounted for."""
    node = G2srNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in {**FAST, "mesh_enabled": False}.items()],
                    reconstructor_factory=build_reconstructor)
    try:
        f, t0 = frames[0], 1_700_000_000 * 10**9  # epoch-like stamps: 0 is far behind them
        for i in range(3):
            stamp = t0 + i * 10**8
            node._on_pose(matrix_to_pose_stamped(f.T_world_cam, stamp, "map"))
            node._on_info(camera_info_msg(f.K, W, H, stamp, "cam"))
            node._on_image(color_to_image_msg(f.rgb, stamp, "cam"))
        waiting = t0 + 3 * 10**8  # image + camera_info in, its pose not yet
        node._on_info(camera_info_msg(f.K, W, H, waiting, "cam"))
        node._on_image(color_to_image_msg(f.rgb, waiting, "cam"))
        assert len(node._pending) == 1
        node._on_info(camera_info_msg(f.K, W, H, 0, "cam"))  # an uninitialised header: stamps jump back
        node._on_image(color_to_image_msg(f.rgb, 0, "cam"))
        assert node.counts["time_jumps"] == 1
        assert node.drops["time_jump_discarded"] == 1 and all(e[0].stamp_ns != waiting for e in node._pending)
    finally:
        node.destroy_node()


class _NoReconstructor:
    """For tests that drive the map and mesh directly: no window is reconstructed."""

    compiles_kernels = False

    def clear_cache(self):
        pass


def test_a_mesh_beyond_the_marker_id_range_publishes_and_reset_clears_it(ctx):
    """A map 1.1 km from the origin (more than 1,024 one-metre mesh blocks out): the mesh goes out in a tile
    namespace, and ~/reset (which publishes the DELETEs) answers instead of raising out of the executor."""
    node = G2srNode(context=ctx, reconstructor_factory=lambda c: _NoReconstructor())
    try:
        K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
        T = np.eye(4)
        T[:3, 3] = (1100.0, 0.0, 0.0)
        with node._map_lock:
            for _ in range(2):
                node._tsdf.integrate(np.full((48, 64), 2.0, np.float32), np.full((48, 64, 3), 128, np.uint8), K, T)
            node._mesh_dirty = True
        node._publish_maps_if_due(force=True)
        assert node._mesh_diff.sent and all(k[0] >= 1024 for k in node._mesh_diff.sent)
        response = node._on_reset(Trigger.Request(), Trigger.Response())
        assert response.success and response.message == "map, mesh and keyframes cleared", response.message
        assert node._mesh_diff.sent == {} and node.drops["map_publish_error"] == 0
    finally:
        node.destroy_node()


def test_save_without_a_mesh_saves_the_splats_and_says_so(ctx, tmp_path):
    """mesh_enabled false (or nothing fused yet): the splats are saved and the answer is a success that
    names the missing mesh (Open3D refuses to write an empty mesh, which failed the whole save)."""
    node = G2srNode(context=ctx, reconstructor_factory=build_reconstructor,
                    parameter_overrides=[Parameter(k, value=v) for k, v in {**FAST, "mesh_enabled": False,
                                                                             "output_dir": str(tmp_path)}.items()])
    try:
        response = node._on_save(Trigger.Request(), Trigger.Response())
        assert not response.success and "the map is empty" in response.message  # an empty file is no saved map
        assert not list(tmp_path.glob("g2sr_*"))
        with node._map_lock:
            node._map.add(_plane_surfels(5), torch.zeros(3))
        response = node._on_save(Trigger.Request(), Trigger.Response())
        assert response.success, response.message
        assert "no mesh yet (nothing fused): not written" in response.message
        assert len(list(tmp_path.glob("g2sr_splats_*.ply"))) == 1 and not list(tmp_path.glob("g2sr_mesh_*"))
    finally:
        node.destroy_node()


def test_save_names_absolute_paths_and_what_a_failed_save_kept(direct_node, tmp_path, monkeypatch):
    import g2sr_core.tsdf

    monkeypatch.chdir(tmp_path)
    node = direct_node(output_dir="maps")  # relative, as the default
    assert not node._on_save(Trigger.Request(), Trigger.Response()).success and not (tmp_path / "maps").exists()
    node._map.add(_plane_surfels(5), torch.zeros(3))
    response = node._on_save(Trigger.Request(), Trigger.Response())
    assert response.success and f"{tmp_path / 'maps'}/g2sr_splats_" in response.message, response.message

    def full_disk(*args):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(g2sr_core.tsdf, "write_mesh_ply", full_disk)
    response = node._on_save(Trigger.Request(), Trigger.Response())
    assert not response.success and "No space left" in response.message
    kept = sorted((tmp_path / "maps").glob("g2sr_splats_*.ply"))[-1]
    assert f"the splats were saved: {kept}" in response.message, response.message


def _plane_surfels(n: int) -> "Surfels":
    from g2sr_core.types import Surfels

    means = torch.stack([torch.linspace(-0.5, 0.5, n), torch.zeros(n), torch.full((n,), 2.0)], -1)
    return Surfels(means, torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1), torch.full((n, 2), 0.05), torch.full((n, 3), 0.5),
                   torch.full((n,), 0.9), torch.ones(n, dtype=torch.bool))


def _capture(node: G2srNode) -> dict[str, list]:
    """What the node publishes, in order: (topic key, message)."""
    got: dict[str, list] = {"order": []}
    for key, pub in (("splats", node.pub_splats), ("depth", node.pub_depth), ("map", node.pub_map), ("mesh", node.pub_mesh)):
        got[key] = []
        pub.publish = lambda m, k=key: (got[k].append(m), got["order"].append(k))
    return got


def test_turning_the_mesh_off_takes_it_down_and_a_lowered_map_cap_holds_at_once(ctx):
    from rclpy.serialization import deserialize_message

    node = G2srNode(context=ctx, reconstructor_factory=lambda c: _NoReconstructor(),
                    parameter_overrides=[Parameter("map_period_s", value=0.01), Parameter("mesh_period_s", value=0.01)])
    try:
        got = _capture(node)
        K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
        with node._map_lock:
            node._tsdf.integrate(np.full((48, 64), 2.0, np.float32), np.full((48, 64, 3), 128, np.uint8), K, np.eye(4))
            node._map.add(_plane_surfels(40), torch.zeros(3))
            node._mesh_dirty = node._map_dirty = True
        node._publish_maps_if_due(force=True)
        sent = {block_marker_id(k) for k in node._mesh_diff.sent}
        assert sent and len(got["mesh"]) == 1 and len(got["map"]) == 1 and got["map"][-1].width == 40
        assert node._on_set_parameters([Parameter("mesh_enabled", value=False)]).successful
        node._publish_maps_if_due(force=True)
        assert len(got["mesh"]) == 2, "the latched mesh stayed up"
        markers = deserialize_message(got["mesh"][-1], MarkerArray).markers
        assert {m.id for m in markers if m.action == Marker.DELETE} == sent and not node._mesh_diff.sent
        assert node._on_set_parameters([Parameter("max_map_splats", value=10)]).successful
        assert len(node._map) == 10  # before any window
        node._publish_maps_if_due(force=True)
        assert got["map"][-1].width == 10
    finally:
        node.destroy_node()


def test_a_mesh_subscriber_replacing_another_gets_every_block(ctx):
    """One subscriber leaves as another joins between two mesh ticks: the count stays 1, yet the newcomer must
    get every block (the latched topic keeps only the last update, which carries only what changed)."""
    from rclpy.serialization import deserialize_message

    node = G2srNode(context=ctx, reconstructor_factory=lambda c: _NoReconstructor(),
                    parameter_overrides=[Parameter("mesh_period_s", value=0.01)])
    peer = Node("g2sr_mesh_peer", context=ctx)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    try:
        got = _capture(node)
        adds = lambda: {m.id for m in deserialize_message(got["mesh"][-1], MarkerArray).markers if m.action == Marker.ADD}  # noqa: E731
        gids = lambda: {tuple(i.endpoint_gid) for i in node.get_subscriptions_info_by_topic("/g2sr/mesh")}  # noqa: E731
        K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
        with node._map_lock:
            node._tsdf.integrate(np.full((48, 64), 2.0, np.float32), np.full((48, 64, 3), 128, np.uint8), K, np.eye(4))
            node._mesh_dirty = True
        first = peer.create_subscription(MarkerArray, "/g2sr/mesh", lambda m: None, latched)
        wait_until(lambda: len(gids()) == 1, 10.0)
        node._publish_maps_if_due(force=True)
        every_block = adds()
        assert every_block and len(got["mesh"]) == 1
        node._publish_maps_if_due(force=True)
        assert len(got["mesh"]) == 1  # nothing changed, nobody new: nothing sent
        old = gids()
        peer.destroy_subscription(first)
        peer.create_subscription(MarkerArray, "/g2sr/mesh", lambda m: None, latched)
        assert wait_until(lambda: len(gids()) == 1 and gids() != old, 10.0), (gids(), old)
        node._publish_maps_if_due()
        assert len(got["mesh"]) == 2 and adds() == every_block
    finally:
        peer.destroy_node()
        node.destroy_node()


def test_a_window_reset_in_flight_publishes_nothing(direct_node, frames, monkeypatch):
    """~/reset while the worker packs a window's splats: neither they nor its depth may follow the cleared map
    (subscribers would hold a pre-reset window; the map itself was kept clean already)."""
    import g2sr_ros.node as node_module

    node = direct_node()
    node._stop_worker()
    for f in (frames[0], frames[-1]):
        node._on_pose(matrix_to_pose_stamped(f.T_world_cam, f.stamp_ns, "map"))
        node._on_info(camera_info_msg(f.K, W, H, f.stamp_ns, "cam"))
        node._on_image(color_to_image_msg(f.rgb, f.stamp_ns, "cam"))
    job = node._queue.popleft()
    got = _capture(node)
    pack = node_module.surfels_to_pointcloud2

    def reset_meanwhile(*args):  # ~/reset arrives from the executor while the worker packs the splats
        monkeypatch.setattr(node_module, "surfels_to_pointcloud2", pack)  # once (the reset packs its cleared map)
        done = threading.Thread(target=node._on_reset, args=(Trigger.Request(), Trigger.Response()))
        done.start()
        done.join(timeout=30.0)
        assert not done.is_alive()
        return pack(*args)

    monkeypatch.setattr(node_module, "surfels_to_pointcloud2", reset_meanwhile)
    node._run_window(job, node._reconstructor)
    assert "splats" not in got["order"] and "depth" not in got["order"] and len(node._map) == 0, got["order"]


@pytest.fixture
def direct_node(ctx):
    """A node whose callbacks the test calls itself (no spinning), destroyed after the test."""
    made = []

    def make(**params) -> G2srNode:
        made.append(G2srNode(context=ctx, reconstructor_factory=build_reconstructor,
                             parameter_overrides=[Parameter(k, value=v) for k, v in {**FAST, "mesh_enabled": False, **params}.items()]))
        return made[-1]

    yield make
    for node in made:
        node.destroy_node()


def test_a_corrupt_compressed_image_is_a_counted_drop_and_blocks_no_later_frame(direct_node, frames, monkeypatch):
    """A JPEG whose header claims 65535 x 65535 pixels (a few flipped bits) made OpenCV raise, not return None: the
    exception left the callback (ending spin()) and the frame stayed pending, re-raising on every callback. Its
    header's size is now compared with the camera_info's before decoding (OpenCV's refusal: test_image_msg)."""
    import g2sr_ros.node as node_module
    from msg_adapters.image import decode_color

    decoded = []
    monkeypatch.setattr(node_module, "decode_color", lambda msg: decoded.append(msg) or decode_color(msg))
    node = direct_node(image_transport="compressed")
    f = frames[0]
    bad = color_to_compressed_msg(f.rgb, f.stamp_ns, "cam", quality=90)
    data = bytearray(bad.data)
    sof = data.index(b"\xff\xc0")  # baseline frame header: precision, height, width
    data[sof + 5:sof + 9] = (0xFFFF).to_bytes(2, "big") * 2  # 65535 x 65535
    bad.data = bytes(data)
    node._on_pose(matrix_to_pose_stamped(f.T_world_cam, f.stamp_ns, "map"))
    node._on_info(camera_info_msg(f.K, W, H, f.stamp_ns, "cam"))
    node._on_image(bad)
    # the header's size is compared with the camera_info's before decoding (a decode took 12 s and 6 GB at 32767²)
    assert node.drops["size_mismatch"] == 1 and not node._pending
    g = frames[2]
    node._on_pose(matrix_to_pose_stamped(g.T_world_cam, g.stamp_ns, "map"))
    node._on_info(camera_info_msg(g.K, W, H, g.stamp_ns, "cam"))
    node._on_image(color_to_compressed_msg(g.rgb, g.stamp_ns, "cam", quality=90))
    assert node.counts["keyframes"] == 1 and not node._pending
    assert len(decoded) == 1  # the good image only


def test_a_camera_info_of_another_frame_or_no_frame_id_at_all_is_a_counted_drop(direct_node, frames):
    """An image paired with another camera's camera_info (e.g. a RealSense's depth camera) reconstructed wrong
    depth without a word; with no frame_id anywhere the depth went out in frame ''."""
    node = direct_node()
    for k, (image_frame, info_frame) in enumerate((("color_optical", "depth_optical"), ("", ""))):
        f = frames[k]
        node._on_pose(matrix_to_pose_stamped(f.T_world_cam, f.stamp_ns, "map"))
        node._on_info(camera_info_msg(f.K, W, H, f.stamp_ns, info_frame))
        node._on_image(color_to_image_msg(f.rgb, f.stamp_ns, image_frame))
    assert node.drops["camera_info_other_frame"] == 1 and node.drops["no_frame_id"] == 1
    assert node.counts["keyframes"] == 0 and not node._pending
    for k, (image_frame, info_frame) in enumerate((("/cam_optical", "cam_optical"), ("", "cam_optical"))):
        f = (frames[3], frames[-1])[k]  # a leading "/" is the same frame; an image without one takes its camera_info's
        node._on_pose(matrix_to_pose_stamped(f.T_world_cam, f.stamp_ns, "map"))
        node._on_info(camera_info_msg(f.K, W, H, f.stamp_ns, info_frame))
        node._on_image(color_to_image_msg(f.rgb, f.stamp_ns, image_frame))
    assert node.counts["keyframes"] == 2 and [k.frame_id for k in node._keyframes._window] == ["cam_optical"] * 2
    named = direct_node(camera_frame="rig_camera")  # the two publishers name the one camera differently, or not at all
    for f, (image_frame, info_frame) in zip((frames[0], frames[-1]), (("color_optical", "depth_optical"), ("", ""))):
        named._on_pose(matrix_to_pose_stamped(f.T_world_cam, f.stamp_ns, "map"))
        named._on_info(camera_info_msg(f.K, W, H, f.stamp_ns, info_frame))
        named._on_image(color_to_image_msg(f.rgb, f.stamp_ns, image_frame))
    assert named.counts["keyframes"] == 2 and not named.drops.get("camera_info_other_frame") and not named.drops.get("no_frame_id")
    assert [k.frame_id for k in named._keyframes._window] == ["rig_camera"] * 2


def test_parameters_that_would_fail_when_applied_are_refused(direct_node, tmp_path, monkeypatch):
    node = direct_node()
    for change in ({"sync_slop_s": 1e300}, {"pose_history_s": 1e300}, {"output_dir": "~no_such_user_g2sr/maps"},
                   {"detector": "learned", "weights_path": str(tmp_path / ("x" * 300) / "w.pt")}):  # name too long: OSError
        result = node._on_set_parameters([Parameter(k, value=v) for k, v in change.items()])
        assert not result.successful and result.reason, (change, result.reason)
    assert node.config.sync_slop_s == FAST.get("sync_slop_s", 0.02) and node.config.pose_history_s == 10.0

    def no_home(self):  # e.g. HOME unset for a service account
        raise RuntimeError("Could not determine home directory.")

    monkeypatch.setattr(type(tmp_path), "expanduser", no_home)
    response = node._on_save(Trigger.Request(), Trigger.Response())
    assert not response.success and response.message.startswith("save failed")


def test_reset_during_a_window_keeps_that_window_out_of_the_cleared_map(direct_node, frames):
    node = direct_node()
    node._stop_worker()  # this test plays the worker
    from g2sr_ros.node import _Job

    for f in (frames[0], frames[-1]):
        node._on_pose(matrix_to_pose_stamped(f.T_world_cam, f.stamp_ns, "map"))
        node._on_info(camera_info_msg(f.K, W, H, f.stamp_ns, "cam"))
        node._on_image(color_to_image_msg(f.rgb, f.stamp_ns, "cam"))
    job = node._queue.popleft()  # what the worker took before ~/reset came
    assert node._on_reset(Trigger.Request(), Trigger.Response()).success
    node._run_window(job, node._reconstructor)
    assert len(node._map.surfels()) == 0 and node.drops["reset_discarded"] == 1
    node._run_window(_Job(job.window, job.enqueued_s, node._epoch), node._reconstructor)  # a window made after it
    assert len(node._map.surfels()) > 0


def test_pause_and_reset_count_the_frames_they_discard(direct_node, frames):
    node = direct_node()
    f = frames[0]
    node._on_info(camera_info_msg(f.K, W, H, f.stamp_ns, "cam"))
    node._on_image(color_to_image_msg(f.rgb, f.stamp_ns, "cam"))  # paired, awaiting its pose
    node._on_image(color_to_image_msg(f.rgb, f.stamp_ns + 10**8, "cam"))  # awaiting its camera_info
    node._on_pause(SetBool.Request(data=True), SetBool.Response())
    assert node.drops["paused_discarded"] == 2
    node._on_pause(SetBool.Request(data=False), SetBool.Response())
    node._on_image(color_to_image_msg(f.rgb, f.stamp_ns + 2 * 10**8, "cam"))
    node._on_reset(Trigger.Request(), Trigger.Response())
    assert node.drops["reset_discarded"] == 1


def test_one_late_image_is_dropped_and_restarts_nothing(direct_node, frames):
    node = direct_node()
    for k, f in enumerate(frames):
        stamp = 10**9 + k * 3 * 10**8
        node._on_pose(matrix_to_pose_stamped(f.T_world_cam, stamp, "map"))
        node._on_info(camera_info_msg(f.K, W, H, stamp, "cam"))
        node._on_image(color_to_image_msg(f.rgb, stamp, "cam"))
        if k == 5:  # an image 1.2 s late (more than the restart threshold), once
            late = stamp - 12 * 10**8
            node._on_info(camera_info_msg(f.K, W, H, late, "cam"))
            node._on_image(color_to_image_msg(f.rgb, late, "cam"))
    assert node.counts["time_jumps"] == 0 and len(node._poses) == len(frames)
    assert node.drops["stamp_backwards"] == 1


def test_poses_in_another_frame_than_world_frame_are_dropped_and_a_new_extrinsic_starts_over(direct_node, frames):
    slash = direct_node()  # world_frame "/map" is refused (NodeConfig): every output would carry a frame tf2 refuses
    slash._on_pose(matrix_to_pose_stamped(frames[0].T_world_cam, frames[0].stamp_ns, "/map"))  # a ROS 1 habit: the same frame
    assert slash.drops["pose_wrong_frame"] == 0 and len(slash._poses) == 1
    node = direct_node()
    f = frames[0]
    node._on_pose(matrix_to_pose_stamped(f.T_world_cam, f.stamp_ns, "odom"))
    assert node.drops["pose_wrong_frame"] == 1 and node._poses.latest_stamp_ns is None
    node._on_pose(matrix_to_pose_stamped(f.T_world_cam, f.stamp_ns, "map"))
    node._on_info(camera_info_msg(f.K, W, H, f.stamp_ns, "cam"))
    node._on_image(color_to_image_msg(f.rgb, f.stamp_ns, "cam"))
    assert node.counts["keyframes"] == 1 and node._poses.latest_stamp_ns == f.stamp_ns
    same = list(node.config.T_pose_camera)  # the value it has (a parameter file loaded again): nothing restarts
    assert node._on_set_parameters([Parameter("T_pose_camera", value=same)]).successful
    assert node._poses.latest_stamp_ns == f.stamp_ns and node._keyframes.last is not None
    assert node._on_set_parameters([Parameter("T_pose_camera", value=[0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0])]).successful
    # poses and keyframes made with the old extrinsic are gone: no window pairs old with new
    assert node._poses.latest_stamp_ns is None and node._keyframes.last is None


def test_a_bag_looping_in_less_than_the_pose_history_is_mapped_on_every_pass(direct_node, frames):
    """Replayed stamps jump back by the bag's length (2.1 s here, 10 s of pose history): the stream
    restarts (keyframes and poses) instead of dropping every later pass as stamp_backwards."""
    node = direct_node()
    keyframes = []
    for _ in range(2):
        for k, f in enumerate(frames):
            stamp = 10**9 + k * 3 * 10**8
            node._on_pose(matrix_to_pose_stamped(f.T_world_cam, stamp, "map"))
            node._on_info(camera_info_msg(f.K, W, H, stamp, "cam"))
            node._on_image(color_to_image_msg(f.rgb, stamp, "cam"))
        keyframes.append(node.counts["keyframes"])
    # the second pass restarts at its second image; its first image and what lacks a bracketing pose
    # after the old timeline's poses are cleared are counted drops
    assert node.counts["time_jumps"] == 1 and node.drops["stamp_backwards"] <= 1
    assert keyframes[0] >= 2 and keyframes[1] - keyframes[0] >= keyframes[0] - 1
