import pytest
import torch

from g2sr_core.dense_baseline import DenseFlowTriangulator
from g2sr_core.synthetic import make_sequence
from g2sr_core.types import Camera


@pytest.fixture(scope="module")
def views():
    frames = make_sequence(9, width=128, height=96, seed=0)[::4]  # frames 0, 4, 8
    return [f.rgb for f in frames], [Camera.from_arrays(f.K, f.T_world_cam, 128, 96) for f in frames]


def test_a_window_triangulates_every_consecutive_pair(views):
    imgs, cams = views
    dense = DenseFlowTriangulator()
    window = dense.triangulate_window(imgs, cams)
    pairs = [dense.triangulate(imgs[a], imgs[a + 1], cams[a], cams[a + 1]) for a in (0, 1)]
    assert len(pairs[0].points) > 1000 and len(pairs[1].points) > 1000
    assert torch.equal(window.points, torch.cat([p.points for p in pairs]))
    assert torch.equal(window.colors, torch.cat([p.colors for p in pairs]))
    assert set(window.timings_ms) == {"flow", "triangulate"}
    two = dense.triangulate_window(imgs[:2], cams[:2])
    assert torch.equal(two.points, pairs[0].points)


def test_a_window_needs_two_views_with_a_camera_each(views):
    imgs, cams = views
    dense = DenseFlowTriangulator()
    with pytest.raises(ValueError, match="needs >= 2 views"):
        dense.triangulate_window(imgs[:1], cams[:1])
    with pytest.raises(ValueError, match="3 images and 2 cameras"):
        dense.triangulate_window(imgs, cams[:2])
