import json

import pytest

from g2sr_ros.bench_rounds import main, parse_configs, summarize

_TINY = ["--synthetic", "--width", "128", "--height", "96", "--windows", "2", "--warmup", "1"]


def _report(rps: float, sliding: bool = False) -> dict:
    total = 1e3 / rps
    return {"machine": "box", "device": "cpu", "size": "512x384", "frames": "demo", "windows": 20, "rps": rps,
            "per_stage_ms": {"detect": 20.0, "flow": 40.0, "track": 5.0, "triangulate": total - 65.0, "total": total,
                             "render": 50.0},
            "peak_mem_mb": 60.0 + rps, "splats_per_window": 10702.0, "new_splats_per_window": 5000.0 if sliding else 10702.0,
            "dense_baseline": {"rps": 10.0}, "g2sr_over_dense_rps": rps / 10.0, "compile_s": 5.0}


def test_the_table_gives_every_run_and_the_median_per_configuration():
    table = summarize({"2-view": [_report(10.0), _report(8.0), _report(12.5)], "sliding": [_report(5.0, True), _report(4.0, True)]})
    assert "| RPS, each run | 10.00 / 8.00 / 12.50, **median 10.00** | 5.00 / 4.00, **median 4.50** |" in table
    # stage medians over the runs, in the bench's order; no TSDF column where no run timed it
    assert "| detect / flow / track / triangulate / total / render, median ms | 20.0 / 40.0 / 5.0 / 35.0 / 100.0 / 50.0 |" in table
    assert "| peak memory, MB | 68.0–72.5 | 64.0–65.0 |" in table
    assert "| new surfels per window | 10,702.0 | 5,000.0 |" in table
    assert "| dense baseline RPS (g2sr / dense) | 10.00 (0.80–1.25) | 10.00 (0.40–0.50) |" in table


def test_configs_need_a_label():
    assert parse_configs(["2-view=--views 2", "joint = --views 3 --three-view-mode joint"]) == {
        "2-view": ["--views", "2"], "joint": ["--views", "3", "--three-view-mode", "joint"]}
    with pytest.raises(ValueError, match="LABEL=ARGS"):
        parse_configs(["--views 2"])


def test_an_out_that_is_a_file_is_refused(tmp_path, capsys):
    from g2sr_ros.bench_rounds import main

    (tmp_path / "notes").write_text("mine")
    with pytest.raises(SystemExit) as exit_info:
        main(["--out", str(tmp_path / "notes")])
    assert exit_info.value.code == 2 and "is a file" in capsys.readouterr().err and (tmp_path / "notes").read_text() == "mine"


def test_rounds_run_each_configuration_in_its_own_process(tmp_path, capsys):
    out = tmp_path / "rounds"
    assert main(["--rounds", "2", "--out", str(out), "--config", "2-view=--views 2", "--config", "3-view=--views 3",
                 "--", *_TINY]) == 0
    reports = {p.name: json.loads(p.read_text()) for p in sorted(out.glob("round*_*.json"))}
    assert sorted(reports) == ["round1_0.json", "round1_1.json", "round2_0.json", "round2_1.json"]
    assert [reports[f"round{r}_{c}.json"]["views"] for r in (1, 2) for c in (0, 1)] == [2, 3, 2, 3]
    assert all(r["size"] == "128x96" and r["frames"] == "synthetic" for r in reports.values())
    printed = capsys.readouterr().out
    assert "round 2/2  3-view:" in printed and "| | 2-view | 3-view |" in printed
    assert (out / "rounds.md").read_text() in printed


def test_a_failing_run_stops_the_rounds_and_keeps_what_ran(tmp_path, capsys):
    out = tmp_path / "rounds"
    assert main(["--rounds", "2", "--out", str(out), "--config", "ok=--views 2", "--config", "bad=--set nope=1",
                 "--", *_TINY]) == 1
    err = capsys.readouterr().err
    assert "unknown setting 'nope'" in err and "exited 2" in err
    assert [p.name for p in out.glob("round*_*.json")] == ["round1_0.json"]
    assert "| RPS, each run |" in (out / "rounds.md").read_text()
    kept = (out / "rounds.md").read_text()
    (out / "roundtrip_notes.json").write_text("{}")  # a user's file: not one of the reports
    with pytest.raises(SystemExit) as exit_info:  # a rerun into the folder must not replace (or mix with) these results
        main(["--rounds", "1", "--out", str(out), "--config", "bad=--set nope=1"])
    assert exit_info.value.code == 2 and "pass --overwrite" in capsys.readouterr().err
    assert (out / "rounds.md").read_text() == kept
    assert sorted(p.name for p in out.glob("round*_*.json")) == ["round1_0.json", "roundtrip_notes.json"]
    assert main(["--rounds", "1", "--out", str(out), "--overwrite", "--config", "bad=--set nope=1", "--", *_TINY]) == 1
    assert [p.name for p in out.glob("round*_*.json")] == ["roundtrip_notes.json"]  # only this run's reports went
    assert (out / "rounds.md").read_text() == "no completed runs\n"
