import json

from g2sr_ros.bench import main
from g2sr_ros.demo import ensure_demo_bag


def test_bench_reports_every_stage_and_the_baseline(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["--bag", str(ensure_demo_bag()), "--views", "2", "--width", "128", "--height", "96",
                 "--windows", "2", "--warmup", "1", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert set(r["per_stage_ms"]) >= {"detect", "flow", "track", "triangulate", "total", "render", "tsdf"}
    assert r["windows"] == 2 and r["size"] == "128x96" and r["rps"] > 0
    assert abs(r["rps"] - 1e3 / r["per_stage_ms"]["total"]) < 1e-9
    assert r["splats_per_window"] > 100 and r["weights_mb"] > 0
    assert r["compile_s"] == 0.0  # tests/conftest.py turns compiling off: nothing to warm up
    assert r["dense_baseline"]["rps"] > 0
    assert r["peak_mem_method"] in ("high-water mark", "sampled") and r["peak_mem_mb"] >= 0
    printed = capsys.readouterr().out
    assert "RPS (detect-track-triangulate)" in printed and "dense baseline RPS" in printed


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
