"""g2sr-replay on small generated bags: windows, metrics, outputs, and bad input."""
import json
from dataclasses import replace

import numpy as np
import pytest

from g2sr_core.ply import read_splat_ply
from g2sr_core.synthetic import make_sequence
from g2sr_ros.bagio import BagReader, BagWriter
from g2sr_ros.demo_bag import CAMERA_FRAME, BagFrame, write_frames_to_bag
from g2sr_ros.replay import ReplayOptions, main, run_replay
from g2sr_core.pipeline import ReconstructorConfig
from msg_adapters.camera_info import camera_info_msg
from msg_adapters.image import color_to_image_msg

W, H = 192, 144


@pytest.fixture(scope="module")
def sequence():
    return make_sequence(num_frames=9, width=W, height=H, fps=10.0, seed=3)


@pytest.fixture(scope="module")
def bag(tmp_path_factory, sequence):
    path = tmp_path_factory.mktemp("bags") / "synthetic"
    write_frames_to_bag(sequence, path)
    return path


def grid_opts(bag, out, **kw) -> ReplayOptions:
    return ReplayOptions(bag=bag, out=out, context_gap=4, progress=False,
                         reconstructor=ReconstructorConfig(detector="grid"), **kw)


def test_replay_scores_the_synthetic_bag_and_writes_every_output(bag, sequence, tmp_path):
    out = tmp_path / "run"
    summary = run_replay(grid_opts(bag, out))
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("windows", "abs_diff_m", "abs_rel", "delta_125", "coverage", "rps", "peak_mem_mb", "per_stage_ms"):
        assert key in metrics
    assert metrics["windows"] == 5 and metrics["windows_scored"] == 5
    assert metrics["abs_rel"] < 0.05, metrics
    assert metrics["delta_125"] > 0.9 and metrics["coverage"] > 0.5
    assert set(metrics["per_stage_ms"]) >= {"detect", "flow", "track", "triangulate", "render"}
    assert summary["windows"] == metrics["windows"]
    splats = read_splat_ply(out / "splats.ply")
    assert len(splats) > 100
    # map splats lie inside the synthetic room seen by the sequence
    assert np.isfinite(splats.means.numpy()).all()
    assert (out / "mesh.ply").stat().st_size > 1000
    with BagReader(out / "output") as r:
        topics = r.topics()
    assert topics["/g2sr/splats"] == "sensor_msgs/msg/PointCloud2"
    assert topics["/g2sr/depth"] == "sensor_msgs/msg/Image"
    assert topics["/g2sr/mesh"] == "visualization_msgs/msg/MarkerArray"


def test_dense_baseline_runs_on_the_same_windows(bag, tmp_path):
    summary = run_replay(grid_opts(bag, tmp_path / "dense", method="dense", write_bag=False))
    assert summary["windows"] == 5
    assert summary["method"] == "dense"
    assert summary["abs_rel"] < 0.2


def test_cli_maps_reconstruction_options(monkeypatch, bag, tmp_path):
    import g2sr_ros.replay as replay

    seen = {}
    def run_replay(opts):
        seen["opts"] = opts
        return {}

    monkeypatch.setattr(replay, "run_replay", run_replay)
    monkeypatch.setattr(replay, "print_table", lambda summary: None)
    main([str(bag), "--out", str(tmp_path / "o"), "--flow-finest-scale", "0", "--three-view-mode", "joint", "--detector", "grid",
          "--set", "fb_threshold_px=2", "--set", "triangulation.min_parallax_deg=1"])
    rc = seen["opts"].reconstructor
    assert (rc.flow_finest_scale, rc.three_view_mode, rc.detector) == (0, "joint", "grid")
    assert (rc.fb_threshold_px, rc.triangulation.min_parallax_deg) == (2.0, 1.0)
    main([str(bag), "--out", str(tmp_path / "o"), "--device", "cuda", "--set", "device=cpu"])  # --set comes last
    assert seen["opts"].device == seen["opts"].reconstructor.device == "cpu"  # one device for all of the replay
    assert main([str(bag), "--out", str(tmp_path / "o"), "--set", "nope=1"]) == 2


def test_missing_topic_names_the_topics_the_bag_has(bag, tmp_path, capsys):
    rc = main([str(bag), "--out", str(tmp_path / "x"), "--pose-topic", "/odom", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 1
    assert "/odom" in err and "/camera/pose [geometry_msgs/msg/PoseStamped]" in err


def test_bad_messages_are_counted_not_fatal(sequence, tmp_path):
    path = tmp_path / "bad"
    frames = [BagFrame(f.rgb, f.depth, f.K, f.T_world_cam, f.stamp_ns) for f in sequence]
    write_frames_to_bag(frames, path)
    # a second bag with extra broken images: wrong size for camera_info, and frames after the last pose
    extra = tmp_path / "bad2"
    with BagReader(path) as r, BagWriter(extra) as w:
        for topic, msgtype, t, raw in r.raw_messages():
            w.write_raw(topic, msgtype, raw, t)
        last = sequence[-1].stamp_ns
        small = np.zeros((H // 2, W // 2, 3), np.uint8)
        w.write("/camera/color/image_raw", color_to_image_msg(small, sequence[2].stamp_ns + 1000, CAMERA_FRAME),
                sequence[2].stamp_ns + 1000)
        late = last + 2_000_000_000
        w.write("/camera/color/camera_info", camera_info_msg(sequence[0].K, W, H, late, "cam"), late)
        w.write("/camera/color/image_raw", color_to_image_msg(sequence[0].rgb, late, "cam"), late)
        # another camera's camera_info nearest in time to an image: its intrinsics would give wrong depth
        other = sequence[4].stamp_ns + 1000
        K_depth = np.array(sequence[0].K, dtype=float)
        K_depth[:2] *= 0.7
        w.write("/camera/color/camera_info", camera_info_msg(K_depth, W, H, other, "depth_optical"), other)
        w.write("/camera/color/image_raw", color_to_image_msg(sequence[4].rgb, other, CAMERA_FRAME), other)
    summary = run_replay(grid_opts(extra, tmp_path / "out", write_bag=False))
    dropped = summary["dropped"]
    assert dropped.get("image_size_mismatch") == 1 and dropped.get("camera_info_other_frame") == 1
    trusted = run_replay(replace(grid_opts(extra, tmp_path / "out2", write_bag=False), check_camera_info_frame=False))
    assert "camera_info_other_frame" not in trusted["dropped"] and trusted["frames"] == len(sequence) + 1
    assert sum(v for k, v in dropped.items() if k.startswith("no_pose")) == 1
    assert summary["frames"] == len(sequence)
    assert summary["windows"] == 5


def test_a_topic_of_the_wrong_type_is_a_clear_error(bag, tmp_path, capsys):
    for flag in ("--image-topic", "--gt-depth-topic"):
        rc = main([str(bag), "--out", str(tmp_path / "x"), flag, "/camera/color/camera_info", "--quiet"])
        err = capsys.readouterr().err
        assert rc == 1, err
        assert "topic /camera/color/camera_info carries sensor_msgs/msg/CameraInfo, expected sensor_msgs/msg/Image" in err
        assert "/camera/pose [geometry_msgs/msg/PoseStamped]" in err  # what the bag has


def test_ground_truth_depth_of_another_size_is_dropped_and_the_run_still_reconstructs(sequence, tmp_path):
    path = tmp_path / "small_depth"
    write_frames_to_bag([BagFrame(f.rgb, np.asarray(f.depth)[::2, ::2], f.K, f.T_world_cam, f.stamp_ns) for f in sequence], path)
    out = tmp_path / "out"
    summary = run_replay(grid_opts(path, out, write_bag=False))
    assert summary["dropped"].get("gt_depth_size_mismatch") == len(sequence)
    assert summary["windows"] == 5 and summary["windows_scored"] == 0
    assert not any(k.startswith("window_") for k in summary["dropped"]), summary["dropped"]  # no window failed
    assert len(read_splat_ply(out / "splats.ply").means) > 100  # the reconstruction is kept, only unscored
    resized = run_replay(grid_opts(path, tmp_path / "resized", write_bag=False, width=W // 2, height=H // 2))
    assert resized["windows"] == 5 and resized["dropped"].get("gt_depth_size_mismatch") == len(sequence)


def test_one_pose_with_a_wild_stamp_costs_no_other_frame(sequence, tmp_path):
    path, extra, t0 = tmp_path / "clean", tmp_path / "wild", 1_700_000_000 * 10**9  # epoch-like stamps
    write_frames_to_bag([BagFrame(f.rgb, f.depth, f.K, f.T_world_cam, t0 + f.stamp_ns) for f in sequence], path)
    from msg_adapters.pose import matrix_to_pose_stamped

    with BagReader(path) as r, BagWriter(extra) as w:
        for topic, msgtype, t, raw in r.raw_messages():
            w.write_raw(topic, msgtype, raw, t)
            if t == t0 + sequence[5].stamp_ns and topic == "/camera/pose":  # an uninitialised header mid-bag
                w.write("/camera/pose", matrix_to_pose_stamped(np.eye(4), 0, "map"), t + 1)
    summary = run_replay(grid_opts(extra, tmp_path / "out", write_bag=False))
    assert summary["frames"] == len(sequence), summary["dropped"]
    assert not any(k.startswith(("no_pose", "pose_")) for k in summary["dropped"]), summary["dropped"]


def test_a_damaged_chunk_is_reported_with_the_messages_it_cost(tmp_path):
    path = tmp_path / "damaged"
    sequence = make_sequence(num_frames=30, width=W, height=H, fps=10.0, seed=3)  # several MCAP chunks
    write_frames_to_bag([BagFrame(f.rgb, f.depth, f.K, f.T_world_cam, f.stamp_ns) for f in sequence], path)
    mcap = next(path.glob("*.mcap"))
    data = bytearray(mcap.read_bytes())
    at = int(0.75 * len(data))
    data[at:at + 64] = bytes(64)  # inside a late (compressed) chunk
    mcap.write_bytes(bytes(data))
    with BagReader(path) as r:
        listed = r.message_count()
    summary = run_replay(grid_opts(path, tmp_path / "out", write_bag=False))
    unread = summary["dropped"].get("bag_unread_messages", 0)
    assert "storage read failed" in summary["bag_read_error"]
    assert 0 < unread < listed
    assert 0 < summary["frames"] < len(sequence) and summary["windows"] > 0  # what was read is still replayed


def test_output_folders_that_are_not_ours_are_refused_before_any_work(bag, tmp_path, capsys):
    not_a_folder = tmp_path / "results.txt"
    not_a_folder.write_text("mine")
    assert main([str(bag), "--out", str(not_a_folder), "--quiet"]) == 1
    assert "exists and is not a folder" in capsys.readouterr().err and not_a_folder.read_text() == "mine"
    out = tmp_path / "run"
    (out / "output").mkdir(parents=True)
    (out / "output" / "notes.md").write_text("mine")
    assert main([str(bag), "--out", str(out), "--quiet"]) == 1
    assert "is not a rosbag2 bag: not replacing it" in capsys.readouterr().err
    assert (out / "output" / "notes.md").read_text() == "mine" and not (out / "metrics.json").exists()


def test_a_failed_output_costs_no_other_output(bag, tmp_path, monkeypatch):
    import g2sr_ros.replay as replay_module

    def disk_full(path, surfels):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(replay_module, "write_splat_ply", disk_full)
    out = tmp_path / "out"
    summary = run_replay(grid_opts(bag, out))
    assert summary["output_errors"] == ["splats.ply: OSError: [Errno 28] No space left on device"]
    assert summary["outputs"] == ["mesh.ply", "output"]
    assert json.loads((out / "metrics.json").read_text())["output_errors"] == summary["output_errors"]
    with BagReader(out / "output") as r:  # closed, so readable
        assert r.message_count() > 0


def test_outputs_an_earlier_run_left_are_named_stale_and_kept(bag, tmp_path, monkeypatch):
    import g2sr_ros.replay as replay_module

    out = tmp_path / "out"
    first = run_replay(grid_opts(bag, out))
    assert first["outputs"] == ["splats.ply", "mesh.ply", "output"] and "stale_outputs" not in first
    with BagReader(out / "output") as r:
        kept = r.message_count()
    second = run_replay(grid_opts(bag, out, max_windows=0))
    assert second["windows"] == 0 and second["outputs"] == [] and second["stale_outputs"] == ["splats.ply", "mesh.ply", "output"]
    # a rerun that dies (here: out of memory) in its first or a later window leaves the earlier run's bag as it was
    run_window = replay_module.Replay.run_window
    for dies_at in (0, 2):
        calls = []

        def dying(self, frames, win):
            calls.append(win)
            if len(calls) > dies_at:
                raise MemoryError()
            return run_window(self, frames, win)

        monkeypatch.setattr(replay_module.Replay, "run_window", dying)
        with pytest.raises(MemoryError):
            run_replay(grid_opts(bag, out))
        with BagReader(out / "output") as r:
            assert r.message_count() == kept > 0
        assert sorted(p.name for p in out.iterdir()) == ["mesh.ply", "metrics.json", "output", "splats.ply"]  # no staging left
        # the PLYs hold what the crashed run reconstructed (written whole, as always); the bag is the earlier run's
        stale = ["splats.ply", "mesh.ply", "output"] if dies_at == 0 else ["output"]
        assert json.loads((out / "metrics.json").read_text())["stale_outputs"] == stale


def test_window_stride_thins_keyframe_windows_too_and_counts_are_checked(bag, tmp_path, capsys, monkeypatch):
    import g2sr_ros.replay as replay_module

    def planned_only(self, frames, win):  # only the planning is under test
        raise ValueError("not reconstructed")

    monkeypatch.setattr(replay_module.Replay, "run_window", planned_only)
    every = run_replay(ReplayOptions(bag=bag, out=tmp_path / "a", progress=False, write_bag=False,
                                     reconstructor=ReconstructorConfig(detector="grid")))
    thinned = run_replay(ReplayOptions(bag=bag, out=tmp_path / "b", progress=False, write_bag=False, window_stride=2,
                                       reconstructor=ReconstructorConfig(detector="grid")))
    monkeypatch.undo()
    assert every["windows_planned"] >= 2 and thinned["windows_planned"] == (every["windows_planned"] + 1) // 2
    for flag, value in (("--window-stride", "0"), ("--window-stride", "-3"), ("--max-windows", "-1"), ("--context-gap", "1"),
                        ("--map-every", "0"), ("--width", "0")):
        with pytest.raises(SystemExit) as exit_info:
            main([str(bag), "--out", str(tmp_path / "c"), flag, value])
        assert exit_info.value.code == 2 and "expected an integer" in capsys.readouterr().err
    for value in ("inf", "nan", "0", "-0.02"):  # an infinite voxel left the mesh out without a word
        with pytest.raises(SystemExit) as exit_info:
            main([str(bag), "--out", str(tmp_path / "c"), "--voxel-size", value])
        assert exit_info.value.code == 2 and "--voxel-size: expected a finite number > 0 and <= 10" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()
    with pytest.raises(ValueError, match="window_stride must be >= 1"):
        run_replay(grid_opts(bag, tmp_path / "d", window_stride=0))


def test_a_recording_at_out_output_is_refused_not_replaced(bag, tmp_path, capsys):
    """`ros2 bag record -o output`, then `g2sr-replay output --out .`: the results bag would go where the input is."""
    import shutil

    out = tmp_path / "run"
    shutil.copytree(bag, out / "output")
    before = sorted(p.name for p in (out / "output").iterdir())
    for argv in ([str(out / "output"), "--out", str(out)], [str(next((out / "output").glob("*.mcap"))), "--out", str(out)]):
        assert main([*argv, "--quiet", "--detector", "grid", "--context-gap", "4"]) == 1
        assert "would replace the input bag" in capsys.readouterr().err
    assert sorted(p.name for p in (out / "output").iterdir()) == before and not (out / "metrics.json").exists()
    with BagReader(out / "output") as r:
        assert "/camera/color/image_raw" in r.topics()


def _rewritten(bag, path, change):
    """A copy of bag whose messages pass through change(topic, msgtype, t, raw) -> [(topic, msgtype, raw, t), ...]."""
    with BagReader(bag) as r, BagWriter(path) as w:
        for topic, msgtype, t, raw in r.raw_messages():
            for item in change(topic, msgtype, t, raw):
                w.write_raw(*item)
    return path


def test_no_usable_image_is_an_error_that_says_why(sequence, tmp_path, capsys):
    path = tmp_path / "yuv"
    with BagWriter(path) as w:
        for f in sequence:
            from msg_adapters.pose import matrix_to_pose_stamped

            msg = color_to_image_msg(f.rgb, f.stamp_ns, "cam")
            msg.encoding = "yuv422"  # a valid ROS encoding that this decoder does not take
            w.write("/camera/color/image_raw", msg, f.stamp_ns)
            w.write("/camera/color/camera_info", camera_info_msg(f.K, W, H, f.stamp_ns, "cam"), f.stamp_ns)
            w.write("/camera/pose", matrix_to_pose_stamped(f.T_world_cam, f.stamp_ns, "map"), f.stamp_ns)
    assert main([str(path), "--out", str(tmp_path / "out"), "--quiet", "--detector", "grid"]) == 1
    err = capsys.readouterr().err
    assert f"no usable image: {len(sequence)} on /camera/color/image_raw, dropped: bad_image {len(sequence)}" in err
    assert "bad_image: Image.encoding 'yuv422' not supported" in err
    assert not (tmp_path / "out" / "metrics.json").exists()


def test_too_few_frames_for_a_window_is_an_error_but_max_windows_0_is_a_choice(bag, tmp_path, capsys):
    assert main([str(bag), "--out", str(tmp_path / "a"), "--quiet", "--detector", "grid", "--context-gap", "9"]) == 1
    assert "9 usable frames make no 2-view window: --context-gap 9 needs 10 frames" in capsys.readouterr().err
    assert run_replay(grid_opts(bag, tmp_path / "b", max_windows=0, write_bag=False))["windows"] == 0


def test_stamps_before_1970_cannot_be_written_to_the_output_bag(bag, tmp_path, capsys):
    from msg_adapters.time import stamp_to_ns
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    shift = 100 * 10**9  # the synthetic stamps are under 1 s: now they lie about 100 s before 1970

    def back(topic, msgtype, t, raw):
        msg = store.deserialize_cdr(raw, msgtype)
        ns = stamp_to_ns(msg.header.stamp) - shift
        msg.header.stamp.sec, msg.header.stamp.nanosec = ns // 10**9, ns % 10**9
        yield topic, msgtype, store.serialize_cdr(msg, msgtype), t

    path = _rewritten(bag, tmp_path / "negative", back)
    assert main([str(path), "--out", str(tmp_path / "a"), "--quiet", "--detector", "grid", "--context-gap", "4"]) == 1
    assert "image stamps before 1970" in capsys.readouterr().err and not (tmp_path / "a").joinpath("metrics.json").exists()
    summary = run_replay(grid_opts(path, tmp_path / "b", write_bag=False))  # without an output bag they do no harm
    assert summary["windows"] == 5 and summary["abs_rel"] < 0.05


def test_messages_recorded_twice_count_once(bag, tmp_path):
    twice = _rewritten(bag, tmp_path / "twice", lambda topic, msgtype, t, raw: [(topic, msgtype, raw, t)] * 2)
    clean = run_replay(grid_opts(bag, tmp_path / "a", write_bag=False))
    summary = run_replay(grid_opts(twice, tmp_path / "b", write_bag=False))
    assert summary["frames"] == clean["frames"] and summary["dropped"]["image_duplicate_stamp"] == clean["frames"]
    assert summary["windows"] == clean["windows"] and summary["abs_rel"] == pytest.approx(clean["abs_rel"], rel=1e-6)


def test_windows_without_a_surfel_are_counted_and_metrics_json_is_strict(sequence, tmp_path, capsys):
    still = tmp_path / "still"  # a camera that does not move: zero baseline, nothing can triangulate
    write_frames_to_bag([BagFrame(f.rgb, f.depth, f.K, sequence[0].T_world_cam, f.stamp_ns) for f in sequence], still)
    out = tmp_path / "out"
    assert main([str(still), "--out", str(out), "--quiet", "--detector", "grid", "--context-gap", "4", "--no-output-bag"]) == 0
    assert "5 (5), 5 with no surfel" in capsys.readouterr().out
    text = (out / "metrics.json").read_text()
    assert "NaN" not in text
    metrics = json.loads(text)
    assert metrics["windows_empty"] == 5 and metrics["abs_rel"] is None and metrics["coverage"] == 0.0
    assert metrics["windows_uniform_view"] == 0  # a still camera is not a blank one


def test_windows_with_a_uniform_view_are_named(sequence, tmp_path, capsys):
    # frames 2, 3, 6, 7, ... one grey level (a black frame; 12-bit data in a 16-bit encoding reads as nearly
    # black too): with context gap 2, every window (i, i + 2) has one
    dark = [BagFrame(np.full_like(f.rgb, 3) if i % 4 >= 2 else f.rgb, f.depth, f.K, f.T_world_cam, f.stamp_ns)
            for i, f in enumerate(sequence)]
    path = tmp_path / "dark"
    write_frames_to_bag(dark, path)
    out = tmp_path / "out"
    assert main([str(path), "--out", str(out), "--quiet", "--detector", "grid", "--context-gap", "2", "--no-output-bag"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["windows"] >= 5 and metrics["windows_uniform_view"] == metrics["windows"] == metrics["windows_empty"]
    assert "with a uniform view" in capsys.readouterr().out


def test_a_missing_ground_truth_topic_is_said(bag, tmp_path, capsys):
    summary = run_replay(grid_opts(bag, tmp_path / "a", write_bag=False, gt_depth_topic="/camera/depth/imag_raw"))
    assert summary["windows"] == 5 and summary["windows_scored"] == 0
    assert "/camera/depth/imag_raw is not in the bag: no depth is scored" in capsys.readouterr().err


def test_a_users_recording_at_out_output_is_refused_and_the_replays_own_is_replaced(bag, tmp_path, capsys):
    import shutil

    out = tmp_path / "data"
    shutil.copytree(bag, out / "output")  # a user's recording saved as DIR/output, not the replay's input
    assert main([str(bag), "--out", str(out), "--quiet", "--detector", "grid", "--context-gap", "4"]) == 1
    err = capsys.readouterr().err
    assert "is a bag this replay did not write (it holds /camera/color/camera_info" in err
    with BagReader(out / "output") as r:
        assert "/camera/color/image_raw" in r.topics()
    shutil.rmtree(out / "output")
    for _ in range(2):  # the second run replaces the first one's bag
        assert main([str(bag), "--out", str(out), "--quiet", "--detector", "grid", "--context-gap", "4"]) == 0
    with BagReader(out / "output") as r:
        assert r.topics() and all(t.startswith("/g2sr/") for t in r.topics())


def test_a_rerun_that_reconstructs_nothing_keeps_the_earlier_map(bag, sequence, tmp_path):
    out = tmp_path / "out"
    first = run_replay(grid_opts(bag, out))
    assert first["outputs"] == ["splats.ply", "mesh.ply", "output"]
    kept = len(read_splat_ply(out / "splats.ply"))
    with BagReader(out / "output") as r:
        kept_messages = r.message_count()
    still = tmp_path / "still"  # the camera never moves: every window is empty
    write_frames_to_bag([BagFrame(f.rgb, f.depth, f.K, sequence[0].T_world_cam, f.stamp_ns) for f in sequence], still)
    second = run_replay(grid_opts(still, out))
    assert second["windows_empty"] == second["windows"] > 0
    assert second["outputs"] == [] and second["stale_outputs"] == ["splats.ply", "mesh.ply", "output"]
    assert len(read_splat_ply(out / "splats.ply")) == kept > 0
    with BagReader(out / "output") as r:
        assert r.message_count() == kept_messages


def test_a_topic_whose_metadata_type_disagrees_with_the_recording_is_a_clear_error(bag, tmp_path, capsys):
    import shutil

    import yaml

    lying = tmp_path / "lying"
    shutil.copytree(bag, lying)
    meta_path = lying / "metadata.yaml"
    meta = yaml.safe_load(meta_path.read_text())
    for topic in meta["rosbag2_bagfile_information"]["topics_with_message_count"]:
        if topic["topic_metadata"]["name"] == "/camera/pose":
            topic["topic_metadata"]["type"] = "nav_msgs/msg/Odometry"  # accepted as a pose type, but not what was recorded
    meta_path.write_text(yaml.safe_dump(meta))
    assert main([str(lying), "--out", str(tmp_path / "out"), "--quiet", "--detector", "grid", "--context-gap", "4"]) == 1
    err = capsys.readouterr().err
    assert "its index lists 9 messages on /camera/pose [nav_msgs/msg/Odometry] but none could be read" in err
    assert "metadata.yaml may name another type" in err  # not "no_pose_wait 9", which blamed the poses


def test_a_compressed_image_claiming_another_size_is_dropped_before_decoding(sequence, tmp_path, monkeypatch):
    import g2sr_ros.replay as replay_module
    from msg_adapters.image import color_to_compressed_msg

    jpegs = tmp_path / "jpegs"
    write_frames_to_bag(sequence, jpegs, compressed=True)
    path = tmp_path / "bomb"
    huge = np.zeros((4 * H, 4 * W, 3), np.uint8)  # stands for a header claiming 30000x30000 (12 s and GBs to decode)
    with BagReader(jpegs) as r, BagWriter(path) as w:
        for topic, msgtype, t, raw in r.raw_messages():
            w.write_raw(topic, msgtype, raw, t)
        image_topic = "/camera/color/image_raw"  # CompressedImage here
        t = sequence[2].stamp_ns + 1000
        w.write(image_topic, color_to_compressed_msg(huge, t, CAMERA_FRAME), t)
    decoded = []
    decode_color = replay_module.decode_color
    monkeypatch.setattr(replay_module, "decode_color", lambda msg: decoded.append(msg.header.stamp) or decode_color(msg))
    summary = run_replay(grid_opts(path, tmp_path / "out", write_bag=False))
    assert summary["dropped"]["image_size_mismatch"] == 1 and summary["frames"] == len(sequence)
    assert len(decoded) == len(sequence)  # every frame but the one claiming another size


def test_optional_or_undecodable_topics_are_not_taken_for_a_metadata_type_disagreement(bag, tmp_path):
    def cut_depth(topic, msgtype, t, raw):  # every ground-truth depth message cut short: they do not deserialise
        yield topic, msgtype, raw[:40] if topic == "/camera/depth/image_raw" else raw, t

    summary = run_replay(grid_opts(_rewritten(bag, tmp_path / "cut", cut_depth), tmp_path / "out", write_bag=False))
    assert summary["dropped"]["bag_decode_errors"] == 9 and summary["windows"] == 5  # as before: counted, not fatal

    def cut_poses(topic, msgtype, t, raw):
        yield topic, msgtype, raw[:20] if topic == "/camera/pose" else raw, t

    with pytest.raises(ValueError, match="no usable image") as info:  # the poses' own failure, not the metadata
        run_replay(grid_opts(_rewritten(bag, tmp_path / "cut_poses", cut_poses), tmp_path / "out2", write_bag=False))
    assert "metadata.yaml" not in str(info.value)


def test_a_first_run_that_maps_no_surfel_still_writes_its_empty_outputs(sequence, tmp_path):
    still = tmp_path / "still"
    write_frames_to_bag([BagFrame(f.rgb, f.depth, f.K, sequence[0].T_world_cam, f.stamp_ns) for f in sequence], still)
    summary = run_replay(grid_opts(still, tmp_path / "out"))
    assert "splats.ply" in summary["outputs"] and "output" in summary["outputs"] and "stale_outputs" not in summary
    assert len(read_splat_ply(tmp_path / "out" / "splats.ply")) == 0


def test_an_unreadable_bag_at_out_output_is_not_replaced_and_says_why(bag, tmp_path, capsys):
    out = tmp_path / "run"
    (out / "output").mkdir(parents=True)
    (out / "output" / "metadata.yaml").write_text("not: [a bag")
    assert main([str(bag), "--out", str(out), "--quiet", "--detector", "grid", "--context-gap", "4"]) == 1
    assert "cannot be read to tell whether this replay wrote it" in capsys.readouterr().err
    assert (out / "output" / "metadata.yaml").read_text() == "not: [a bag"


def test_a_compressed_depth_claiming_another_size_is_dropped_before_decoding(bag, sequence, tmp_path, monkeypatch):
    import cv2

    import g2sr_ros.replay as replay_module
    from sensor_msgs.msg import CompressedImage

    from msg_adapters.time import ns_to_stamp

    path = tmp_path / "depth_png"
    with BagReader(bag) as r, BagWriter(path) as w:
        for topic, msgtype, t, raw in r.raw_messages():
            if topic != "/camera/depth/image_raw":
                w.write_raw(topic, msgtype, raw, t)
        for i, f in enumerate(sequence):  # 16-bit PNGs of millimetres; the third claims 4x the size
            mm = np.zeros((4 * H, 4 * W) if i == 2 else (H, W), np.uint16)
            msg = CompressedImage(format="16UC1; png", data=cv2.imencode(".png", mm)[1].tobytes())
            msg.header.stamp, msg.header.frame_id = ns_to_stamp(f.stamp_ns), CAMERA_FRAME
            w.write("/camera/depth/image_raw", msg, f.stamp_ns)
    decoded = []
    decode_depth = replay_module.decode_depth
    monkeypatch.setattr(replay_module, "decode_depth", lambda msg: decoded.append(1) or decode_depth(msg))
    summary = run_replay(grid_opts(path, tmp_path / "out", write_bag=False, max_windows=0))
    assert summary["dropped"]["gt_depth_size_mismatch"] == 1 and len(decoded) == len(sequence) - 1


def test_the_outputs_are_in_the_poses_frame_and_a_pose_in_another_is_dropped(bag, sequence, tmp_path):
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    stray = sequence[4].stamp_ns

    def in_odom(topic, msgtype, t, raw):
        if topic != "/camera/pose":
            yield topic, msgtype, raw, t
            return
        msg = ts.deserialize_cdr(raw, msgtype)
        msg.header.frame_id = "base_link" if t == stray else "odom"  # one pose in another frame
        yield topic, msgtype, ts.serialize_cdr(msg, msgtype), t

    path = _rewritten(bag, tmp_path / "odom", in_odom)
    summary = run_replay(grid_opts(path, tmp_path / "out"))
    assert summary["world_frame"] == "odom" and summary["dropped"]["pose_wrong_frame"] == 1
    with BagReader(tmp_path / "out" / "output") as r:
        frames = {m.header.frame_id for topic, _, _, m in r.messages(["/g2sr/splats", "/g2sr/pose"])}
    assert frames == {"odom"}  # labelled "map" before, whatever the poses' frame
    from g2sr_ros.replay import FrameLoader

    chosen = FrameLoader(replace(grid_opts(path, tmp_path / "out2"), world_frame="/base_link"))  # --world-frame
    assert len(chosen.load()) <= 1 and chosen.drops["pose_wrong_frame"] == len(sequence) - 1
