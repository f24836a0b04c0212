"""sensor_msgs/CameraInfo <-> (K, width, height).

We assume rectified input: a non-zero distortion vector is accepted and ignored, so feed images from
image_proc's rectify node when the camera distorts. The camera of a rectified image is P's left 3x3
(CameraInfo.msg; what image_geometry projects with), not K, which is the raw image's: P is used
whenever it is set, K only where P is all zeros.
"""
from __future__ import annotations

import numpy as np
from sensor_msgs.msg import CameraInfo

from g2sr_core.types import intrinsics_range_problem, skew_problem
from msg_adapters.errors import MessageDecodeError
from msg_adapters.time import make_header


def _field(msg, *names):
    for name in names:  # ROS 2 spells it k/d/p, ROS 1 (and some converters) K/D/P
        if hasattr(msg, name):
            return getattr(msg, name)
    raise MessageDecodeError(f"CameraInfo: no field {'/'.join(names)}")


def pinhole_problem(K: np.ndarray, width: int | None = None, height: int | None = None) -> str | None:
    """What makes K [3, 3] no pinhole camera matrix (finite, fx and fy > 0, zero below the diagonal,
    K[2, 2] = 1, no skew beyond MAX_SKEW_RATIO fx, nothing beyond MAX_INTRINSIC_PX) or, given the image size, none of that image (the principal point outside it: the
    intrinsics of another resolution, e.g. a binned driver's), or None. One check for what is read
    (CameraInfo) and what is written (g2sr-make-bag)."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        return f"is not a 3x3 matrix (shape {K.shape})"
    if not np.all(np.isfinite(K)):
        return f"is not finite: {K.reshape(-1).tolist()}"
    if not np.any(K):
        return "is all zeros (uncalibrated camera)"
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        return f"has non-positive focal lengths fx={K[0, 0]}, fy={K[1, 1]}"
    if abs(K[2, 2] - 1.0) > 1e-6 or np.any(K[2, :2] != 0) or K[1, 0] != 0:
        return f"is not an upper-triangular pinhole matrix with k[8] = 1: {K.reshape(-1).tolist()}"
    skew = skew_problem(float(K[0, 0]), float(K[0, 1]))
    if skew is not None:
        return f"has {skew}"
    beyond = intrinsics_range_problem(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    if beyond is not None:
        return f"has {beyond}"
    if width is not None and height is not None and not (0 <= K[0, 2] <= width and 0 <= K[1, 2] <= height):
        return (f"puts the principal point ({K[0, 2]:g}, {K[1, 2]:g}) outside the {width}x{height} image: "
                "the intrinsics are for another image size")
    return None


def intrinsics_from_camera_info(msg) -> tuple[np.ndarray, int, int]:
    """CameraInfo -> (K [3, 3] float64, width, height)."""
    width, height = int(msg.width), int(msg.height)
    if width <= 0 or height <= 0:
        raise MessageDecodeError(f"CameraInfo: image size {width}x{height} is empty")
    p = next((getattr(msg, n) for n in ("p", "P") if hasattr(msg, n)), None)
    if p is not None and np.any(np.asarray(p, dtype=np.float64)):
        P = np.asarray(p, dtype=np.float64).reshape(-1)
        if P.size != 12:
            raise MessageDecodeError(f"CameraInfo.p has {P.size} values, expected 12")
        K, name = P.reshape(3, 4)[:, :3], "CameraInfo.p"
    else:
        k = np.asarray(_field(msg, "k", "K"), dtype=np.float64).reshape(-1)
        if k.size != 9:
            raise MessageDecodeError(f"CameraInfo.k has {k.size} values, expected 9")
        K, name = k.reshape(3, 3), "CameraInfo.k"
    problem = pinhole_problem(K, width, height)
    if problem is not None:
        raise MessageDecodeError(f"{name} {problem}")
    return K.copy(), width, height


def camera_info_msg(K: np.ndarray, width: int, height: int, stamp_ns: int, frame_id: str) -> CameraInfo:
    """Rectified pinhole CameraInfo: plumb_bob with zero D, R = I, P = [K | 0]."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"camera_info_msg: K must be a finite 3x3 matrix, got shape {K.shape}")
    P = np.zeros((3, 4))
    P[:, :3] = K
    return CameraInfo(
        header=make_header(stamp_ns, frame_id), width=int(width), height=int(height),
        distortion_model="plumb_bob", d=[0.0] * 5, k=K.reshape(-1), r=np.eye(3).reshape(-1), p=P.reshape(-1),
    )
