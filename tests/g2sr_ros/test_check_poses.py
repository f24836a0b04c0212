"""g2sr-check-poses on generated bags: consistent synthetic poses pass; a bag without depth is refused."""
import dataclasses
import json

import numpy as np
import pytest

from g2sr_core.synthetic import make_sequence
from g2sr_ros.check_poses import main
from g2sr_ros.demo_bag import write_frames_to_bag


@pytest.fixture(scope="module")
def sequence():
    return make_sequence(num_frames=9, width=192, height=144, fps=10.0, seed=3)


def test_consistent_bag_agrees_to_a_fraction_of_a_pixel(tmp_path, sequence, capsys):
    write_frames_to_bag(sequence, tmp_path / "bag")
    assert main([str(tmp_path / "bag"), "--gap", "4", "--every", "2", "--json", str(tmp_path / "r.json")]) == 0
    r = json.loads((tmp_path / "r.json").read_text())
    assert len(r["pairs"]) == 3 and all(p["points"] > 100 for p in r["pairs"])
    assert r["median_px"] < 0.3, r
    assert "median over pairs" in capsys.readouterr().out


def test_a_drifting_pose_shows_up(tmp_path, sequence):
    drifted = list(sequence)
    T = drifted[4].T_world_cam.copy()
    c, s = np.cos(np.radians(1.0)), np.sin(np.radians(1.0))
    T[:3, :3] = T[:3, :3] @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    drifted[4] = dataclasses.replace(drifted[4], T_world_cam=T)
    write_frames_to_bag(drifted, tmp_path / "bag")
    assert main([str(tmp_path / "bag"), "--gap", "4", "--every", "4", "--json", str(tmp_path / "r.json")]) == 0
    pairs = json.loads((tmp_path / "r.json").read_text())["pairs"]
    assert [p["frames"] for p in pairs] == [[0, 4], [4, 8]] and all(p["median_px"] > 1.0 for p in pairs)


def test_bag_without_depth_is_refused(tmp_path, sequence, capsys):
    write_frames_to_bag([dataclasses.replace(f, depth=None) for f in sequence], tmp_path / "bag")
    assert main([str(tmp_path / "bag")]) == 2
    assert "no depth" in capsys.readouterr().err
    assert main([str(tmp_path / "bag"), "--width", "64"]) == 2


def test_a_bag_too_short_for_the_gap_is_an_error_not_nan(tmp_path, sequence, capsys):
    write_frames_to_bag(sequence[:3], tmp_path / "bag")
    assert main([str(tmp_path / "bag"), "--json", str(tmp_path / "r.json")]) == 2  # default --gap 20
    assert "no frame pair 20 frames apart could be checked" in capsys.readouterr().err and not (tmp_path / "r.json").exists()
    assert main([str(tmp_path / "bag"), "--gap", "1", "--json", str(tmp_path / "missing" / "r.json")]) == 2
    assert "no folder" in capsys.readouterr().err
    assert main([str(tmp_path / "bag"), "--gap", "1", "--json", str(tmp_path)]) == 2  # a folder: refused before the work
    assert "is a folder" in capsys.readouterr().err


def test_json_inside_the_bag_and_size_0_are_refused(tmp_path, sequence, capsys):
    write_frames_to_bag(sequence[:3], tmp_path / "bag")
    before = (tmp_path / "bag" / "metadata.yaml").read_text()
    assert main([str(tmp_path / "bag"), "--gap", "1", "--json", str(tmp_path / "bag" / "metadata.yaml")]) == 2
    assert "would write over" in capsys.readouterr().err and (tmp_path / "bag" / "metadata.yaml").read_text() == before
    with pytest.raises(SystemExit) as exit_info:  # it ran at the bag's own size before
        main([str(tmp_path / "bag"), "--width", "0", "--height", "48"])
    assert exit_info.value.code == 2 and "expected an integer in 1..16384" in capsys.readouterr().err
