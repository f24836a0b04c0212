import numpy as np
import pytest
import torch

from g2sr_core.geometry import so3_exp
from g2sr_ros.keyframes import Keyframe, KeyframeWindow

K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])


def kf(stamp, x=0.0, yaw=0.0):
    T = np.eye(4)
    T[:3, :3] = so3_exp(torch.tensor([0.0, yaw, 0.0], dtype=torch.float64)).numpy()
    T[0, 3] = x
    return Keyframe(stamp, np.zeros((48, 64, 3), np.uint8), K, T, "cam")


def test_translation_and_rotation_thresholds():
    w = KeyframeWindow(min_translation_m=0.1, min_rotation_deg=10.0, window_size=2)
    first = kf(1)
    assert w.decide(first.stamp_ns, first.T_world_cam) == "keyframe"
    assert w.add(first) is None
    assert w.decide(2, kf(2, x=0.09).T_world_cam) == "no_motion"
    assert w.decide(2, kf(2, x=0.1).T_world_cam) == "keyframe"
    assert w.decide(2, kf(2, yaw=np.deg2rad(9.0)).T_world_cam) == "no_motion"
    assert w.decide(2, kf(2, yaw=np.deg2rad(10.5)).T_world_cam) == "keyframe"


def test_window_slides_over_latest_keyframes_oldest_first():
    w = KeyframeWindow(0.1, 0.0, window_size=3)
    assert w.add(kf(1, 0.0)) is None
    assert w.add(kf(2, 0.2)) is None
    win = w.add(kf(3, 0.4))
    assert [k.stamp_ns for k in win] == [1, 2, 3]
    win = w.add(kf(4, 0.6))
    assert [k.stamp_ns for k in win] == [2, 3, 4]


def test_no_motion_never_makes_a_window_and_backwards_stamps_are_refused():
    w = KeyframeWindow(0.05, 5.0, window_size=2)
    w.add(kf(10))
    for t in range(11, 100):
        assert w.decide(t, kf(t).T_world_cam) == "no_motion"
    assert w.decide(5, kf(5, x=1.0).T_world_cam) == "stamp_backwards"
    assert w.decide(10, kf(10, x=1.0).T_world_cam) == "stamp_backwards"
    w.reset()
    assert w.last is None and w.decide(5, kf(5).T_world_cam) == "keyframe"


@pytest.mark.parametrize("args,match", [((0.1, 5.0, 4), "window_size"), ((-1.0, 5.0, 2), ">= 0"), ((0.0, 0.0, 2), "at least one")])
def test_bad_arguments(args, match):
    with pytest.raises(ValueError, match=match):
        KeyframeWindow(*args)
