"""End-to-end check across processes: g2sr-node in one, g2sr-play of a bag in another, this one receives.

    python -m g2sr_ros.e2e [--bag BAG] [--rate R] [--at-start] [-p key:=value ...]

Counts ~/splats and ~/depth messages against the windows the node reports on /diagnostics, and
prints per-window latency (the node's, from the window's last keyframe entering the queue to its
outputs being published) and the input rate the node sustained (images received per second of
stream, and whether any window was dropped for overload). The bag plays once the node has compiled
its kernels; with ``--at-start`` as soon as the node is up (a robot's first seconds), and the report
adds when the first ~/splats arrived and the kernels were compiled, counted from the node's launch.
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from g2sr_ros.cli_args import finite_number
from g2sr_ros.ros_domain import domain_id_problem

IMAGE_TOPIC = "/camera/color/image_raw"
NODE_TOPIC_REMAPS = ["-r", f"image:={IMAGE_TOPIC}", "-r", "camera_info:=/camera/color/camera_info",
                     "-r", "pose:=/camera/pose"]


@dataclass
class E2EResult:
    rate: float
    splats_msgs: int = 0
    depth_msgs: int = 0
    splats_stamps: list[int] = field(default_factory=list)
    depth_stamps: list[int] = field(default_factory=list)
    receive_gaps_s: list[float] = field(default_factory=list)
    diagnostics: dict[str, str] = field(default_factory=dict)
    first_splats_s: float | None = None  # after the node process was launched
    compiled_s: float | None = None  # same clock: diagnostics first said warming_up False
    splats_while_compiling: int = 0
    node_returncode: int | None = None
    play_returncode: int | None = None
    play_output: str = ""

    @property
    def windows(self) -> int:
        return int(self.diagnostics.get("windows_reconstructed", 0))

    @property
    def overload_drops(self) -> int:
        return sum(int(v) for k, v in self.diagnostics.items() if k.startswith("drop_queue"))


def run_e2e(bag: Path, rate: float = 1.0, params: Sequence[str] = (), domain_id: int | None = None,
            settle_s: float = 60.0, startup_timeout_s: float = 300.0, at_start: bool = False) -> E2EResult:
    """Start the node and the player as subprocesses on one ROS domain and receive here (at_start: play
    as soon as the node publishes diagnostics, not once it has compiled its kernels)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image, PointCloud2

    from g2sr_ros.bagio import BagReader

    with BagReader(bag) as reader:
        expected_images = sum(1 for _ in reader.raw_messages([IMAGE_TOPIC]))
    env = dict(os.environ)
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(domain_id)
    problem = domain_id_problem(domain_id, env)
    if problem is not None:
        raise ValueError(problem)
    result = E2EResult(rate)
    ctx = Context()
    # not sys.argv: '-p key:=value' there would read as a remap rule. The domain goes to this context
    # only: the caller's environment (a test process's later nodes) stays on its own domain
    rclpy.init(args=[], context=ctx, domain_id=domain_id)
    node_cmd = [sys.executable, "-m", "g2sr_ros.node", "--ros-args", *NODE_TOPIC_REMAPS, *sum((["-p", p] for p in params), [])]
    launched = time.monotonic()
    node_proc = subprocess.Popen(node_cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    play_proc = None
    try:
        peer = rclpy.create_node("g2sr_e2e_receiver", context=ctx)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(peer)
        reliable = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
        last_rx = [None]

        def on_splats(msg: PointCloud2) -> None:
            now = time.monotonic()
            if last_rx[0] is not None:
                result.receive_gaps_s.append(now - last_rx[0])
            last_rx[0] = now
            if result.first_splats_s is None:
                result.first_splats_s = now - launched
            result.splats_msgs += 1
            result.splats_stamps.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)

        def on_depth(msg: Image) -> None:
            result.depth_msgs += 1
            result.depth_stamps.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)

        def on_diag(msg: DiagnosticArray) -> None:
            for st in msg.status:
                if st.name.startswith("g2sr"):
                    result.diagnostics = {kv.key: kv.value for kv in st.values}
                    if result.compiled_s is None and result.diagnostics.get("warming_up") == "False":
                        result.compiled_s = time.monotonic() - launched
                        result.splats_while_compiling = result.splats_msgs

        peer.create_subscription(PointCloud2, "/g2sr/splats", on_splats, reliable)
        peer.create_subscription(Image, "/g2sr/depth", on_depth, reliable)
        peer.create_subscription(DiagnosticArray, "/diagnostics", on_diag, reliable)
        deadline = time.monotonic() + startup_timeout_s
        # node up, publishing diagnostics and (unless at_start) done warming up (compiling its kernels)
        ready = (lambda: bool(result.diagnostics)) if at_start else (lambda: result.diagnostics.get("warming_up") == "False")
        while not ready() and time.monotonic() < deadline:
            if node_proc.poll() is not None:
                raise RuntimeError(f"g2sr-node exited with {node_proc.returncode}:\n{node_proc.stdout.read()}")
            ex.spin_once(timeout_sec=0.1)
        if not result.diagnostics:
            raise RuntimeError("g2sr-node published no diagnostics within the start-up timeout")
        if not ready():
            raise RuntimeError("g2sr-node was still warming up at the end of the start-up timeout")
        play_cmd = [sys.executable, "-m", "g2sr_ros.play", str(bag), "--rate", str(rate), "--start-delay", "1.0", "--wait-for-subscribers", "30"]
        play_proc = subprocess.Popen(play_cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        while play_proc.poll() is None:
            ex.spin_once(timeout_sec=0.05)
        result.play_returncode = play_proc.returncode
        result.play_output = play_proc.stdout.read()
        # done when the worker is idle with an empty queue and every reconstructed window has arrived here
        deadline = time.monotonic() + settle_s
        while time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.1)
            d = result.diagnostics
            idle = (d.get("queue_depth") == "0" and d.get("worker_busy") == "False"
                    and d.get("images_received") == str(expected_images))
            compiled = result.compiled_s is not None
            if idle and compiled and result.windows and result.splats_msgs >= result.windows and result.depth_msgs >= result.windows:
                break
        peer.destroy_node()
    finally:
        for proc in (play_proc, node_proc):
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    proc.kill()
        result.node_returncode = node_proc.returncode
        rclpy.shutdown(context=ctx)
    return result


def print_result(r: E2EResult, out=None) -> None:
    out = sys.stdout if out is None else out  # at call time: a redirected stdout is the one to use
    d = r.diagnostics
    gaps = np.array(r.receive_gaps_s) if r.receive_gaps_s else np.array([np.nan])
    rows = [
        ("playback rate", f"{r.rate:g}x"),
        ("images received by the node", d.get("images_received", "?")),
        ("keyframes / windows reconstructed", f"{d.get('keyframes', '?')} / {r.windows}"),
        ("~/splats, ~/depth received here", f"{r.splats_msgs}, {r.depth_msgs}"),
        ("window latency p50 / p95 [ms] (node)", f"{d.get('latency_ms_p50', '?')} / {d.get('latency_ms_p95', '?')}"),
        ("median gap between windows here [s]", f"{np.median(gaps):.2f}"),
        ("windows dropped for overload", str(r.overload_drops)),
        ("drops (all reasons)", d.get("drops_total", "?")),
    ]
    if r.first_splats_s is not None or r.compiled_s is not None:
        at = lambda s: "-" if s is None else f"{s:.1f}"  # noqa: E731
        rows += [("first ~/splats after the node's launch [s]", at(r.first_splats_s)),
                 ("kernels compiled after the node's launch [s]", at(r.compiled_s)),
                 ("~/splats received before that", str(r.splats_while_compiling))]
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}", file=out)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m g2sr_ros.e2e", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bag", type=Path, default=None, help="bag to play (default: the demo bag)")
    p.add_argument("--rate", type=finite_number(0.0, 1e6, above_minimum=True), nargs="+", default=[1.0], help="playback rates to try, one run each")
    p.add_argument("-p", dest="params", action="append", default=[], help="node parameter key:=value")
    p.add_argument("--domain-id", type=int, default=None)
    p.add_argument("--at-start", action="store_true", help="play as soon as the node is up, while it compiles its kernels")
    a = p.parse_args(argv)
    if a.bag is None:
        from g2sr_ros.demo import ensure_demo_bag

        a.bag = ensure_demo_bag()
        a.params = ["image_transport:=compressed", *a.params]  # the demo bag's colour is JPEG
    # reliable input: frames the node cannot keep up with are dropped in its queue, where they are counted
    a.params = ["input_qos:=reliable", *a.params]
    problem = domain_id_problem(a.domain_id)
    if problem is not None:
        print(f"g2sr_ros.e2e: error: {problem}", file=sys.stderr)
        return 2
    ok = True
    for rate in a.rate:
        r = run_e2e(a.bag, rate, a.params, a.domain_id, at_start=a.at_start)
        print_result(r)
        print()
        ok &= r.windows > 0 and r.splats_msgs >= r.windows and r.depth_msgs >= r.windows
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
