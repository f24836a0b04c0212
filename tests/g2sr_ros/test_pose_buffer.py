import numpy as np
import pytest
import torch

from g2sr_core.geometry import so3_exp
from g2sr_ros.pose_buffer import PoseBuffer, interpolate_pose, is_rigid, rotation_angle

S = 1_000_000_000


def pose(t_xyz, axis_angle):
    T = np.eye(4)
    T[:3, :3] = so3_exp(torch.tensor(axis_angle, dtype=torch.float64)).numpy()
    T[:3, 3] = t_xyz
    return T


def test_interpolation_is_lerp_plus_slerp():
    T0 = pose([0, 0, 0], [0, 0, 0])
    T1 = pose([2, -4, 1], [0, 0, 1.2])
    buf = PoseBuffer()
    assert buf.add(1 * S, T0) == "ok" and buf.add(1 * S + S // 10, T1) == "ok"
    r = buf.lookup(1 * S + S // 40)  # a quarter of the way
    assert r.status == "ok"
    np.testing.assert_allclose(r.T_world_cam[:3, 3], [0.5, -1.0, 0.25], atol=1e-9)
    # slerp: constant angular rate about the same axis
    np.testing.assert_allclose(r.T_world_cam[:3, :3], pose([0, 0, 0], [0, 0, 0.3])[:3, :3], atol=1e-6)
    assert is_rigid(r.T_world_cam)


def test_slerp_takes_the_short_way_and_handles_identical_rotations():
    T0 = pose([0, 0, 0], [0, 0, 3.0])
    T1 = pose([0, 0, 0], [0, 0, -3.0])  # 0.283 rad apart through pi
    mid = interpolate_pose(T0, T1, 0.5)
    assert rotation_angle(mid[:3, :3], T0[:3, :3]) == pytest.approx((2 * np.pi - 6.0) / 2, abs=1e-6)
    same = interpolate_pose(T0, T0, 0.3)
    np.testing.assert_allclose(same, T0, atol=1e-9)


def test_out_of_order_insert_and_never_latest_pose():
    buf = PoseBuffer(tolerance_s=0.001, max_gap_s=1.5)
    buf.add(2 * S, pose([2, 0, 0], [0, 0, 0]))
    buf.add(0 * S, pose([0, 0, 0], [0, 0, 0]))  # late arrival sorts in
    buf.add(1 * S, pose([1, 0, 0], [0, 0, 0]))
    r = buf.lookup(S // 2)
    assert r.status == "ok" and r.T_world_cam[0, 3] == pytest.approx(0.5)
    assert buf.lookup(3 * S).status == "wait"  # after the newest pose: wait, do not extrapolate
    assert buf.lookup(2 * S + S // 2000).status == "ok"  # within tolerance snaps to the end pose
    assert buf.lookup(-S).status == "too_old"


def test_rejects_nan_and_non_rigid_and_gaps():
    buf = PoseBuffer(max_gap_s=0.5)
    bad = pose([0, 0, 0], [0, 0, 0])
    bad[0, 3] = np.nan
    assert buf.add(0, bad) == "nan"
    scaled = np.diag([2.0, 1.0, 1.0, 1.0])
    assert buf.add(0, scaled) == "not_rigid"
    assert len(buf) == 0
    buf.add(0, pose([0, 0, 0], [0, 0, 0]))
    buf.add(2 * S, pose([1, 0, 0], [0, 0, 0]))
    assert buf.lookup(S).status == "gap"


def test_history_trim_and_time_jump_resets():
    buf = PoseBuffer(history_s=1.0)
    for k in range(30):
        buf.add(k * S // 10, pose([k, 0, 0], [0, 0, 0]))
    assert buf.lookup(0).status == "too_old"
    assert len(buf) <= 11
    assert buf.add(0, pose([0, 0, 0], [0, 0, 0])) == "time_jump"  # bag restarted
    assert len(buf) == 1 and buf.latest_stamp_ns == 0


def test_an_offline_buffer_keeps_every_pose_whatever_a_wild_stamp_says():
    """history_s=None (a replay reads the whole bag first): a pose stamped 0 or far in the future in an
    epoch-stamped stream is only one more pose; the others still interpolate."""
    t0 = 1_700_000_000 * S
    buf = PoseBuffer(history_s=None, tolerance_s=0.0)
    for k in range(10):
        buf.add(t0 + k * S // 10, pose([k, 0, 0], [0, 0, 0]))
    assert buf.add(0, pose([0, 0, 0], [0, 0, 0])) == "ok"
    assert buf.add(t0 + 10**6 * S, pose([0, 0, 0], [0, 0, 0])) == "ok"
    for k in range(10, 20):
        buf.add(t0 + k * S // 10, pose([k, 0, 0], [0, 0, 0]))
    assert len(buf) == 22
    for k in (0.5, 9.5, 15.5):
        found = buf.lookup(t0 + int(k * S / 10))
        assert found.status == "ok" and abs(found.T_world_cam[0, 3] - k) < 1e-9
    assert buf.lookup(t0 + 3 * S).status == "gap"  # between the last real pose and the wild one


def test_bad_construction():
    with pytest.raises(ValueError, match="history_s"):
        PoseBuffer(history_s=0)
