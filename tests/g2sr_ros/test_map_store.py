import pytest
import torch

from g2sr_core.types import Surfels
from g2sr_ros.map_store import MapStore


def splats(xs):
    n = len(xs)
    means = torch.zeros(n, 3)
    means[:, 0] = torch.tensor(xs, dtype=torch.float32)
    quats = torch.zeros(n, 4)
    quats[:, 0] = 1
    return Surfels(means, quats, torch.full((n, 2), 0.01), torch.rand(n, 3), torch.ones(n), torch.ones(n, dtype=torch.bool), torch.zeros(n))


def test_accumulates_until_cap_then_drops_oldest():
    m = MapStore(max_splats=5, drop_policy="oldest")
    assert m.add(splats([0, 1, 2]), torch.zeros(3)) == 0
    assert len(m) == 3
    assert m.add(splats([10, 11, 12, 13]), torch.zeros(3)) == 2
    assert m.surfels().means[:, 0].tolist() == [2, 10, 11, 12, 13]
    assert m.dropped_total == 2


def test_farthest_policy_keeps_splats_near_the_latest_camera():
    m = MapStore(max_splats=3, drop_policy="farthest")
    m.add(splats([0, 1, 2]), torch.zeros(3))
    m.add(splats([20, 21]), torch.tensor([20.0, 0, 0]))
    xs = sorted(m.surfels().means[:, 0].tolist())
    assert xs == [2, 20, 21]


def test_a_window_larger_than_the_cap_and_reset():
    m = MapStore(max_splats=2)
    m.add(splats([1, 2, 3, 4]), torch.zeros(3))
    assert m.surfels().means[:, 0].tolist() == [3, 4]
    m.reset()
    assert len(m) == 0 and len(m.surfels()) == 0


@pytest.mark.parametrize("policy,kept", [("oldest", [11, 12]), ("farthest", [10, 11])])
def test_a_lowered_cap_applies_at_once_by_the_policy(policy, kept):
    m = MapStore(max_splats=10, drop_policy=policy)
    m.add(splats([0, 1, 2]), torch.zeros(3))
    m.add(splats([10, 11, 12]), torch.tensor([10.0, 0, 0]))
    m.max_splats = 2  # a parameter change: no window has to come first
    assert m.trim() == 4 and sorted(m.surfels().means[:, 0].tolist()) == kept and m.dropped_total == 4
    assert m.trim() == 0


def test_bad_arguments():
    with pytest.raises(ValueError, match="max_splats"):
        MapStore(0)
    with pytest.raises(ValueError, match="drop_policy"):
        MapStore(10, "random")
