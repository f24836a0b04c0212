"""g2sr_core/types.py: the camera check every entry point runs, and selections."""
import numpy as np
import pytest
import torch

from g2sr_core.types import Camera, Surfels, as_index, camera_problem

K = torch.tensor([[100.0, 0.0, 63.5], [0.0, 100.0, 47.5], [0.0, 0.0, 1.0]])
T = torch.eye(4)
T[:3, 3] = torch.tensor([0.3, -0.2, 1.0])


def mirrored():
    t = T.clone()
    t[0, 0] = -1.0
    return t


def test_a_pinhole_camera_with_a_rigid_pose_passes():
    assert camera_problem(Camera(K, T, 128, 96)) is None
    assert camera_problem(Camera(K.double(), T.double(), np.int64(128), 96)) is None  # numpy sizes are integers too
    rotated = T.clone()
    c, s = np.cos(0.3), np.sin(0.3)
    rotated[:3, :3] = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    assert camera_problem(Camera(K, rotated, 128, 96)) is None
    skewed = K.clone()
    skewed[0, 1] = 0.09  # calibration noise: below MAX_SKEW_RATIO fx (0.1 px)
    assert camera_problem(Camera(skewed, T, 128, 96)) is None


@pytest.mark.parametrize(
    "cam, match",
    [
        (Camera(K.T.contiguous(), T, 128, 96), "not a pinhole matrix"),  # column-major K
        (Camera(2 * K, T, 128, 96), "not a pinhole matrix"),  # the same projection, K[2, 2] = 2
        (Camera(K, T.T.contiguous(), 128, 96), "not a rigid transform"),  # transposed pose
        (Camera(K, mirrored(), 128, 96), "reflection"),
        (Camera(K, torch.cat([T[:3], torch.tensor([[0.0, 0.0, 0.0, 2.0]])]), 128, 96), "not a rigid transform"),
        (Camera(K, T[:3], 128, 96), r"T_world_cam \[4, 4\]"),
        (Camera(K.reshape(-1), T, 128, 96), r"K must be \[3, 3\]"),
        (Camera(K, T, 128.0, 96), "positive integers"),
        (Camera(K, T, 0, 96), "positive integers"),
        (Camera(K.numpy(), T, 128, 96), "must be tensors"),
        (Camera(K * torch.tensor([[-1.0], [1.0], [1.0]]), T, 128, 96), "focal lengths must be positive"),
        (Camera(K, T * float("nan"), 128, 96), "non-finite"),
        (Camera(K + torch.tensor([[0.0, 0.2, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]), T, 128, 96), "skew of 0.2 px"),
        # finite in float64, infinite in the solver's float32
        (Camera(K * torch.tensor([[1e298], [1.0], [1.0]], dtype=torch.float64), T, 128, 96), "beyond 1e\\+07 px"),
        (Camera(K + torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, -1e8], [0.0, 0.0, 0.0]]), T, 128, 96), "cy -1e\\+08"),
    ],
)
def test_cameras_that_would_reconstruct_garbage_are_named(cam, match):
    problem = camera_problem(cam)
    assert problem is not None and __import__("re").search(match, problem), problem


def test_an_integer_valid_mask_is_a_mask_not_indices():
    s = Surfels(torch.arange(12.0).view(4, 3), torch.tensor([[1.0, 0, 0, 0]]).repeat(4, 1), torch.ones(4, 2),
                torch.zeros(4, 3), torch.ones(4), valid=torch.tensor([1, 0, 1, 1]))
    assert s.only_valid().means[:, 0].tolist() == [0.0, 6.0, 9.0]  # rows 0, 2, 3 (not rows 1, 0, 1, 1)
    assert as_index(torch.tensor([2, 0])).tolist() == [2, 0]  # integer indices pass through
    with pytest.raises(ValueError, match="bool mask or integer indices"):
        as_index(torch.tensor([1.0, 0.0]))


def test_selections_by_mask_and_by_indices_agree_and_bad_indices_are_refused():
    n = 7
    s = Surfels(torch.randn(n, 3), torch.randn(n, 4), torch.rand(n, 2), torch.rand(n, 3), torch.rand(n),
                valid=torch.rand(n) > 0.5, residual=torch.rand(n))
    mask = torch.tensor([True, False, True, True, False, False, True])
    by_mask, by_index = s.select(mask), s.select(torch.tensor([0, 2, 3, 6]))
    for name in ("means", "quats", "scales", "colors", "opacities", "valid", "residual"):
        assert torch.equal(getattr(by_mask, name), getattr(s, name)[mask]), name
        assert torch.equal(getattr(by_index, name), getattr(s, name)[mask]), name
    assert len(s.select(torch.zeros(n, dtype=torch.bool))) == 0
    with pytest.raises(ValueError, match=">= 0"):
        s.select(torch.tensor([0, -1]))  # advanced indexing would count from the end
    with pytest.raises(ValueError, match=r"must be \[M\]"):
        s.select(torch.tensor([[0, 1]]))


def test_put_rows_writes_the_rows_it_is_given():
    from g2sr_core.types import put_rows, take_rows

    t = torch.zeros(5, 2, 2)
    idx = torch.tensor([4, 1])
    put_rows(t, idx, torch.ones(2, 2, 2) * torch.tensor([2.0, 3.0]).view(2, 1, 1))
    assert t[:, 0, 0].tolist() == [0.0, 3.0, 0.0, 0.0, 2.0]
    assert torch.equal(take_rows(t, idx), t[idx])


def test_integer_settings_are_checked_in_every_spelling_of_an_optional_int():
    from dataclasses import dataclass as dc
    from typing import Optional

    from g2sr_core.types import integer_settings_problem

    @dc
    class Settings:
        a: int = 1
        b: "int | None" = None
        c: "None | int" = None
        d: Optional[int] = None
        e: float = 0.5

    assert integer_settings_problem(Settings()) is None
    assert integer_settings_problem(Settings(a=np.int32(3), d=4)) is None
    for field in "abcd":
        assert integer_settings_problem(Settings(**{field: 2.0})) == f"{field} must be an integer, got 2.0"
    assert integer_settings_problem(Settings(a=None)) == "a must be an integer, got None"
    assert integer_settings_problem(Settings(a=True)) == "a must be an integer, got True"
