"""Pose-carrying messages <-> 4x4 camera-to-world matrices (ROS quaternions are x, y, z, w)."""
from __future__ import annotations

import numpy as np
from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion
from nav_msgs.msg import Odometry

from msg_adapters.errors import MessageDecodeError
from msg_adapters.time import make_header

_UNIT_TOL = 0.01


def _unwrap(msg):
    """PoseStamped/Odometry/PoseWithCovariance(Stamped)/TransformStamped -> (translation, rotation) objects."""
    obj = msg
    for _ in range(2):  # Odometry.pose.pose and PoseWithCovarianceStamped.pose.pose nest twice
        if hasattr(obj, "position") and hasattr(obj, "orientation"):
            return obj.position, obj.orientation
        if hasattr(obj, "translation") and hasattr(obj, "rotation"):
            return obj.translation, obj.rotation
        if hasattr(obj, "pose"):
            obj = obj.pose
        elif hasattr(obj, "transform"):
            obj = obj.transform
        else:
            break
    if hasattr(obj, "position") and hasattr(obj, "orientation"):
        return obj.position, obj.orientation
    raise MessageDecodeError(f"{type(msg).__name__}: no pose (position/orientation) found")


def quat_xyzw_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> [3, 3]."""
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rotmat_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """[3, 3] rotation -> unit quaternion (x, y, z, w) with w >= 0 (Shepperd: largest diagonal branch)."""
    t = np.array([1 + R[0, 0] + R[1, 1] + R[2, 2], 1 + R[0, 0] - R[1, 1] - R[2, 2],
                  1 - R[0, 0] + R[1, 1] - R[2, 2], 1 - R[0, 0] - R[1, 1] + R[2, 2]])
    i = int(np.argmax(t))
    cand = [
        [R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], t[0]],
        [t[1], R[1, 0] + R[0, 1], R[0, 2] + R[2, 0], R[2, 1] - R[1, 2]],
        [R[1, 0] + R[0, 1], t[2], R[2, 1] + R[1, 2], R[0, 2] - R[2, 0]],
        [R[0, 2] + R[2, 0], R[2, 1] + R[1, 2], t[3], R[1, 0] - R[0, 1]],
    ][i]
    q = np.asarray(cand, dtype=np.float64)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def pose_to_matrix(msg) -> np.ndarray:
    """Pose-like message -> T [4, 4] float64; rejects NaN/inf and quaternions with |q| outside [0.99, 1.01]."""
    p, o = _unwrap(msg)
    t = np.array([p.x, p.y, p.z], dtype=np.float64)
    q = np.array([o.x, o.y, o.z, o.w], dtype=np.float64)
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
        raise MessageDecodeError(f"{type(msg).__name__}: non-finite pose (position {t.tolist()}, orientation {q.tolist()})")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > _UNIT_TOL:
        raise MessageDecodeError(f"{type(msg).__name__}: non-unit quaternion (|q| = {norm:.6g})")
    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_rotmat(q / norm)
    T[:3, 3] = t
    return T


ROTATION_TOL = 1e-2  # |RᵀR - I| beyond this is not a rotation; below it R is re-orthonormalised


def _check_matrix(T) -> np.ndarray:
    """Finite 4x4 with a (nearly) proper rotation -> copy whose rotation is the nearest exact one (SVD)."""
    T = np.array(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"expected a finite 4x4 pose matrix, got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > ROTATION_TOL or np.linalg.det(R) < 0:
        raise ValueError("pose matrix rotation block is not a proper rotation")
    U, _, Vt = np.linalg.svd(R)  # datasets such as 7-Scenes store slightly non-orthonormal rotations
    T[:3, :3] = U @ Vt
    return T


def matrix_to_pose(T: np.ndarray) -> Pose:
    """T [4, 4] -> geometry_msgs/Pose."""
    T = _check_matrix(T)
    x, y, z, w = rotmat_to_quat_xyzw(T[:3, :3])
    return Pose(position=Point(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                orientation=Quaternion(x=float(x), y=float(y), z=float(z), w=float(w)))


def matrix_to_pose_stamped(T: np.ndarray, stamp_ns: int, frame_id: str) -> PoseStamped:
    """T [4, 4] (pose in ``frame_id``) -> PoseStamped."""
    return PoseStamped(header=make_header(stamp_ns, frame_id), pose=matrix_to_pose(T))


def matrix_to_odometry(T: np.ndarray, stamp_ns: int, frame_id: str, child_frame_id: str) -> Odometry:
    """T [4, 4] -> Odometry with zero twist and zero (unknown) covariances."""
    msg = Odometry(header=make_header(stamp_ns, frame_id), child_frame_id=str(child_frame_id))
    msg.pose.pose = matrix_to_pose(T)
    return msg
