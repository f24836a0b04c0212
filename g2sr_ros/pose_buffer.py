"""Timestamped camera poses, interpolated (lerp + slerp) between the two poses that bracket a stamp.

Never "latest pose": a frame whose stamp lies after the newest pose waits for the next one, a frame
older than the buffer is dropped. Poses are ``T_world_cam`` 4x4 (numpy float64).
"""
from __future__ import annotations

import bisect
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from g2sr_core.geometry import quat_to_rotmat, rotmat_to_quat

AddStatus = Literal["ok", "nan", "not_rigid", "time_jump"]
LookupStatus = Literal["ok", "wait", "too_old", "gap"]


@dataclass(frozen=True)
class PoseLookup:
    status: LookupStatus
    T_world_cam: np.ndarray | None = None  # [4, 4] when status == "ok"


def is_rigid(T: np.ndarray, tol: float = 1e-3) -> bool:
    """True when T is a finite 4x4 rigid transform (orthonormal rotation, det +1, last row 0 0 0 1)."""
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return bool(
        np.abs(R.T @ R - np.eye(3)).max() < tol
        and abs(np.linalg.det(R) - 1.0) < tol
        and np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() < tol
    )


def rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle (rad) of the relative rotation Raᵀ Rb: [3, 3] x2 -> float."""
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, w: float) -> np.ndarray:
    """Pose at fraction w in [0, 1] from T0 to T1: lerp of the translation, slerp of the rotation."""
    q = rotmat_to_quat(torch.from_numpy(np.stack([T0[:3, :3], T1[:3, :3]]))).numpy()  # [2, 4] (w, x, y, z)
    q0, q1 = q[0], q[1]
    dot = float(q0 @ q1)
    if dot < 0.0:  # shortest arc
        q1, dot = -q1, -dot
    if dot > 0.9995:  # nearly identical: normalised lerp avoids dividing by sin(~0)
        qw = q0 + w * (q1 - q0)
    else:
        theta = np.arccos(dot)
        qw = (np.sin((1 - w) * theta) * q0 + np.sin(w * theta) * q1) / np.sin(theta)
    T = np.eye(4)
    T[:3, :3] = quat_to_rotmat(torch.from_numpy(qw)).numpy()
    T[:3, 3] = (1 - w) * T0[:3, 3] + w * T1[:3, 3]
    return T


class PoseBuffer:
    """Sorted poses over the last ``history_s`` seconds.

    ``tolerance_s``: a stamp this close outside the buffered span snaps to the end pose (clock jitter
    between a camera and its odometry); ``max_gap_s``: bracketing poses farther apart are not
    interpolated (tracking was lost in between). A pose older than the newest by more than
    ``history_s`` means time jumped back (a bag restarted): the buffer is cleared and restarts there.
    ``history_s=None`` keeps every pose and never clears (offline: a whole bag read before any lookup,
    where one pose with a wild stamp must not cost the others).
    """

    def __init__(self, history_s: float | None = 10.0, tolerance_s: float = 0.005, max_gap_s: float = 0.5) -> None:
        if (history_s is not None and history_s <= 0) or tolerance_s < 0 or max_gap_s <= 0:
            raise ValueError(
                f"PoseBuffer needs history_s > 0 or None, tolerance_s >= 0, max_gap_s > 0; got {history_s}, {tolerance_s}, {max_gap_s}"
            )
        self.history_ns = None if history_s is None else int(history_s * 1e9)
        self.tolerance_ns = int(tolerance_s * 1e9)
        self.max_gap_ns = int(max_gap_s * 1e9)
        self._stamps: list[int] = []
        self._poses: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self._stamps)

    @property
    def latest_stamp_ns(self) -> int | None:
        return self._stamps[-1] if self._stamps else None

    def clear(self) -> None:
        self._stamps.clear()
        self._poses.clear()

    def add(self, stamp_ns: int, T_world_cam: np.ndarray) -> AddStatus:
        """Insert a pose (out-of-order arrivals are sorted in; a repeated stamp replaces the old pose)."""
        T = np.asarray(T_world_cam, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            return "nan"
        if not is_rigid(T):
            return "not_rigid"
        status: AddStatus = "ok"
        if self.history_ns is not None and self._stamps and stamp_ns < self._stamps[-1] - self.history_ns:
            self.clear()
            status = "time_jump"
        i = bisect.bisect_left(self._stamps, stamp_ns)
        if i < len(self._stamps) and self._stamps[i] == stamp_ns:
            self._poses[i] = T
        else:
            self._stamps.insert(i, stamp_ns)
            self._poses.insert(i, T)
        if self.history_ns is not None:
            cut = bisect.bisect_left(self._stamps, self._stamps[-1] - self.history_ns)
            del self._stamps[:cut], self._poses[:cut]
        return status

    def lookup(self, stamp_ns: int) -> PoseLookup:
        if not self._stamps:
            return PoseLookup("wait")
        first, last = self._stamps[0], self._stamps[-1]
        if stamp_ns > last:
            if stamp_ns - last <= self.tolerance_ns:
                return PoseLookup("ok", self._poses[-1].copy())
            return PoseLookup("wait")
        if stamp_ns < first:
            if first - stamp_ns <= self.tolerance_ns:
                return PoseLookup("ok", self._poses[0].copy())
            return PoseLookup("too_old")
        i = bisect.bisect_left(self._stamps, stamp_ns)
        if self._stamps[i] == stamp_ns:
            return PoseLookup("ok", self._poses[i].copy())
        t0, t1 = self._stamps[i - 1], self._stamps[i]
        if t1 - t0 > self.max_gap_ns:
            return PoseLookup("gap")
        w = (stamp_ns - t0) / (t1 - t0)
        return PoseLookup("ok", interpolate_pose(self._poses[i - 1], self._poses[i], w))
