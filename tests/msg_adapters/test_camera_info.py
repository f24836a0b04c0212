from types import SimpleNamespace

import numpy as np
import pytest

from msg_adapters.camera_info import camera_info_msg, intrinsics_from_camera_info
from msg_adapters.errors import MessageDecodeError

K = np.array([[500.0, 0.0, 319.5], [0.0, 505.0, 239.5], [0.0, 0.0, 1.0]])


def test_round_trip_and_layout():
    msg = camera_info_msg(K, 640, 480, 7, "cam")
    assert msg.distortion_model == "plumb_bob" and list(msg.d) == [0.0] * 5
    np.testing.assert_array_equal(np.asarray(msg.p).reshape(3, 4), np.hstack([K, np.zeros((3, 1))]))
    K2, w, h = intrinsics_from_camera_info(msg)
    assert (w, h) == (640, 480) and K2.dtype == np.float64
    np.testing.assert_array_equal(K2, K)


def test_distortion_is_accepted_and_ros1_spelling_works():
    msg = camera_info_msg(K, 640, 480, 0, "cam")
    msg.d = [0.1, -0.2, 0.0, 0.0, 0.01]
    np.testing.assert_array_equal(intrinsics_from_camera_info(msg)[0], K)
    ros1 = SimpleNamespace(width=640, height=480, K=list(K.reshape(-1)))
    np.testing.assert_array_equal(intrinsics_from_camera_info(ros1)[0], K)


@pytest.mark.parametrize(
    "k, size, match",
    [
        (np.zeros(9), (640, 480), "all zeros"),
        (np.r_[np.nan, K.reshape(-1)[1:]], (640, 480), "not finite"),
        (np.r_[-500.0, K.reshape(-1)[1:]], (640, 480), "non-positive"),
        (K.reshape(-1), (0, 480), "empty"),
        (K.reshape(-1)[:6], (640, 480), "expected 9"),
        (np.r_[K.reshape(-1)[:8], 2.0], (640, 480), "k\\[8\\] = 1"),
        # a K for another resolution (a binned or rescaled driver): the principal point lies outside the image
        (K.reshape(-1), (160, 120), "principal point \\(319.5, 239.5\\) outside the 160x120 image"),
        (np.r_[K.reshape(-1)[:2], -3.0, K.reshape(-1)[3:]], (640, 480), "principal point"),
        # a skewed camera: every projection here models none (0.3 px per 100 px off-centre at this skew)
        (np.r_[K.reshape(-1)[0], 1.5, K.reshape(-1)[2:]], (640, 480), "skew of 1.5 px"),
        # finite, and beyond any camera: float32 (the solver's) overflows at 3.4e38
        (np.r_[1e300, K.reshape(-1)[1:]], (640, 480), "beyond 1e\\+07 px"),
    ],
)
def test_bad_camera_info(k, size, match):
    msg = SimpleNamespace(width=size[0], height=size[1], k=k)
    with pytest.raises(MessageDecodeError, match=match):
        intrinsics_from_camera_info(msg)


def test_a_skew_within_calibration_noise_is_accepted():
    k = K.reshape(-1).copy()
    k[1] = 0.9e-3 * k[0]  # below MAX_SKEW_RATIO fx
    np.testing.assert_array_equal(intrinsics_from_camera_info(SimpleNamespace(width=640, height=480, k=k))[0], k.reshape(3, 3))


def test_a_rectified_camera_is_taken_from_p_not_k():
    """image_proc's rectified image goes with the camera's own CameraInfo: K is the raw (distorted) image's
    camera, P's left 3x3 the rectified one's. All-zero P (some drivers): K."""
    msg = camera_info_msg(K, 640, 480, 0, "cam")
    msg.d = [-0.3, 0.1, 0.0, 0.0, 0.0]
    P = np.zeros((3, 4))
    P[:, :3] = [[461.0, 0, 318.0], [0, 460.0, 242.0], [0, 0, 1]]
    msg.p = P.reshape(-1)
    np.testing.assert_array_equal(intrinsics_from_camera_info(msg)[0], P[:, :3])
    msg.p = np.zeros(12)
    np.testing.assert_array_equal(intrinsics_from_camera_info(msg)[0], K)
    bad = SimpleNamespace(width=640, height=480, k=K.reshape(-1), p=np.r_[P.reshape(-1)[:8], 0.0, 0.0, 2.0, 0.0])
    with pytest.raises(MessageDecodeError, match="CameraInfo.p is not an upper-triangular"):
        intrinsics_from_camera_info(bad)
