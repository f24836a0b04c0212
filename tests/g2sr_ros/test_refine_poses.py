"""g2sr-refine-poses on a rendered sequence whose poses were perturbed: the images pull them back."""
import json

import cv2
import numpy as np
import pytest
import torch

from g2sr_core.geometry import so3_exp
from g2sr_core.synthetic import make_sequence
from g2sr_ros.make_bag import read_poses
from g2sr_ros.refine_poses import main

pytest.importorskip("pycolmap")

W, H, FRAMES = 320, 240, 20


def rotation_deg(Ra, Rb):
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1))))


@pytest.fixture(scope="module")
def perturbed_folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("refine") / "seq"
    (root / "color").mkdir(parents=True)
    frames = make_sequence(FRAMES, W, H, seed=3)
    rng = np.random.default_rng(0)
    truth, noisy = [], []
    for i, f in enumerate(frames):
        cv2.imwrite(str(root / "color" / f"{i:06d}.png"), cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR))
        T = f.T_world_cam.copy()
        truth.append(T.copy())
        if i == 7:  # a missing pose is passed through as missing
            noisy.append(None)
            continue
        dR = so3_exp(torch.tensor(rng.normal(size=3) * np.radians(0.7), dtype=torch.float64)).numpy()
        T[:3, :3] = T[:3, :3] @ dR
        T[:3, 3] += rng.normal(size=3) * 0.02
        noisy.append(T)
    np.savetxt(root / "intrinsics.txt", frames[0].K)
    (root / "poses.txt").write_text("\n".join("garbage" if T is None else " ".join(f"{v:.12f}" for v in T.reshape(-1))
                                              for T in noisy) + "\n")
    return root, truth, noisy


def test_refined_poses_agree_with_the_images_better_than_the_perturbed_ones(perturbed_folder, tmp_path, capsys):
    root, truth, noisy = perturbed_folder
    out, summary = tmp_path / "poses.txt", tmp_path / "summary.json"
    assert main([str(root), str(out), "--overlap", "6", "--refine-focal", "--json", str(summary)]) == 0
    refined = read_poses(out)
    assert len(refined) == FRAMES
    s = json.loads(summary.read_text())
    assert s["registered"] >= FRAMES - 2 and s["frames"] == FRAMES
    K = np.loadtxt(root / "intrinsics.txt")
    # focal lengths refined from the exact renders (20 frames with 3 cm steps constrain them to ~2 %:
    # measured fx +0.1 %, fy -2.1 %), principal point kept
    fx, fy, cx, cy = s["intrinsics"]
    assert abs(fx / K[0, 0] - 1) < 0.03 and abs(fy / K[1, 1] - 1) < 0.03 and (cx, cy) == (K[0, 2], K[1, 2])
    idx = [i for i in range(FRAMES) if noisy[i] is not None]
    before = [rotation_deg(noisy[i][:3, :3], truth[i][:3, :3]) for i in idx]
    after = [rotation_deg(refined[i][:3, :3], truth[i][:3, :3]) for i in idx]
    # relative rotations are what triangulation uses: compare consecutive pairs too
    rel = lambda P, i, j: P[i][:3, :3].T @ P[j][:3, :3]  # noqa: E731
    pairs = [(i, j) for i, j in zip(idx, idx[1:])]
    rel_before = [rotation_deg(rel(noisy, i, j), rel(truth, i, j)) for i, j in pairs]
    rel_after = [rotation_deg(rel(refined, i, j), rel(truth, i, j)) for i, j in pairs]
    # absolute: what is left is the one global rotation fitted to the noisy source orientations (~1.1°/√19)
    assert np.median(before) > 0.8 and np.median(after) < 0.45, (np.median(before), np.median(after))
    assert np.median(rel_after) < 0.25 * np.median(rel_before), (np.median(rel_before), np.median(rel_after))
    # relative translations (a window's baselines, in the reference camera) and the metric scale
    rel_t = lambda P, i, j: (np.linalg.inv(P[i]) @ P[j])[:3, 3]  # noqa: E731
    far = [(i, j) for i, j in zip(idx, idx[5:])]
    t_before = [np.linalg.norm(rel_t(noisy, i, j) - rel_t(truth, i, j)) for i, j in far]
    t_after = [np.linalg.norm(rel_t(refined, i, j) - rel_t(truth, i, j)) for i, j in far]
    assert np.median(t_after) < 0.3 * np.median(t_before), (np.median(t_before), np.median(t_after))
    centre_after = [np.linalg.norm(refined[i][:3, 3] - truth[i][:3, 3]) for i in idx]
    assert np.median(centre_after) < 0.03  # metres: the frame fitted to the noisy source centres
    # frame 7 had an image but no source pose: SfM gives it one
    assert rotation_deg(refined[7][:3, :3], truth[7][:3, :3]) < 0.3 and np.linalg.norm(refined[7][:3, 3] - truth[7][:3, 3]) < 0.02
    assert "registered by SfM" in capsys.readouterr().out


def test_errors_are_reported_not_raised(tmp_path, capsys):
    assert main([str(tmp_path / "missing"), str(tmp_path / "p.txt")]) == 2
    assert "no such folder" in capsys.readouterr().err
    root = tmp_path / "few"
    (root / "color").mkdir(parents=True)
    np.savetxt(root / "intrinsics.txt", np.eye(3))
    (root / "poses.txt").write_text(" ".join(["1"] * 16) + "\n")
    assert main([str(root), str(tmp_path / "p.txt")]) == 2
    assert "too few" in capsys.readouterr().err


def test_outputs_are_checked_before_the_sfm(perturbed_folder, tmp_path, capsys):
    root, _, _ = perturbed_folder
    source = (root / "poses.txt").read_text()
    assert main([str(root), str(root / "poses.txt"), "--overwrite"]) == 2  # never the poses it refines
    assert "the folder's own poses" in capsys.readouterr().err and (root / "poses.txt").read_text() == source
    kept = tmp_path / "kept.txt"
    kept.write_text("mine")
    assert main([str(root), str(kept)]) == 2
    assert "pass --overwrite" in capsys.readouterr().err and kept.read_text() == "mine"
    assert main([str(root), str(tmp_path / "p.txt"), "--json", str(tmp_path / "no" / "r.json")]) == 2
    assert "no folder" in capsys.readouterr().err
    assert main([str(root), str(tmp_path), "--json", str(tmp_path / "r.json")]) == 2
    assert "is a folder" in capsys.readouterr().err and not (tmp_path / "r.json").exists()
    # --json over OUT or the source poses (the summary replaced them after the SfM), or over a file that is no JSON
    for target in (tmp_path / "p.txt", root / "poses.txt"):
        assert main([str(root), str(tmp_path / "p.txt"), "--json", str(target)]) == 2
        assert "would write over" in capsys.readouterr().err
    (root / "meta.json").write_text("{}") if not (root / "meta.json").exists() else None
    meta = (root / "meta.json").read_text()
    assert main([str(root), str(tmp_path / "p.txt"), "--json", str(root / "meta.json")]) == 2  # JSON, but an input
    assert "would write over" in capsys.readouterr().err and (root / "meta.json").read_text() == meta
    assert main([str(root), str(tmp_path / "p.txt"), "--json", str(kept)]) == 2
    assert "is not a JSON file: not replacing it" in capsys.readouterr().err and kept.read_text() == "mine"
    assert (root / "poses.txt").read_text() == source
    # a --workdir with a COLMAP database this tool did not make: it was deleted
    work = tmp_path / "work"
    work.mkdir()
    (work / "database.db").write_bytes(b"someone's database")
    assert main([str(root), str(tmp_path / "p.txt"), "--workdir", str(work)]) == 2
    assert "holds database.db that this tool did not make" in capsys.readouterr().err
    assert (work / "database.db").read_bytes() == b"someone's database"


def test_a_reused_workdir_links_this_runs_images(tmp_path, monkeypatch):
    """An earlier run's index-named links point at its own folder's images: each run links its own."""
    import g2sr_ros.refine_poses as R

    class Stop(Exception):
        pass

    def extract_features(database, image_dir, **kw):
        raise Stop(sorted((p.name, p.resolve()) for p in image_dir.iterdir()))

    from types import SimpleNamespace

    stub = SimpleNamespace(extract_features=extract_features, ImageReaderOptions=SimpleNamespace,
                           FeatureExtractionOptions=SimpleNamespace, CameraMode=SimpleNamespace(SINGLE=0),
                           Device=SimpleNamespace(cpu=0))
    monkeypatch.setattr(R, "_import_pycolmap", lambda: stub)
    workdir = tmp_path / "work"
    runs = {}
    for name in ("a", "b"):
        folder = tmp_path / name
        folder.mkdir()
        images = [folder / f"{i}.png" for i in range(2)]
        for p in images:
            p.write_bytes(b"png")
        with pytest.raises(Stop) as stop:
            R.run_sfm(images, np.eye(3), workdir, overlap=1, verbose=True)
        runs[name] = stop.value.args[0]
    assert runs["b"] == [("000000.png", (tmp_path / "b" / "0.png").resolve()), ("000001.png", (tmp_path / "b" / "1.png").resolve())]
    (workdir / "images" / "000000.png").unlink()
    (workdir / "images" / "000000.png").write_bytes(b"a user's file")
    with pytest.raises(ValueError, match="not a link this tool made"):
        R.run_sfm([tmp_path / "a" / "0.png"], np.eye(3), workdir, overlap=1, verbose=True)
    assert (workdir / "images" / "000000.png").read_bytes() == b"a user's file"
