"""flow_pose_consistency: exact synthetic poses agree with the measured flow; a 1° pose error does not."""
import math

import numpy as np
import pytest
import torch

from g2sr_core.flow import FlowConfig, build_flow
from g2sr_core.pose_check import flow_pose_consistency
from g2sr_core.synthetic import make_sequence
from g2sr_core.types import Camera


@pytest.fixture(scope="module")
def pair():
    return make_sequence(num_frames=5, width=320, height=240, seed=4)[0::4]


def _cam(f, T=None):
    return Camera(torch.from_numpy(f.K), torch.from_numpy(f.T_world_cam if T is None else T), f.rgb.shape[1], f.rgb.shape[0])


def test_exact_poses_agree_and_a_rotated_pose_does_not(pair):
    a, b = pair
    flow = build_flow(FlowConfig())
    good = flow_pose_consistency(a.rgb, b.rgb, a.depth, b.depth, _cam(a), _cam(b), flow)
    assert good.points > 500 and good.median_motion_px > 5.0
    assert good.median_px < 0.5, good
    c, s = math.cos(math.radians(1.0)), math.sin(math.radians(1.0))
    yaw = np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1.0]])  # about the camera's y axis
    bad = flow_pose_consistency(a.rgb, b.rgb, a.depth, b.depth, _cam(a), _cam(b, b.T_world_cam @ yaw), flow)
    f = a.K[0, 0]
    assert bad.median_px > 0.5 * f * math.radians(1.0), bad  # ~f·1° of image motion


def test_no_depth_gives_no_points_and_sizes_must_match(pair):
    a, b = pair
    flow = build_flow(FlowConfig())
    empty = flow_pose_consistency(a.rgb, b.rgb, np.full_like(a.depth, np.nan), None, _cam(a), _cam(b), flow)
    assert empty.points == 0 and math.isnan(empty.median_px)
    with pytest.raises(ValueError, match="one size"):
        flow_pose_consistency(a.rgb, b.rgb[:100], a.depth, b.depth, _cam(a), _cam(b), flow)
