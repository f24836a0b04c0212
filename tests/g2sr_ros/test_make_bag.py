"""g2sr-make-bag on tiny generated folders (both layouts) and the demo-bag writer."""
import importlib.util
import json
import sys
import types
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from g2sr_core.geometry import so3_exp
from g2sr_ros import demo_bag
from g2sr_ros.bagio import BagReader
from g2sr_ros.demo_bag import BagFrame, main as demo_main, write_demo_bag, write_frames_to_bag
from g2sr_ros.make_bag import DEFAULT_T0_S, TUM_INTRINSICS, main
from msg_adapters import decode_color, decode_depth, intrinsics_from_camera_info, pose_to_matrix, stamp_to_ns
from msg_adapters.pose import rotmat_to_quat_xyzw

W, H = 32, 24
K = np.array([[30.0, 0, 15.5], [0, 31.0, 11.5], [0, 0, 1]])
TOPICS = ["/camera/color/image_raw", "/camera/color/camera_info", "/camera/pose", "/camera/depth/image_raw"]


def image(i):
    yy, xx = np.mgrid[0:H, 0:W]
    return np.dstack([(xx * 8 + i) % 256, (yy * 10) % 256, np.full((H, W), 40 * i % 256)]).astype(np.uint8)


def pose(i):
    T = np.eye(4)
    T[:3, :3] = so3_exp(torch.tensor([0.1 * i, 0.2, -0.05 * i], dtype=torch.float64)).numpy()
    T[:3, 3] = [0.1 * i, -0.2, 0.3]
    return T


def depth_mm(i):
    d = (1000 + 50 * i + np.arange(W)[None, :] * 10 + np.zeros((H, 1))).astype(np.uint16)
    d[0, 0], d[1, 1] = 0, 65535
    return d


def read_bag(path):
    out = {t: [] for t in TOPICS}
    with BagReader(path) as r:
        for topic, _, t_ns, msg in r.messages():
            out[topic].append((t_ns, msg))
    return out


@pytest.fixture
def g2sr_folder(tmp_path):
    root = tmp_path / "seq"
    (root / "color").mkdir(parents=True)
    (root / "depth").mkdir()
    np.savetxt(root / "intrinsics.txt", K)
    lines = []
    for i in range(6):
        T = pose(i)
        if i == 2:
            T[0, 0] = np.nan  # non-finite pose -> skipped
        lines.append(" ".join(f"{v:.12f}" for v in T.reshape(-1)))
        if i != 4:  # frame 4: missing colour image -> skipped
            cv2.imwrite(str(root / "color" / f"{i:06d}.png"), cv2.cvtColor(image(i), cv2.COLOR_RGB2BGR))
        if i != 5:  # frame 5: no depth -> kept without depth
            cv2.imwrite(str(root / "depth" / f"{i:06d}.png"), depth_mm(i)[::2, ::2])  # half-resolution depth
    (root / "poses.txt").write_text("\n".join(lines) + "\n")
    (root / "meta.json").write_text(json.dumps({"depth_scale": 1000.0, "depth_invalid": [0, 65535], "fps": 20.0}))
    return root


def test_g2sr_layout(g2sr_folder, tmp_path, capsys):
    out = tmp_path / "bag"
    assert main([str(g2sr_folder), str(out)]) == 0
    text = capsys.readouterr().out
    assert "g2sr layout, 6 frames selected, 4 written" in text
    assert "skipped: missing, non-finite or non-rotation pose: 1" in text and "skipped: missing or unreadable image: 1" in text
    assert "kept without depth: 1" in text
    bag = read_bag(out)
    kept = [0, 1, 3, 5]
    t0 = int(DEFAULT_T0_S * 1e9)
    stamps = [stamp_to_ns(m.header.stamp) for _, m in bag["/camera/color/image_raw"]]
    assert stamps == [t0 + int(round(i * 1e9 / 20.0)) for i in kept]  # t0 + i/fps, gaps where frames were dropped
    assert [t for t, _ in bag["/camera/color/image_raw"]] == stamps  # log time = header stamp
    for (_, img), (_, info), (_, ps), i in zip(bag["/camera/color/image_raw"], bag["/camera/color/camera_info"], bag["/camera/pose"], kept):
        assert img.encoding == "rgb8" and img.header.frame_id == "camera_color_optical_frame"
        assert np.array_equal(decode_color(img), image(i))
        Ki, w, h = intrinsics_from_camera_info(info)
        np.testing.assert_allclose(Ki, K)
        assert (w, h) == (W, H)
        assert ps.header.frame_id == "map"
        np.testing.assert_allclose(pose_to_matrix(ps), pose(i), atol=1e-9)
    assert len(bag["/camera/depth/image_raw"]) == 3
    d = decode_depth(bag["/camera/depth/image_raw"][1][1])
    assert d.shape == (H, W)  # resized (nearest) to the colour size
    assert np.isnan(d[0, 0])  # raw 0 is invalid
    ref = depth_mm(1)[::2, ::2].repeat(2, 0).repeat(2, 1) / 1000.0
    assert np.abs(d[2:, 2:] - ref[2:, 2:]).max() < 1e-6
    assert main([str(g2sr_folder), str(out)]) == 2  # existing output, no --overwrite
    assert "exists" in capsys.readouterr().err


def test_invalid_depth_value_and_options(g2sr_folder, tmp_path, capsys):
    out = tmp_path / "bag"
    rc = main([str(g2sr_folder), str(out), "--compressed", "--stride", "3", "--max-frames", "1", "--fps", "2",
               "--image-topic", "/cam/image/compressed", "--t0", "10"])
    assert rc == 0
    with BagReader(out) as r:
        topics = r.topics()
        msgs = list(r.messages())
    assert topics["/cam/image/compressed"] == "sensor_msgs/msg/CompressedImage"
    assert sum(t == "/cam/image/compressed" for t, *_ in msgs) == 1
    img = next(m for t, _, _, m in msgs if t == "/cam/image/compressed")
    assert stamp_to_ns(img.header.stamp) == 10_000_000_000
    assert np.abs(decode_color(img).astype(int) - image(0)).mean() < 6
    depth = decode_depth(next(m for t, _, _, m in msgs if t == "/camera/depth/image_raw"))
    raw = depth_mm(0)[::2, ::2].repeat(2, 0).repeat(2, 1)
    assert np.isnan(depth[raw == 65535]).all()  # meta.json depth_invalid
    assert main([str(tmp_path / "nowhere"), str(tmp_path / "x")]) == 2


TUM_SIZE = (640, 480)  # the TUM sequences' size, which their built-in intrinsics are for


def tum_size(a):
    return cv2.resize(a, TUM_SIZE, interpolation=cv2.INTER_NEAREST)


@pytest.fixture
def tum_folder(tmp_path):
    root = tmp_path / "rgbd_dataset_freiburg2_desk"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_lines, depth_lines, gt_lines = ["# color images"], ["# depth maps"], ["# timestamp tx ty tz qx qy qz qw"]
    for i in range(4):
        t = 100.0 + i / 30.0
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), cv2.cvtColor(tum_size(image(i)), cv2.COLOR_RGB2BGR))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        cv2.imwrite(str(root / "depth" / f"{t + 0.004:.6f}.png"), tum_size((depth_mm(i).astype(np.uint32) * 5 % 65535).astype(np.uint16)))
        depth_lines.append(f"{t + 0.004:.6f} depth/{t + 0.004:.6f}.png")
        if i != 3:  # frame 3 has no ground truth within 20 ms -> skipped
            T = pose(i)
            q = rotmat_to_quat_xyzw(T[:3, :3])
            gt_lines.append(f"{t + 0.003:.4f} " + " ".join(f"{v:.9f}" for v in [*T[:3, 3], *q]))
    gt_lines.append(f"{100.0 + 3 / 30 + 0.5:.4f} 0 0 0 0 0 0 1")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    return root


def test_tum_layout(tum_folder, tmp_path, capsys):
    out = tmp_path / "tum_bag"
    assert main([str(tum_folder), str(out), "--layout", "tum"]) == 0
    text = capsys.readouterr().out
    assert "tum layout, 4 frames selected, 3 written" in text and "skipped: missing, non-finite or non-rotation pose: 1" in text
    bag = read_bag(out)
    fx, fy, cx, cy = TUM_INTRINSICS["freiburg2"]
    Ki, w, h = intrinsics_from_camera_info(bag["/camera/color/camera_info"][0][1])
    np.testing.assert_allclose(Ki, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    for (_, ps), i in zip(bag["/camera/pose"], range(3)):
        np.testing.assert_allclose(pose_to_matrix(ps), pose(i), atol=1e-6)
    d = decode_depth(bag["/camera/depth/image_raw"][1][1])
    raw = tum_size((depth_mm(1).astype(np.uint32) * 5 % 65535).astype(np.uint16))
    ok = raw > 0
    np.testing.assert_allclose(d[ok], raw[ok] / 5000.0, atol=5e-4)  # TUM depth scale 5000, stored as mm
    assert main([str(tum_folder), str(tmp_path / "b2"), "--intrinsics", "100,101,15,11"]) == 0
    Ki, _, _ = intrinsics_from_camera_info(read_bag(tmp_path / "b2")["/camera/color/camera_info"][0][1])
    np.testing.assert_allclose(Ki, [[100, 0, 15], [0, 101, 11], [0, 0, 1]])
    with pytest.raises(SystemExit):
        main([str(tum_folder), str(tmp_path / "b3"), "--intrinsics", "1,2,3"])
    with pytest.raises(SystemExit):  # finite, positive, and no camera's
        main([str(tum_folder), str(tmp_path / "b3"), "--intrinsics", "1e300,1e300,15,11"])
    assert "beyond 1e+07 px" in capsys.readouterr().err and not (tmp_path / "b3").exists()


def stand_in_frames(n=3):
    return [BagFrame(image(i), depth_mm(i).astype(np.float32) / 1000, K, pose(i), 5_000_000_000 + i * 100_000_000) for i in range(n)]


def test_write_frames_to_bag(tmp_path):
    frames = stand_in_frames()
    frames[1].depth = None
    counts = write_frames_to_bag(frames, tmp_path / "b")
    assert counts == {TOPICS[0]: 3, TOPICS[1]: 3, TOPICS[2]: 3, TOPICS[3]: 2}
    bag = read_bag(tmp_path / "b")
    assert [t for t, _ in bag[TOPICS[0]]] == [f.stamp_ns for f in frames]
    dep = bag[TOPICS[3]][0][1]
    assert dep.encoding == "16UC1"
    np.testing.assert_allclose(decode_depth(dep)[2:, 2:], frames[0].depth[2:, 2:], atol=1e-6)
    write_frames_to_bag(frames, tmp_path / "c", compressed=True)
    assert read_bag(tmp_path / "c")[TOPICS[0]][0][1].format.startswith("rgb8; jpeg")


def test_write_demo_bag_through_the_generator_api(tmp_path, monkeypatch):
    calls = []

    def make_sequence(num_frames=60, width=512, height=384, fps=10.0, seed=0):
        calls.append((num_frames, width, height, fps, seed))
        return [types.SimpleNamespace(rgb=torch.from_numpy(f.rgb), depth=torch.from_numpy(f.depth), K=torch.from_numpy(f.K),
                                      T_world_cam=torch.from_numpy(f.T_world_cam), stamp_ns=f.stamp_ns)
                for f in stand_in_frames(num_frames)]

    fake = types.ModuleType("g2sr_core.synthetic")
    fake.make_sequence = make_sequence
    monkeypatch.setitem(sys.modules, "g2sr_core.synthetic", fake)
    assert demo_main([str(tmp_path / "demo"), "--frames", "2", "--width", "32", "--height", "24", "--seed", "3"]) == 0
    assert calls == [(2, 32, 24, 10.0, 3)]
    demo = read_bag(tmp_path / "demo")
    assert len(demo[TOPICS[0]]) == 2 and demo[TOPICS[0]][0][1].format.startswith("rgb8; jpeg")  # the demo stores JPEG colour
    assert demo_main([str(tmp_path / "raw"), "--frames", "1", "--width", "32", "--height", "24", "--raw"]) == 0
    assert read_bag(tmp_path / "raw")[TOPICS[0]][0][1].encoding == "rgb8"
    assert demo_main([str(tmp_path / "demo"), "--frames", "2"]) == 2  # exists
    with pytest.raises(ValueError, match="frames"):
        write_demo_bag(tmp_path / "x", frames=0)


@pytest.mark.skipif(importlib.util.find_spec("g2sr_core.synthetic") is None, reason="g2sr_core.synthetic not available yet")
def test_real_demo_bag_is_deterministic(tmp_path):
    a, b = write_demo_bag(tmp_path / "a", frames=2, width=64, height=48), write_demo_bag(tmp_path / "b", frames=2, width=64, height=48)
    ba, bb = read_bag(a), read_bag(b)
    for topic in TOPICS:
        assert len(ba[topic]) == 2
    for (ta, ma), (tb, mb) in zip(ba[TOPICS[0]], bb[TOPICS[0]]):
        assert ta == tb and np.array_equal(decode_color(ma), decode_color(mb))
    d = decode_depth(ba[TOPICS[3]][0][1])
    assert d.shape == (48, 64) and np.isfinite(d).mean() > 0.5


def test_unregistered_depth_is_resampled_into_the_colour_camera(g2sr_folder, tmp_path):
    # The fixture's depth is half resolution: its own camera. The colour camera has a different focal
    # length and the same optical centre, so colour pixel u_c sees depth pixel cx_d + (u_c - cx_c) fx_d / fx_c.
    Kd = (15.0, 15.5, 7.5, 5.5)
    Kc = (27.0, 27.9, 15.5, 11.5)
    out = tmp_path / "reg"
    assert main([str(g2sr_folder), str(out), "--intrinsics", ",".join(map(str, Kc)),
                 "--depth-intrinsics", ",".join(map(str, Kd))]) == 0
    bag = read_bag(out)
    Ki, _, _ = intrinsics_from_camera_info(bag["/camera/color/camera_info"][0][1])
    assert Ki[0, 0] == pytest.approx(27.0)
    depth = decode_depth(bag["/camera/depth/image_raw"][0][1])
    assert depth.shape == (H, W)
    raw = depth_mm(0)[::2, ::2].astype(np.float32) / 1000.0
    v_d = int(round(5.5 + (12 - 11.5) * 15.5 / 27.9))
    for u_c in (5, 15, 25):
        u_d = int(round(7.5 + (u_c - 15.5) * 15.0 / 27.0))
        assert depth[12, u_c] == pytest.approx(raw[v_d, u_d], abs=1e-6)


def _plain_folder(root, color_bgr, depth_raw, T, K_file):
    (root / "color").mkdir(parents=True)
    (root / "depth").mkdir()
    np.savetxt(root / "intrinsics.txt", K_file)
    cv2.imwrite(str(root / "color" / "000000.png"), color_bgr)
    cv2.imwrite(str(root / "depth" / "000000.png"), depth_raw)
    (root / "poses.txt").write_text(" ".join(f"{v:.12f}" for v in T.reshape(-1)) + "\n")
    (root / "meta.json").write_text(json.dumps({"depth_scale": 1000.0, "depth_invalid": [0, 65535], "fps": 30.0}))
    return root


def test_distortion_is_removed_from_the_colour_images(tmp_path):
    # A bright dot at a known pinhole position, imaged through barrel distortion: the bag's colour image
    # (after --distortion) has the dot back at the pinhole position, while the raw image has it elsewhere.
    w, h, Kp = 160, 120, np.array([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])
    dist = np.array([-0.3, 0.1, 0.002, -0.001])
    u0, v0 = 140.0, 100.0  # near the corner, where distortion moves pixels most
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)

    def dot_at(uu, vv):  # Gaussian dot centred on the pinhole point (u0, v0), evaluated at pinhole coordinates
        return 255.0 * np.exp(-((uu - u0) ** 2 + (vv - v0) ** 2) / (2 * 1.5 ** 2))

    # distorted image: each distorted pixel looks at the pinhole point that distorts onto it
    und = cv2.undistortPoints(np.stack([xx.ravel(), yy.ravel()], 1)[:, None], Kp, dist, P=Kp)[:, 0]
    raw = dot_at(und[:, 0], und[:, 1]).reshape(h, w)
    bgr = np.repeat(np.clip(raw, 0, 255).astype(np.uint8)[..., None], 3, 2)

    def centroid(img):
        g = img.astype(np.float64)
        g = np.where(g > 20, g, 0)
        return (g * xx).sum() / g.sum(), (g * yy).sum() / g.sum()

    assert np.hypot(*np.subtract(centroid(bgr[..., 0]), (u0, v0))) > 4  # the distortion really moves the dot (about 4.7 px)
    root = _plain_folder(tmp_path / "seq", bgr, np.full((h, w), 1500, np.uint16), np.eye(4), Kp)
    out = tmp_path / "bag"
    assert main([str(root), str(out), "--distortion=" + ",".join(map(str, dist))]) == 0
    img = decode_color(read_bag(out)["/camera/color/image_raw"][0][1])
    assert np.hypot(*np.subtract(centroid(img[..., 0]), (u0, v0))) < 0.3
    Ki, _, _ = intrinsics_from_camera_info(read_bag(out)["/camera/color/camera_info"][0][1])
    np.testing.assert_allclose(Ki, Kp)  # pinhole model, unchanged
    with pytest.raises(SystemExit):
        main([str(root), str(tmp_path / "b2"), "--distortion", "0.1,0.2"])


def test_depth_extrinsic_offsets_the_resampled_depth_and_the_pose(tmp_path):
    # Depth camera sees a wall at 1 m with a 2x2 patch 10 cm in front of it. The colour camera sits 20 cm to
    # the depth camera's left (X_colour = X_depth + (0.2, 0, 0)): with f = 30 px, wall pixels shift 6 px
    # right and the patch (at 0.9 m) shifts 6.67 px; the written pose is the colour camera's.
    f, w, h = 30.0, 40, 24
    Kd = np.array([[f, 0, 19.5], [0, f, 11.5], [0, 0, 1]])
    raw = np.full((h, w), 1000, np.uint16)
    raw[11:13, 10:12] = 900
    raw[0, :] = 65535  # invalid row: must not be projected
    T_wd = pose(1)
    root = _plain_folder(tmp_path / "seq", np.zeros((h, w, 3), np.uint8), raw, T_wd, Kd)
    out = tmp_path / "bag"
    assert main([str(root), str(out), "--depth-extrinsic", "0.2,0,0"]) == 0
    bag = read_bag(out)
    d = decode_depth(bag["/camera/depth/image_raw"][0][1])
    assert d.shape == (h, w)
    # patch pixel u_d in {10, 11} lands at u_d + 30 * 0.2 / 0.9 = u_d + 6.67 -> columns 17, 18
    np.testing.assert_allclose(d[11:13, 17:19], 0.9, atol=1e-6)
    assert np.all(d[11:13, 10:12] != pytest.approx(0.9))  # not where the depth camera saw it
    np.testing.assert_allclose(d[5, 6 + 3], 1.0, atol=1e-6)  # wall pixel u_d = 3 -> u_c = 9
    assert np.isnan(d[:, :6]).all()  # nothing from the depth camera lands in the first 6 colour columns
    T_cd = np.eye(4)
    T_cd[0, 3] = 0.2
    np.testing.assert_allclose(pose_to_matrix(bag["/camera/pose"][0][1]), T_wd @ np.linalg.inv(T_cd), atol=1e-9)
    # the rotation-vector form with zero rotation is the same transform
    assert main([str(root), str(tmp_path / "b6"), "--depth-extrinsic", "0.2,0,0,0,0,0"]) == 0
    np.testing.assert_array_equal(decode_depth(read_bag(tmp_path / "b6")["/camera/depth/image_raw"][0][1]), d)
    with pytest.raises(SystemExit):
        main([str(root), str(tmp_path / "b3"), "--depth-extrinsic", "0.2,0"])


def test_color_poses_replace_the_folders_poses_and_are_written_as_given(g2sr_folder, tmp_path, capsys):
    poses = [pose(i + 10) for i in range(6)]
    lines = [" ".join(f"{v:.12f}" for v in T.reshape(-1)) for T in poses]
    lines[3] = " ".join(["nan"] * 16)  # a frame the refinement could not pose: skipped and counted
    (tmp_path / "refined.txt").write_text("\n".join(lines) + "\n")
    out = tmp_path / "bag"
    assert main([str(g2sr_folder), str(out), "--color-poses", str(tmp_path / "refined.txt"), "--depth-extrinsic", "0.01,0,0"]) == 0
    written = [pose_to_matrix(m) for _, m in read_bag(out)["/camera/pose"]]
    # frames 2 (the folder's NaN pose is replaced), 3 (NaN here) and 4 (no image): kept 0, 1, 2, 5
    assert len(written) == 4
    for T, i in zip(written, [0, 1, 2, 5]):
        np.testing.assert_allclose(T, poses[i], atol=1e-9)  # not moved by the depth extrinsic
    assert "non-rotation pose: 1" in capsys.readouterr().out
    (tmp_path / "short.txt").write_text("\n".join(lines[:4]) + "\n")
    assert main([str(g2sr_folder), str(tmp_path / "b2"), "--color-poses", str(tmp_path / "short.txt")]) == 2
    assert "4 poses for 6 source frames" in capsys.readouterr().err


def test_depth_extrinsic_with_a_coarser_depth_camera_fills_the_sampling_holes(g2sr_folder, tmp_path):
    # Half-resolution depth projected into the full-resolution colour camera through a small offset:
    # the splatting leaves a regular pattern of single empty pixels, which are filled; values stay the
    # fixture's (depth varies along u only, 10 mm per full-resolution column).
    out = tmp_path / "reg"
    assert main([str(g2sr_folder), str(out), "--intrinsics", "30,31,15.5,11.5", "--depth-intrinsics", "15,15.5,7.6,5.6",
                 "--depth-extrinsic", "0.001,0,0"]) == 0
    d = decode_depth(read_bag(out)["/camera/depth/image_raw"][0][1])
    inner = d[3:-3, 3:-3]
    assert np.isfinite(inner).mean() > 0.97
    raw = depth_mm(0)[::2, ::2].astype(np.float64) / 1000.0
    assert np.nanmin(inner) >= raw[raw > 0].min() - 1e-6 and np.nanmax(inner) <= raw[raw < 65].max() + 1e-6
    # with a zero offset the rigid path agrees with the shared-optical-centre resampling
    args = [str(g2sr_folder), "--intrinsics", "30,31,15.5,11.5", "--depth-intrinsics", "15,15.5,7.4,5.4"]
    assert main([args[0], str(tmp_path / "affine"), *args[1:]]) == 0
    assert main([args[0], str(tmp_path / "rigid0"), *args[1:], "--depth-extrinsic", "0,0,0"]) == 0
    a = decode_depth(read_bag(tmp_path / "affine")["/camera/depth/image_raw"][0][1])[2:-2, 2:-2]
    b = decode_depth(read_bag(tmp_path / "rigid0")["/camera/depth/image_raw"][0][1])[2:-2, 2:-2]
    both = np.isfinite(a) & np.isfinite(b)
    assert both.mean() > 0.95 and np.abs(a[both] - b[both]).max() < 1e-6


def test_a_bad_image_topic_is_refused_before_any_work(g2sr_folder, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main([str(g2sr_folder), str(tmp_path / "bag"), "--image-topic", "camera/image"])
    assert "not a fully qualified ROS 2 name" in capsys.readouterr().err and not (tmp_path / "bag").exists()


@pytest.mark.parametrize("quality", ["0", "-5", "101"])
def test_a_jpeg_quality_outside_1_to_100_is_refused_before_any_work(g2sr_folder, tmp_path, capsys, quality):
    with pytest.raises(SystemExit):
        main([str(g2sr_folder), str(tmp_path / "bag"), "--compressed", "--jpeg-quality", quality])
    assert "--jpeg-quality" in capsys.readouterr().err and not (tmp_path / "bag").exists()


def test_a_failed_run_leaves_the_bag_at_out_as_it_was(g2sr_folder, tmp_path, capsys, monkeypatch):
    out = tmp_path / "bag"
    assert main([str(g2sr_folder), str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    encoded = []

    def full_disk_at_the_second_frame(*args, **kwargs):
        encoded.append(1)
        if len(encoded) == 2:
            raise OSError(28, "No space left on device")
        return real_encoder(*args, **kwargs)

    real_encoder = demo_bag.color_to_compressed_msg
    monkeypatch.setattr(demo_bag, "color_to_compressed_msg", full_disk_at_the_second_frame)
    assert main([str(g2sr_folder), str(out), "--overwrite", "--compressed"]) == 2  # fails after the bag was started
    assert "No space left on device" in capsys.readouterr().err and len(encoded) == 2
    monkeypatch.undo()
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    (g2sr_folder / "poses.txt").write_text("nan " * 16 + "\n")  # no usable pose: nothing to write
    assert main([str(g2sr_folder), str(out), "--overwrite"]) == 1
    assert "left as it was" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag", "seq"]  # no staging folder left behind
    assert main([str(g2sr_folder), str(tmp_path / "nothing")]) == 1 and not (tmp_path / "nothing").exists()


@pytest.mark.parametrize("flag", ["--intrinsics", "--depth-intrinsics"])
@pytest.mark.parametrize("value", ["nan,525,320,240", "525,525,inf,240", "0,525,320,240", "525,525,320"])
def test_intrinsics_flags_refuse_what_is_no_camera(g2sr_folder, tmp_path, capsys, flag, value):
    with pytest.raises(SystemExit) as exit_info:
        main([str(g2sr_folder), str(tmp_path / "bag"), f"{flag}={value}"])
    assert exit_info.value.code == 2 and "finite, with positive focal lengths" in capsys.readouterr().err
    assert not (tmp_path / "bag").exists()


@pytest.mark.parametrize("change, args, message", [
    (None, ["--t0", "-1"], "--t0 must be"),
    # a depth camera whose principal point lies outside its images: every depth pixel was lost, silently
    (None, ["--depth-intrinsics=30,31,1000,1000"], "the depth camera's K puts the principal point"),
    (None, ["--fps", "inf"], "--fps (or the source fps / --stride) must be in"),
    (None, ["--fps", "1e12"], "must be in 0.001..1e+06"),  # every frame had one stamp
    (None, ["--fps", "1e-300"], "must be in 0.001..1e+06"),  # a traceback (OverflowError)
    ({"meta.json": json.dumps({"fps": 1e-300})}, [], "must be in 0.001..1e+06"),
    (None, ["--t0", "1e300"], "--t0 must be a time since the epoch"),
    (None, ["--t0", "2147483646", "--fps", "1"], "the last frame's stamp would be"),
    # a header line shifted every pose by one frame, silently
    ({"poses.txt": "frame pose matrix\n"}, [], "not a pose line"),
    ({"poses.txt": "1 0 0 0\n"}, [], "expected 16 numbers"),
    ({"meta.json": "[]"}, [], "expected a JSON object"),
    ({"meta.json": "{width: 4"}, [], "meta.json: not valid JSON"),
    ({"meta.json": json.dumps({"width": 32.9, "height": 24})}, [], "must be whole numbers"),
    ({"meta.json": json.dumps({"depth_scale": 0})}, [], "depth_scale must be a positive number"),
    ({"meta.json": json.dumps({"depth_invalid": {}})}, [], "depth_invalid must be an integer or a list"),
    ({"intrinsics.txt": "0 0 0\n0 0 0\n0 0 0\n"}, [], "not a pinhole camera matrix"),
    # a matrix the bag readers would refuse is refused when the bag is made (skew below the diagonal)
    ({"intrinsics.txt": "500 0 320\n0.5 500 240\n0 0 1\n"}, [], "upper-triangular"),
])
def test_inputs_that_would_make_garbage_are_refused(g2sr_folder, tmp_path, capsys, change, args, message):
    for name, text in (change or {}).items():
        if name == "poses.txt":  # a line put before the poses
            text += (g2sr_folder / name).read_text()
        (g2sr_folder / name).write_text(text)
    assert main([str(g2sr_folder), str(tmp_path / "bag"), *args]) == 2
    assert message in capsys.readouterr().err and not (tmp_path / "bag").exists()


@pytest.mark.parametrize("first_line", [
    "# 4x4 camera-to-world\n",  # a comment: no frame, so no shift
    "nan\n",  # a frame without a pose: frame 0 is skipped, image i keeps line i's pose
])
def test_poses_txt_comments_and_poseless_frames_are_accepted(g2sr_folder, tmp_path, first_line):
    (g2sr_folder / "poses.txt").write_text(first_line + (g2sr_folder / "poses.txt").read_text())
    assert main([str(g2sr_folder), str(tmp_path / "bag")]) == 0
    np.testing.assert_allclose(pose_to_matrix(read_bag(tmp_path / "bag")["/camera/pose"][0][1]), pose(0), atol=1e-9)


def test_colour_images_of_another_size_and_images_without_a_pose_are_counted(g2sr_folder, tmp_path, capsys):
    cv2.imwrite(str(g2sr_folder / "color" / "000003.png"), np.zeros((H + 1, W, 3), np.uint8))  # another size
    cv2.imwrite(str(g2sr_folder / "color" / "000006.png"), np.zeros((H, W, 3), np.uint8))  # beyond poses.txt
    assert main([str(g2sr_folder), str(tmp_path / "bag")]) == 0
    text = capsys.readouterr().out
    assert f"skipped: colour image not {W}x{H} like the first: 1" in text
    assert "skipped: colour image without a line in poses.txt: 1" in text
    assert len(read_bag(tmp_path / "bag")["/camera/color/image_raw"]) == 3  # frames 0, 1, 5 (2: pose, 3: size, 4: no image)


def test_tum_lists_are_read_in_time_order_and_a_short_line_names_its_place(tum_folder, tmp_path, capsys):
    lines = (tum_folder / "rgb.txt").read_text().splitlines()
    (tum_folder / "rgb.txt").write_text("\n".join([lines[0], *reversed(lines[1:])]) + "\n")  # shuffled
    assert main([str(tum_folder), str(tmp_path / "bag")]) == 0
    poses = [pose_to_matrix(m) for _, m in read_bag(tmp_path / "bag")["/camera/pose"]]
    for T, i in zip(poses, range(3)):  # written in time order, whatever the list's order
        np.testing.assert_allclose(T, pose(i), atol=1e-6)
    (tum_folder / "depth.txt").write_text("# depth maps\n100.004000\n")
    assert main([str(tum_folder), str(tmp_path / "bag2")]) == 2
    assert f"{tum_folder / 'depth.txt'}:2: expected a timestamp and 1 more column(s)" in capsys.readouterr().err


def test_images_of_another_size_than_meta_json_says_are_not_given_its_intrinsics(g2sr_folder, tmp_path, capsys):
    meta = json.loads((g2sr_folder / "meta.json").read_text())
    (g2sr_folder / "meta.json").write_text(json.dumps({**meta, "width": 2 * W, "height": 2 * H}))  # the images are W x H
    assert main([str(g2sr_folder), str(tmp_path / "bag")]) == 1
    assert f"skipped: colour image not {2 * W}x{2 * H} as meta.json says: 4" in capsys.readouterr().out
    assert not (tmp_path / "bag").exists()
    (g2sr_folder / "meta.json").write_text(json.dumps({**meta, "width": W, "height": H}))
    assert main([str(g2sr_folder), str(tmp_path / "bag")]) == 0
    # intrinsics of a camera twice the size: the principal point lies outside the images
    assert main([str(g2sr_folder), str(tmp_path / "big"), "--intrinsics", f"60,62,{2 * W - 1},{2 * H - 1}"]) == 2
    assert "principal point" in capsys.readouterr().err and not (tmp_path / "big").exists()
    (g2sr_folder / "meta.json").write_text(json.dumps(meta))  # no size in meta.json: the first image's
    assert main([str(g2sr_folder), str(tmp_path / "big2"), "--intrinsics", f"60,62,{2 * W - 1},{2 * H - 1}"]) == 2
    assert "principal point" in capsys.readouterr().err


def test_a_cut_short_colour_jpeg_is_skipped_not_written_half_grey(tmp_path, capsys):
    root = tmp_path / "seq"
    (root / "color").mkdir(parents=True)
    w, h = 192, 144  # large enough that the cut falls in the scan data, where cv2.imread fills the rest in grey
    np.savetxt(root / "intrinsics.txt", np.array([[150.0, 0, 95.5], [0, 150.0, 71.5], [0, 0, 1]]))
    (root / "poses.txt").write_text("".join(" ".join(f"{v:.12f}" for v in pose(i).reshape(-1)) + "\n" for i in range(3)))
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(root / "color" / f"{i:06d}.jpg"), rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
                    [cv2.IMWRITE_JPEG_QUALITY, 95])
    cut = root / "color" / "000001.jpg"
    cut.write_bytes(cut.read_bytes()[: cut.stat().st_size // 2])  # an interrupted copy
    assert cv2.imread(str(cut)) is not None  # what the converter read before: half a picture, no error
    assert main([str(root), str(tmp_path / "bag")]) == 0
    text = capsys.readouterr().out
    assert "3 frames selected, 2 written" in text and "skipped: missing or unreadable image: 1" in text
    assert len(read_bag(tmp_path / "bag")["/camera/color/image_raw"]) == 2
