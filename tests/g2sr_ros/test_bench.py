import json

import pytest

from g2sr_ros.bench import main
from g2sr_ros.demo import ensure_demo_bag


def test_bench_reports_every_stage_and_the_baseline(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["--bag", str(ensure_demo_bag()), "--views", "2", "--width", "128", "--height", "96",
                 "--windows", "2", "--warmup", "1", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert set(r["per_stage_ms"]) >= {"detect", "flow", "track", "triangulate", "total", "render", "tsdf"}
    assert r["windows"] == 2 and r["size"] == "128x96" and r["rps"] > 0
    assert r["distinct_windows"] == 3  # the warm-up window and both timed ones: no window repeats
    assert abs(r["rps"] - 1e3 / r["per_stage_ms"]["total"]) < 1e-9
    assert r["splats_per_window"] > 100 and r["weights_mb"] > 0
    assert r["compile_s"] == 0.0  # tests/conftest.py turns compiling off: nothing to warm up
    assert r["dense_baseline"]["rps"] > 0
    assert r["peak_mem_method"] in ("high-water mark", "sampled") and r["peak_mem_mb"] >= 0
    printed = capsys.readouterr().out
    assert "RPS (detect-track-triangulate)" in printed and "dense baseline RPS" in printed
    assert "2 (3 of 3)" in printed


def test_bench_refuses_an_unknown_setting_before_running(capsys):
    assert main(["--bag", str(ensure_demo_bag()), "--set", "nope=1", "--windows", "1"]) == 2
    assert "unknown setting 'nope'" in capsys.readouterr().err


def test_bench_sliding_windows_reuse_the_shared_pair(tmp_path, capsys):
    args = ["--bag", str(ensure_demo_bag()), "--views", "3", "--width", "128", "--height", "96", "--windows", "3", "--warmup", "1"]
    assert main(args + ["--sliding", "--json", str(tmp_path / "s.json")]) == 0
    assert main(args + ["--json", str(tmp_path / "i.json")]) == 0
    sliding, independent = (json.loads((tmp_path / n).read_text()) for n in ("s.json", "i.json"))
    assert sliding["sliding"] is True and independent["sliding"] is False
    # the shared pair comes from the previous window: only the new pair's surfels are solved
    assert sliding["new_splats_per_window"] < 0.75 * sliding["splats_per_window"]
    assert independent["new_splats_per_window"] == independent["splats_per_window"]
    assert "sliding keyframe windows" in capsys.readouterr().out


_WITHOUT_BAG_TOOLS = """
import json, sys
for name in ("open3d", "rosbags", "mcap", "rclpy", "msg_adapters", "sensor_msgs", "geometry_msgs"):
    sys.modules[name] = None  # as on a GPU machine with only torch and OpenCV: importing them fails
from g2sr_ros.bench import main
assert main(["--synthetic", "--views", "3", "--width", "128", "--height", "96", "--windows", "2", "--warmup", "1",
             "--json", sys.argv[1]]) == 0
"""


def test_bench_on_synthetic_frames_needs_no_bag_tools_ros_messages_or_open3d(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "synthetic.json"
    run = subprocess.run([sys.executable, "-c", _WITHOUT_BAG_TOOLS, str(out)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    r = json.loads(out.read_text())
    assert r["frames"] == "synthetic" and r["views"] == 3 and r["windows"] == 2
    assert set(r["per_stage_ms"]) >= {"detect", "flow", "track", "triangulate", "total", "render"}
    assert "tsdf" not in r["per_stage_ms"]  # no Open3D: the stage is not timed rather than faked
    assert r["splats_per_window"] > 100 and r["dense_baseline"]["rps"] > 0
    assert "RPS (detect-track-triangulate)" in run.stdout


def test_bench_refuses_a_missing_bag_and_zero_windows(tmp_path, capsys):
    assert main(["--bag", str(tmp_path / "nope"), "--windows", "1"]) == 2
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--synthetic", "--windows", "0"])
    assert "expected an integer >= 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--synthetic", "--warmup", "-1"])
    assert "expected an integer >= 0" in capsys.readouterr().err
    # the report's place is checked before the work, not after it
    assert main(["--synthetic", "--json", str(tmp_path / "no" / "r.json")]) == 2
    assert "no folder" in capsys.readouterr().err
    assert main(["--synthetic", "--json", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err


def test_bench_refuses_bad_devices_sizes_and_json_targets_before_running(tmp_path, capsys):
    bag = ensure_demo_bag()
    assert main(["--bag", str(bag), "--device", "bogus", "--windows", "1"]) == 2
    assert "device must be 'cpu' or 'cuda[:N]', got 'bogus'" in capsys.readouterr().err
    for flag in ("--width", "--height"):
        with pytest.raises(SystemExit) as exit_info:  # 0 was ignored: the bag's own size, reported as 0x48
            main(["--bag", str(bag), flag, "0"])
        assert exit_info.value.code == 2 and "expected an integer in 1..16384" in capsys.readouterr().err
    # --json inside the input bag (its metadata.yaml was replaced), or over a file that is not an earlier result
    for args in (["--bag", str(bag)], []):  # the demo bag is the input without --bag
        assert main([*args, "--json", str(bag / "metadata.yaml")]) == 2
        assert "would write over" in capsys.readouterr().err
    notes = tmp_path / "notes.txt"
    notes.write_text("mine")
    assert main(["--bag", str(bag), "--json", str(notes)]) == 2
    assert "is not a JSON file: not replacing it" in capsys.readouterr().err and notes.read_text() == "mine"


def test_the_3_view_dense_baseline_triangulates_both_pairs_as_the_replay_does(tmp_path):
    reports = {}
    for views in (2, 3):
        out = tmp_path / f"{views}.json"
        assert main(["--synthetic", "--views", str(views), "--width", "128", "--height", "96", "--windows", "1",
                     "--warmup", "0", "--detector", "grid", "--json", str(out)]) == 0
        reports[views] = json.loads(out.read_text())["dense_baseline"]
    assert (reports[2]["pairs"], reports[3]["pairs"]) == (1, 2)
    # windows (0, 4) and (0, 4, 8): the second pair's points come on top of the first's
    assert reports[3]["points_per_window"] > 1.6 * reports[2]["points_per_window"] > 0


def test_sliding_windows_of_a_short_bag_start_over_rather_than_reuse_every_window(monkeypatch, tmp_path):
    import g2sr_ros.bench as bench

    frames = bench.synthetic_frames
    monkeypatch.setattr(bench, "synthetic_frames", lambda w, h: frames(w, h)[:13])  # two sliding 3-view windows
    out = tmp_path / "short.json"
    assert main(["--synthetic", "--views", "3", "--width", "128", "--height", "96", "--windows", "4", "--warmup", "1",
                 "--sliding", "--detector", "grid", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["distinct_windows"] == 2 and r["windows"] == 4 and r["warmup"] == 1
    # every window solves its new pair (the first of each pass both): none is found whole in the cache
    assert r["per_stage_ms"]["triangulate"] > 0 and r["new_splats_per_window"] > 0
    assert r["triangulated_surfels_per_s"] > 0
