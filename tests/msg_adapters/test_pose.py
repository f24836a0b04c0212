import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped

from g2sr_core.geometry import so3_exp
from msg_adapters.errors import MessageDecodeError
from msg_adapters.pose import matrix_to_odometry, matrix_to_pose_stamped, pose_to_matrix, rotmat_to_quat_xyzw


def random_pose(seed):
    g = torch.Generator().manual_seed(seed)
    T = np.eye(4)
    T[:3, :3] = so3_exp(torch.randn(3, generator=g, dtype=torch.float64) * 2).numpy()
    T[:3, 3] = torch.randn(3, generator=g, dtype=torch.float64).numpy()
    return T


@pytest.mark.parametrize("seed", range(6))
def test_pose_stamped_and_odometry_round_trip(seed):
    T = random_pose(seed)
    ps = matrix_to_pose_stamped(T, 5, "map")
    assert ps.header.frame_id == "map" and ps.pose.orientation.w >= 0
    np.testing.assert_allclose(pose_to_matrix(ps), T, atol=1e-12)
    odom = matrix_to_odometry(T, 5, "map", "camera_color_optical_frame")
    assert odom.child_frame_id == "camera_color_optical_frame"
    np.testing.assert_allclose(pose_to_matrix(odom), T, atol=1e-12)


def test_half_turns_use_the_stable_branch():
    for axis in np.eye(3):
        R = so3_exp(torch.tensor(axis * math.pi, dtype=torch.float64)).numpy()
        q = rotmat_to_quat_xyzw(R)
        np.testing.assert_allclose(np.abs(q[:3]), axis, atol=1e-12)


def test_other_pose_messages():
    T = random_pose(11)
    ps = matrix_to_pose_stamped(T, 0, "map")
    pwc = PoseWithCovarianceStamped()
    pwc.pose.pose = ps.pose
    np.testing.assert_allclose(pose_to_matrix(pwc), T, atol=1e-12)
    np.testing.assert_allclose(pose_to_matrix(ps.pose), T, atol=1e-12)
    tf = TransformStamped()
    tf.transform.translation.x, tf.transform.translation.y, tf.transform.translation.z = T[:3, 3]
    o = ps.pose.orientation
    tf.transform.rotation.x, tf.transform.rotation.y, tf.transform.rotation.z, tf.transform.rotation.w = o.x, o.y, o.z, o.w
    np.testing.assert_allclose(pose_to_matrix(tf), T, atol=1e-12)


def _pose(q, p=(0.0, 0.0, 0.0)):
    return SimpleNamespace(position=SimpleNamespace(x=p[0], y=p[1], z=p[2]),
                           orientation=SimpleNamespace(x=q[0], y=q[1], z=q[2], w=q[3]))


def test_nearly_unit_quaternion_is_normalised():
    T = pose_to_matrix(_pose((0.0, 0.0, 0.0, 1.005)))
    np.testing.assert_allclose(T, np.eye(4), atol=1e-12)


@pytest.mark.parametrize(
    "q, p, match",
    [
        ((0.0, 0.0, 0.0, 0.5), (0, 0, 0), "non-unit quaternion"),
        ((0.0, 0.0, 0.0, 0.0), (0, 0, 0), "non-unit quaternion"),
        ((0.0, float("nan"), 0.0, 1.0), (0, 0, 0), "non-finite"),
        ((0.0, 0.0, 0.0, 1.0), (0, float("inf"), 0), "non-finite"),
    ],
)
def test_bad_poses_rejected(q, p, match):
    with pytest.raises(MessageDecodeError, match=match):
        pose_to_matrix(_pose(q, p))


def test_builders_reject_bad_matrices():
    with pytest.raises(ValueError, match="4x4"):
        matrix_to_pose_stamped(np.full((4, 4), np.nan), 0, "map")
    with pytest.raises(ValueError, match="rotation"):
        matrix_to_pose_stamped(np.diag([1.0, 1.0, -1.0, 1.0]), 0, "map")
    with pytest.raises(MessageDecodeError, match="no pose"):
        pose_to_matrix(SimpleNamespace(header=None))


def test_slightly_non_orthonormal_rotation_is_projected():
    T = random_pose(3)
    noisy = T.copy()
    noisy[:3, :3] *= 1.0002  # like 7-Scenes poses: |RᵀR - I| ~ 4e-4
    back = pose_to_matrix(matrix_to_pose_stamped(noisy, 0, "map"))
    np.testing.assert_allclose(back, T, atol=1e-9)
