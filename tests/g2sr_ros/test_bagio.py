"""BagReader/BagWriter over MCAP directories, sqlite3 bags and lone .mcap files; g2sr-play end to end."""
import math
import os
import sys
import shutil
import subprocess
import threading
from collections import Counter
import time
from pathlib import Path

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from geometry_msgs.msg import PoseStamped as RclpyPoseStamped
from sensor_msgs.msg import CameraInfo

from g2sr_ros.bagio import BagReader, BagWriter, msgtype_of
from g2sr_ros.play import main as play_main
from g2sr_ros.play import parse_remaps, play_bag, resolve_msg_class
from msg_adapters import camera_info_msg, color_to_image_msg, decode_color, matrix_to_pose_stamped, pose_to_matrix, stamp_to_ns

RGB = np.random.default_rng(0).integers(0, 256, (8, 6, 3), dtype=np.uint8)
K = np.array([[50.0, 0, 3], [0, 50, 4], [0, 0, 1]])
T0 = 1_700_000_000_000_000_000


def sample_messages(n=3):
    """[(topic, rclpy msg, t_ns)] in time order."""
    out = []
    for i in range(n):
        t = T0 + i * 100_000_000
        T = np.eye(4)
        T[0, 3] = i
        out += [("/camera/color/image_raw", color_to_image_msg(RGB, t, "cam"), t),
                ("/camera/color/camera_info", camera_info_msg(K, 6, 8, t, "cam"), t + 1),
                ("/camera/pose", matrix_to_pose_stamped(T, t, "map"), t + 2)]
    return out


def write_mcap_dir(path, msgs):
    with BagWriter(path) as w:
        for topic, msg, t in msgs:
            w.write(topic, msg, t)
        return dict(w.counts)


def check_contents(path, msgs):
    with BagReader(path) as r:
        assert r.topics() == {"/camera/color/image_raw": "sensor_msgs/msg/Image",
                              "/camera/color/camera_info": "sensor_msgs/msg/CameraInfo",
                              "/camera/pose": "geometry_msgs/msg/PoseStamped"}
        got = list(r.messages())
        assert r.decode_errors == 0 and r.read_error is None
    assert [(t, ns) for t, _, ns, _ in got] == [(t, ns) for t, _, ns in msgs]
    for (_, _, _, m), (_, ref, _) in zip(got, msgs):
        assert stamp_to_ns(m.header.stamp) == stamp_to_ns(ref.header.stamp)
        if hasattr(ref, "encoding"):
            assert np.array_equal(decode_color(m), RGB)
        elif hasattr(ref, "pose"):
            np.testing.assert_array_equal(pose_to_matrix(m), pose_to_matrix(ref))


def test_mcap_directory_round_trip(tmp_path):
    msgs = sample_messages()
    counts = write_mcap_dir(tmp_path / "bag", msgs)
    assert counts == {"/camera/color/image_raw": 3, "/camera/color/camera_info": 3, "/camera/pose": 3}
    assert (tmp_path / "bag" / "metadata.yaml").is_file()
    check_contents(tmp_path / "bag", msgs)
    with BagReader(tmp_path / "bag") as r:
        only = [t for t, *_ in r.messages(["/camera/pose"])]
        raw = list(r.raw_messages(["/camera/color/camera_info"]))
    assert only == ["/camera/pose"] * 3
    assert isinstance(raw[0][3], bytes)  # CDR as rclpy wrote it (padding bytes may differ: compare decoded)
    assert deserialize_message(raw[0][3], CameraInfo) == msgs[1][1]


def test_lone_mcap_file(tmp_path):
    msgs = sample_messages(2)
    write_mcap_dir(tmp_path / "bag", msgs)
    lone = tmp_path / "lone.mcap"
    shutil.copy(next((tmp_path / "bag").glob("*.mcap")), lone)
    check_contents(lone, msgs)


def test_foreign_mcap_written_by_mcap_ros2(tmp_path):
    from mcap_ros2.writer import Writer as McapWriter

    msgdef, _ = get_typestore(Stores.ROS2_JAZZY).generate_msgdef("geometry_msgs/msg/PoseStamped", ros_version=2)
    path = tmp_path / "foreign.mcap"
    with path.open("wb") as fh:
        w = McapWriter(fh)
        schema = w.register_msgdef("geometry_msgs/msg/PoseStamped", msgdef)
        pose = {"header": {"stamp": {"sec": 5, "nanosec": 7}, "frame_id": "map"},
                "pose": {"position": {"x": 1.0, "y": 2.0, "z": 3.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}
        w.write_message("/camera/pose", schema, pose, log_time=123, publish_time=123)
        w.finish()
    with BagReader(path) as r:
        assert r.topics() == {"/camera/pose": "geometry_msgs/msg/PoseStamped"}
        (topic, typ, t, m), = list(r.messages())
    assert t == 123 and stamp_to_ns(m.header.stamp) == 5_000_000_007
    np.testing.assert_array_equal(pose_to_matrix(m)[:3, 3], [1.0, 2.0, 3.0])


def test_sqlite3_bag(tmp_path):
    msgs = sample_messages(2)
    ts = get_typestore(Stores.ROS2_JAZZY)
    path = tmp_path / "sqlite_bag"
    with Writer(path, version=8, storage_plugin=StoragePlugin.SQLITE3) as w:
        conns = {}
        for topic, msg, t in msgs:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype_of(msg), typestore=ts)
            w.write(conns[topic], t, serialize_message(msg))
    assert list(path.glob("*.db3"))
    check_contents(path, msgs)


def test_missing_and_corrupt_bags(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope"):
        BagReader(tmp_path / "nope")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(os.urandom(2000))
    with pytest.raises(ValueError, match="junk.mcap"):
        BagReader(junk)
    bad_dir = tmp_path / "bad_dir"
    bad_dir.mkdir()
    (bad_dir / "metadata.yaml").write_text("rosbag2_bagfile_information: [unterminated\n")
    with pytest.raises(ValueError, match="bad_dir"):
        BagReader(bad_dir)
    empty_dir = tmp_path / "empty_dir"
    empty_dir.mkdir()
    with pytest.raises(ValueError, match="empty_dir: .*no metadata.yaml and no .mcap file: it is not a rosbag2 bag"):
        BagReader(empty_dir)


def test_a_bag_directory_without_metadata_names_its_mcap_file_and_the_recovery(tmp_path):
    # rosbag2 writes metadata.yaml when a recording closes: a killed recorder leaves only its MCAP file
    msgs = sample_messages()
    write_mcap_dir(tmp_path / "bag", msgs)
    (tmp_path / "bag" / "metadata.yaml").unlink()
    (mcap,) = (tmp_path / "bag").glob("*.mcap")
    with pytest.raises(ValueError) as err:
        BagReader(tmp_path / "bag")
    assert "has no metadata.yaml" in str(err.value) and str(mcap) in str(err.value)
    assert f"g2sr-recover-bag {tmp_path / 'bag'} NEW_BAG" in str(err.value)
    check_contents(mcap, msgs)  # the file the message names reads whole
    shutil.copy(mcap, tmp_path / "bag" / "split_1.mcap")
    with pytest.raises(ValueError, match="it holds 2 split MCAP files: `g2sr-recover-bag "):
        BagReader(tmp_path / "bag")


def test_truncated_message_is_counted_not_raised(tmp_path):
    msgs = sample_messages(1)
    path = tmp_path / "bag"
    with BagWriter(path) as w:
        for topic, msg, t in msgs:
            w.write(topic, msg, t)
        data = serialize_message(matrix_to_pose_stamped(np.eye(4), T0, "map"))
        w.write_raw("/camera/pose", "geometry_msgs/msg/PoseStamped", data[:20], T0 + 10)
        w.write("/camera/pose", matrix_to_pose_stamped(np.eye(4), T0 + 20, "map"), T0 + 20)
    with BagReader(path) as r:
        got = [(t, ns) for t, _, ns, _ in r.messages()]
        assert r.decode_errors == 1
    assert got == [(t, ns) for t, _, ns in msgs] + [("/camera/pose", T0 + 20)]


def test_writer_never_destroys_user_data(tmp_path):
    write_mcap_dir(tmp_path / "bag", sample_messages(1))
    with pytest.raises(FileExistsError):
        BagWriter(tmp_path / "bag")
    BagWriter(tmp_path / "bag", overwrite=True).close()  # a bag may be replaced when asked
    with BagReader(tmp_path / "bag") as r:
        assert r.message_count() == 0
    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "thesis.tex").write_text("do not delete")
    with pytest.raises(FileExistsError, match="not a rosbag2 bag"):
        BagWriter(precious, overwrite=True)
    assert (precious / "thesis.tex").is_file()
    notes = tmp_path / "notes.txt"  # a lone file is replaced only when it is a bag file
    notes.write_text("do not delete either")
    with pytest.raises(FileExistsError, match="not a rosbag2 bag"):
        BagWriter(notes, overwrite=True)
    assert notes.read_text() == "do not delete either"
    lone = next((tmp_path / "bag").glob("*.mcap"))
    assert BagWriter.is_bag(lone) and BagWriter.is_bag(tmp_path / "bag") and not BagWriter.is_bag(precious)
    with pytest.raises(ValueError, match="already carries"):
        with BagWriter(tmp_path / "b2") as w:
            w.write("/x", matrix_to_pose_stamped(np.eye(4), 0, "map"), 0)
            w.write("/x", camera_info_msg(K, 6, 8, 0, "cam"), 1)


@pytest.mark.parametrize("topic", ["", "camera/image", "/camera//image", "/camera/image/", "/camera/2d", "/cam era",
                                   "/camera/__image", "/~/image"])
def test_writer_refuses_topic_names_ros_would_refuse(tmp_path, topic):
    with pytest.raises(ValueError, match="not a fully qualified ROS 2 name|double underscore"):
        with BagWriter(tmp_path / "bag") as w:
            w.write(topic, matrix_to_pose_stamped(np.eye(4), 0, "map"), 0)
    assert not (tmp_path / "bag").exists()
    with BagWriter(tmp_path / "ok") as w:  # the names the tools write
        for name in ("/camera/color/image_raw", "/g2sr/depth/camera_info", "/a_1/B2"):
            w.write(name, matrix_to_pose_stamped(np.eye(4), 0, "map"), 0)


def test_writer_replaces_a_bag_only_with_a_complete_one(tmp_path, monkeypatch):
    """The new bag is written beside the old one and moved in by close(); a write that raises, is
    discarded or fails to move in leaves the old bag readable, and no staging folder behind."""
    msgs = sample_messages(3)
    path = tmp_path / "bag"
    write_mcap_dir(path, msgs)
    w = BagWriter(path, overwrite=True)
    w.write("/camera/pose", matrix_to_pose_stamped(np.eye(4), 5, "map"), 5)
    check_contents(path, msgs)  # still the old bag while the new one is written
    w.discard()
    assert w.closed and sorted(p.name for p in tmp_path.iterdir()) == ["bag"]
    check_contents(path, msgs)
    with pytest.raises(RuntimeError, match="camera died"):
        with BagWriter(path, overwrite=True) as w:
            w.write("/camera/pose", matrix_to_pose_stamped(np.eye(4), 5, "map"), 5)
            raise RuntimeError("camera died")
    check_contents(path, msgs)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag"]

    real_rename = Path.rename
    # moving the new bag in fails (after the old one was moved aside); then moving the old one back fails too
    for failing, error in ((("bag",), "Input/output"), (("bag", "replaced"), "nor the old one back: the old bag is")):
        w = BagWriter(path, overwrite=True)
        w.write("/camera/pose", matrix_to_pose_stamped(np.eye(4), 5, "map"), 5)

        def rename(self, target, failing=failing):
            if self.name in failing and self.parent.name.endswith(".partial"):
                raise OSError(5, "Input/output error")
            return real_rename(self, target)

        monkeypatch.setattr(Path, "rename", rename)
        with pytest.raises(OSError, match=error):
            w.close()
        monkeypatch.undo()
        if len(failing) == 1:
            check_contents(path, msgs)
            assert sorted(p.name for p in tmp_path.iterdir()) == ["bag"]
    staging = next(tmp_path.glob(".bag.*.partial"))  # kept: it holds the old bag
    (staging / "replaced").rename(path)
    shutil.rmtree(staging)
    check_contents(path, msgs)

    long_name = tmp_path / ("b" * 240)  # the staging folder's name must fit too
    with BagWriter(long_name) as w:
        w.write("/camera/pose", matrix_to_pose_stamped(np.eye(4), 5, "map"), 5)
    assert BagWriter.is_bag(long_name)
    shutil.rmtree(long_name)

    with BagWriter(path, overwrite=True) as w:  # and a complete one does replace it
        w.write("/camera/pose", matrix_to_pose_stamped(np.eye(4), 5, "map"), 5)
    with BagReader(path) as r:
        assert [(topic, t) for topic, _, t, _ in r.messages()] == [("/camera/pose", 5)]
    with pytest.raises(ValueError, match="is closed"):
        w.write("/camera/pose", matrix_to_pose_stamped(np.eye(4), 6, "map"), 6)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag"]


def test_play_helpers():
    from sensor_msgs.msg import Image

    assert resolve_msg_class("sensor_msgs/msg/Image") is Image
    with pytest.raises(ValueError, match="not available"):
        resolve_msg_class("no_such_pkg/msg/Thing")
    with pytest.raises(ValueError, match="pkg/msg/Name"):
        resolve_msg_class("Image")
    assert parse_remaps(["/a:=/b"]) == {"/a": "/b"}
    with pytest.raises(ValueError, match="FROM:=TO"):
        parse_remaps(["/a=/b"])


def test_play_publishes_to_a_subscriber(tmp_path, monkeypatch, capsys):
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import Image

    msgs = sample_messages(4)
    write_mcap_dir(tmp_path / "bag", msgs)
    domain = 100 + os.getpid() % 100  # a domain of our own: parallel test runs do not cross-talk
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    # the process's own command line is not ROS arguments: read as a remap rule, this would move the poses
    monkeypatch.setattr(sys, "argv", ["g2sr-play", "/camera/pose:=/elsewhere"])
    ctx = Context()
    rclpy.init(args=[], context=ctx, domain_id=domain)
    node = rclpy.create_node("play_test_sub", context=ctx)
    images, poses = [], []
    node.create_subscription(Image, "/remapped/image", images.append, 10)
    node.create_subscription(PoseStamped, "/camera/pose", poses.append, 10)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    spinner = threading.Thread(target=ex.spin, daemon=True)
    spinner.start()
    try:
        t0 = time.monotonic()
        rc = play_main([str(tmp_path / "bag"), "--rate", "2", "--start-delay", "2.0",
                        "--topics", "/camera/color/image_raw", "/camera/pose",
                        "--remap", "/camera/color/image_raw:=/remapped/image"])
        elapsed = time.monotonic() - t0
        deadline = time.monotonic() + 5
        while (len(images) < 4 or len(poses) < 4) and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        ex.shutdown()  # stops the spin; the node is destroyed only after the spinning thread has left it
        spinner.join(timeout=5)
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    assert rc == 0
    assert len(images) == 4 and len(poses) == 4
    assert np.array_equal(decode_color(images[2]), RGB)
    assert [stamp_to_ns(p.header.stamp) for p in poses] == [T0 + i * 100_000_000 for i in range(4)]
    assert elapsed >= 2.0 + 0.3 / 2 - 0.05  # 0.3 s of log time at rate 2
    out = capsys.readouterr().out
    assert "/remapped/image: 4" in out and "/camera/pose: 4" in out and "camera_info" not in out


def test_play_waits_until_its_messages_are_acknowledged_and_names_those_that_are_not(tmp_path, caplog, monkeypatch):
    """g2sr-play leaves only once every subscriber has acknowledged what it published (reliable QoS), at most
    wait_for_acked_s: a publisher destroyed straight after its last message dropped an image still in flight."""
    import logging

    import rclpy
    from rclpy.context import Context
    from rclpy.publisher import Publisher

    from g2sr_ros.play import play_bag

    write_mcap_dir(tmp_path / "bag", sample_messages(2))
    ctx = Context()
    rclpy.init(context=ctx, domain_id=205 + os.getpid() % 25)  # Fast DDS takes domains 0..232 (its ports); beyond, the process exits
    node = rclpy.create_node("play_ack_test", context=ctx)
    waits = []
    try:
        play_bag(node, tmp_path / "bag", rate=50.0, topics=["/camera/pose"], wait_for_acked_s=2.0)  # the real wait
        monkeypatch.setattr(Publisher, "wait_for_all_acked", lambda self, timeout: waits.append(timeout.nanoseconds) or False)
        with caplog.at_level(logging.WARNING, logger="g2sr-play"):
            play_bag(node, tmp_path / "bag", rate=50.0, topics=["/camera/pose"], wait_for_acked_s=2.0)
        assert "messages on /camera/pose not acknowledged by every subscriber within 2.0 s" in caplog.text
        assert len(waits) == 1 and 0 < waits[0] <= 2_000_000_000
        play_bag(node, tmp_path / "bag", rate=50.0, topics=["/camera/pose"], wait_for_acked_s=0.0)
        assert len(waits) == 1  # 0: no wait
        with pytest.raises(ValueError, match="wait-for-all-acked"):
            play_bag(node, tmp_path / "bag", wait_for_acked_s=float("nan"))
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)


def test_play_waits_for_a_subscriber_before_the_first_message(tmp_path, caplog):
    import logging

    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    from g2sr_ros.play import play_bag

    write_mcap_dir(tmp_path / "bag", sample_messages(3))
    ctx = Context()
    rclpy.init(context=ctx, domain_id=170 + os.getpid() % 30)
    player, listener = rclpy.create_node("play_wait_test", context=ctx), rclpy.create_node("play_wait_sub", context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(listener)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    got = []

    def subscribe_late():
        time.sleep(0.5)  # the player is up first, as when the node is still starting
        listener.create_subscription(PoseStamped, "/camera/pose", got.append, 10)

    late = threading.Thread(target=subscribe_late)
    late.start()
    try:
        play_bag(player, tmp_path / "bag", rate=50.0, topics=["/camera/pose"], wait_for_subscribers_s=10.0)
        late.join()
        for _ in range(100):
            if len(got) == 3:
                break
            time.sleep(0.05)
        assert len(got) == 3  # reliable, and matched before the first message
        with caplog.at_level(logging.WARNING, logger="g2sr-play"):
            play_bag(player, tmp_path / "bag", rate=50.0, topics=["/camera/color/camera_info"], wait_for_subscribers_s=0.3)
        assert "no subscriber after 0.3 s on /camera/color/camera_info" in caplog.text
    finally:
        executor.shutdown()
        spinner.join(timeout=5)  # as above: the spinning thread leaves the listener before it is destroyed
        player.destroy_node()
        listener.destroy_node()
        rclpy.shutdown(context=ctx)


def test_play_loops_until_stopped(tmp_path, caplog):
    import logging

    import rclpy
    from rclpy.context import Context

    from g2sr_ros.play import play_bag

    write_mcap_dir(tmp_path / "bag", sample_messages(2))
    ctx = Context()
    rclpy.init(context=ctx, domain_id=200 + os.getpid() % 30)
    node = rclpy.create_node("play_loop_test", context=ctx)
    published = Counter()
    try:
        with caplog.at_level(logging.WARNING, logger="g2sr-play"):
            play_bag(node, tmp_path / "bag", rate=50.0, loop=True, topics=["/camera/pose"], qos="sensor",
                     remap={"/camera/poses": "/pose"}, should_stop=lambda: published["/camera/pose"] >= 5, published=published)
        assert "remapped topics not in" in caplog.text and "/camera/poses" in caplog.text  # a typo'd FROM is said
        with pytest.raises(ValueError, match="rate"):
            play_bag(node, tmp_path / "bag", rate=0.0)
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    assert published == {"/camera/pose": 5}  # 2 per pass: the bag was replayed from the start


def test_play_skips_a_garbled_message_and_refuses_a_bad_remap(tmp_path, capsys):
    path = tmp_path / "bag"
    with BagWriter(path) as w:
        for i in range(3):
            w.write("/camera/pose", matrix_to_pose_stamped(np.eye(4), T0 + i, "map"), T0 + i)
        data = serialize_message(matrix_to_pose_stamped(np.eye(4), T0 + 3, "map"))
        w.write_raw("/camera/pose", "geometry_msgs/msg/PoseStamped", data[:20], T0 + 3)  # cut short
        w.write("/camera/pose", matrix_to_pose_stamped(np.eye(4), T0 + 4, "map"), T0 + 4)
    assert play_main([str(path), "--rate", "1000"]) == 0
    out = capsys.readouterr().out
    assert "published 4 messages" in out and "undecodable on /camera/pose: 1" in out
    assert play_main([str(path), "--remap", "/camera/pose:=not a topic"]) == 2
    assert "cannot publish /camera/pose [geometry_msgs/msg/PoseStamped] as 'not a topic'" in capsys.readouterr().err



def test_play_refuses_a_wait_or_rate_it_cannot_keep(tmp_path, capsys):
    # inf reached time.sleep and rclpy's Duration as OverflowError tracebacks; a negative delay was ignored
    bag = tmp_path / "nope"  # never opened: the values are refused first
    for flag, value in (("--start-delay", "inf"), ("--start-delay", "-1"), ("--wait-for-all-acked", "inf"),
                        ("--wait-for-subscribers", "nan"), ("--rate", "0"), ("--rate", "inf")):
        with pytest.raises(SystemExit) as exit_info:
            play_main([str(bag), flag, value])
        assert exit_info.value.code == 2 and f"{flag}: expected a finite number" in capsys.readouterr().err
    for kwargs in (dict(start_delay=math.inf), dict(wait_for_subscribers_s=-1.0), dict(wait_for_acked_s=math.nan),
                   dict(start_delay=1e30)):
        with pytest.raises(ValueError, match="must be 0..3.2e\\+07 seconds"):
            play_bag(None, bag, **kwargs)
    with pytest.raises(ValueError, match="--rate must be positive and finite"):
        play_bag(None, bag, rate=math.inf)


def test_a_ros1_bag_is_read_and_play_names_the_conversion_it_needs(tmp_path, capsys):
    from rosbags.rosbag1 import Writer as Ros1Writer

    ts = get_typestore(Stores.ROS1_NOETIC)
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    Pose, PoseStamped = ts.types["geometry_msgs/msg/Pose"], ts.types["geometry_msgs/msg/PoseStamped"]
    Point, Quaternion = ts.types["geometry_msgs/msg/Point"], ts.types["geometry_msgs/msg/Quaternion"]
    path = tmp_path / "old.bag"
    with Ros1Writer(path) as w:
        conn = w.add_connection("/camera/pose", "geometry_msgs/msg/PoseStamped", typestore=ts)
        for i in range(3):
            msg = PoseStamped(Header(i, Time(1_700_000_000 + i, 0), "map"), Pose(Point(float(i), 0.0, 0.0), Quaternion(0.0, 0.0, 0.0, 1.0)))
            w.write(conn, T0 + i, ts.serialize_ros1(msg, "geometry_msgs/msg/PoseStamped"))
    with BagReader(path) as r:  # what replay reads: decoded messages, whatever the bag's ROS version
        assert r.is_ros1
        assert [pose_to_matrix(m)[0, 3] for _, _, _, m in r.messages()] == [0.0, 1.0, 2.0]
    # play publishes the stored bytes, which rclpy cannot take from a ROS 1 bag: refused, naming the fix
    assert play_main([str(path), "--rate", "1000"]) == 2
    err = capsys.readouterr().err
    assert "ROS 1 bag" in err and "rosbags-convert" in err
    converted = tmp_path / "converted"
    subprocess.run([sys.executable, "-m", "rosbags.convert", "--src", str(path), "--dst", str(converted), "--dst-storage",
                    "mcap", "--dst-typestore", "ros2_jazzy"], check=True, capture_output=True)
    with BagReader(converted) as r:
        assert not r.is_ros1
        assert [deserialize_message(d, RclpyPoseStamped).pose.position.x for _, _, _, d in r.raw_messages()] == [0.0, 1.0, 2.0]
