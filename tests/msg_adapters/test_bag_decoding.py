"""Every decoder on rclpy messages AND on the rosbags-deserialised copy of the same message."""
import numpy as np
import torch

from g2sr_core.geometry import rotmat_to_quat, so3_exp
from g2sr_core.types import Surfels
from msg_adapters import (
    camera_info_msg, color_to_compressed_msg, color_to_image_msg, decode_color, decode_depth, depth_to_image_msg,
    intrinsics_from_camera_info, matrix_to_odometry, matrix_to_pose_stamped, pointcloud2_to_surfels, pose_to_matrix,
    stamp_to_ns, surfels_to_pointcloud2,
)

RGB = np.random.default_rng(3).integers(0, 256, (12, 10, 3), dtype=np.uint8)
T = np.eye(4)
T[:3, :3] = so3_exp(torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64)).numpy()
T[:3, 3] = [1.0, -2.0, 0.5]
STAMP = 1_700_000_001_250_000_000


def test_images(via_bag):
    for msg in (color_to_image_msg(RGB, STAMP, "cam"), color_to_image_msg(RGB, STAMP, "cam", "bgr8"),
                color_to_compressed_msg(RGB, STAMP, "cam", "png")):
        bagged = via_bag(msg)
        assert stamp_to_ns(bagged.header.stamp) == STAMP and bagged.header.frame_id == "cam"
        assert np.array_equal(decode_color(msg), RGB)
        assert np.array_equal(decode_color(bagged), RGB)
    jpg = color_to_compressed_msg(RGB, STAMP, "cam", "jpeg")
    assert np.array_equal(decode_color(via_bag(jpg)), decode_color(jpg))


def test_depth(via_bag):
    d = np.random.default_rng(4).uniform(0.5, 5.0, (8, 9)).astype(np.float32)
    d[2, 3] = np.nan
    for enc in ("32FC1", "16UC1"):
        msg = depth_to_image_msg(d, STAMP, "cam", enc)
        np.testing.assert_array_equal(decode_depth(via_bag(msg)), decode_depth(msg))
        assert np.isnan(decode_depth(msg)[2, 3])


def test_camera_info(via_bag):
    K = np.array([[400.0, 0, 200.5], [0, 401.0, 150.25], [0, 0, 1]])
    msg = camera_info_msg(K, 400, 300, STAMP, "cam")
    for m in (msg, via_bag(msg)):
        K2, w, h = intrinsics_from_camera_info(m)
        np.testing.assert_array_equal(K2, K)
        assert (w, h) == (400, 300)


def test_poses(via_bag):
    for msg in (matrix_to_pose_stamped(T, STAMP, "map"), matrix_to_odometry(T, STAMP, "map", "base")):
        for m in (msg, via_bag(msg)):
            np.testing.assert_allclose(pose_to_matrix(m), T, atol=1e-12)
            assert stamp_to_ns(m.header.stamp) == STAMP


def test_splat_cloud(via_bag):
    g = torch.Generator().manual_seed(0)
    s = Surfels(torch.randn(20, 3, generator=g), rotmat_to_quat(so3_exp(torch.randn(20, 3, generator=g))),
                torch.rand(20, 2, generator=g) * 0.1 + 0.01, torch.rand(20, 3, generator=g), torch.rand(20, generator=g) * 0.9 + 0.05)
    msg = surfels_to_pointcloud2(s, STAMP, "map")
    a, b = pointcloud2_to_surfels(msg), pointcloud2_to_surfels(via_bag(msg))
    for name in ("means", "quats", "scales", "colors", "opacities"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=0, atol=0)
    torch.testing.assert_close(a.means, s.means, rtol=1e-6, atol=1e-6)
