"""Image preparation: conversion of any camera image, crops and resizes that keep K exact."""
import cv2
import numpy as np
import pytest
import torch

from g2sr_core.geometry import look_at, project_points
from g2sr_core.image import fit_to_multiple, image_std, resize_and_crop, to_rgb_float
from g2sr_core.types import Camera


def _camera(width: int, height: int, f: float = 300.0) -> Camera:
    K = torch.tensor([[f, 0.0, (width - 1) / 2 + 3.3], [0.0, f * 1.01, (height - 1) / 2 - 2.1], [0.0, 0.0, 1.0]], dtype=torch.float64)
    T = look_at(torch.tensor([0.2, -0.1, -2.0]), torch.tensor([0.0, 0.0, 0.0]))
    return Camera(K, T, width, height)


# ---------------------------------------------------------------- to_rgb_float


def test_grey_uint8_becomes_three_equal_channels():
    grey = np.arange(12, dtype=np.uint8).reshape(3, 4) * 20
    out = to_rgb_float(grey)
    assert out.shape == (3, 3, 4) and out.dtype == torch.float32
    for c in range(3):
        torch.testing.assert_close(out[c], torch.from_numpy(grey).float() / 255.0)


def test_single_channel_rgba_and_uint16():
    rng = np.random.default_rng(0)
    rgba = rng.integers(0, 256, (5, 6, 4), dtype=np.uint8)
    out = to_rgb_float(rgba)
    assert out.shape == (3, 5, 6)
    torch.testing.assert_close(out, torch.from_numpy(rgba[..., :3]).permute(2, 0, 1).float() / 255.0)  # alpha dropped

    one = rng.integers(0, 256, (5, 6, 1), dtype=np.uint8)
    assert torch.equal(to_rgb_float(one)[2], torch.from_numpy(one[..., 0]).float() / 255.0)

    deep = np.array([[0, 65535], [32768, 1000]], dtype=np.uint16)
    out16 = to_rgb_float(deep)
    torch.testing.assert_close(out16[0], torch.from_numpy(deep.astype(np.float32)) / 65535.0)


def test_float_is_clamped_and_tensors_in_both_layouts():
    img = np.array([[[-0.5, 0.25, 2.0]]], dtype=np.float64)  # 1x1x3
    out = to_rgb_float(img)
    torch.testing.assert_close(out[:, 0, 0], torch.tensor([0.0, 0.25, 1.0]))
    hwc = torch.rand(7, 9, 3)
    torch.testing.assert_close(to_rgb_float(hwc), hwc.permute(2, 0, 1))
    chw = torch.rand(3, 7, 9)
    torch.testing.assert_close(to_rgb_float(chw), chw)
    u8 = torch.randint(0, 256, (7, 9, 3), dtype=torch.uint8)
    torch.testing.assert_close(to_rgb_float(u8, device="cpu"), u8.permute(2, 0, 1).float() / 255.0)


@pytest.mark.parametrize(
    "bad",
    [
        np.full((4, 4, 3), np.nan, dtype=np.float32),
        np.array([[0.0, np.inf]], dtype=np.float32),
        np.zeros((4, 4, 2), dtype=np.uint8),  # two channels
        np.zeros((2, 4, 4, 3), dtype=np.uint8),  # a batch
        np.zeros((4,), dtype=np.uint8),
        np.zeros((4, 4, 3), dtype=np.int32),
        np.zeros((0, 4, 3), dtype=np.uint8),
    ],
)
def test_bad_images_raise(bad):
    with pytest.raises(ValueError):
        to_rgb_float(bad)


def test_a_float_image_of_0_to_255_values_is_refused_not_clamped_white():
    with pytest.raises(ValueError, match="must be in \\[0, 1\\], this one reaches 255 .*uint8 or divide by 255"):
        to_rgb_float(np.full((4, 4, 3), 255.0, np.float32))
    with pytest.raises(ValueError, match="reaches 200"):
        to_rgb_float(torch.full((3, 4, 4), 200.0))


# ---------------------------------------------------------------- fit_to_multiple


def _coordinate_image(width: int, height: int) -> torch.Tensor:
    """[3, H, W] whose channels 0/1 hold the pixel's own (u, v): content is its original position."""
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float32), torch.arange(width, dtype=torch.float32), indexing="ij")
    return torch.stack([u, v, torch.zeros_like(u)])


def test_fit_to_multiple_crops_centre_and_keeps_projection():
    W, H = 517, 389
    cam = _camera(W, H)
    image = _coordinate_image(W, H)
    cropped, cam2 = fit_to_multiple(image, cam, 8)
    assert cropped.shape == (3, 384, 512) and (cam2.width, cam2.height) == (512, 384)
    X = torch.tensor([[0.05, -0.03, 0.1], [-0.3, 0.2, 0.0], [0.25, 0.1, -0.2]], dtype=torch.float64)
    uv, _, _ = project_points(cam, X)
    uv2, _, _ = project_points(cam2, X)
    # The content at the point's projection is the same pixel of the original image.
    for (u, v), (u2, v2) in zip(uv.round().long().tolist(), uv2.round().long().tolist()):
        assert cropped[0, v2, u2].item() == u and cropped[1, v2, u2].item() == v
    torch.testing.assert_close(uv - uv2, torch.tensor([[2.0, 2.0]], dtype=torch.float64).expand(3, 2))  # (517-512)//2, (389-384)//2


def test_fit_to_multiple_no_op_and_errors():
    cam = _camera(64, 48)
    image = torch.rand(3, 48, 64)
    same, cam2 = fit_to_multiple(image, cam, 16)
    assert same.shape == image.shape and torch.equal(cam2.K, cam.K)
    with pytest.raises(ValueError):
        fit_to_multiple(torch.rand(3, 6, 64), _camera(64, 6), 8)  # smaller than a block
    with pytest.raises(ValueError):
        fit_to_multiple(image, _camera(60, 48), 8)  # camera does not describe the image
    with pytest.raises(ValueError):
        fit_to_multiple(image, cam, 0)


# ---------------------------------------------------------------- resize_and_crop


def _dot_image(width: int, height: int, centre: torch.Tensor, sigma: float = 4.0) -> np.ndarray:
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    cu, cv_ = centre.tolist()
    dot = np.exp(-((u - cu) ** 2 + (v - cv_) ** 2) / (2 * sigma * sigma))
    return np.repeat((dot * 65535).astype(np.float32)[..., None], 3, axis=-1)


def _centroid(image: np.ndarray) -> np.ndarray:
    w = image[..., 0].astype(np.float64)
    w = np.where(w > 0.02 * w.max(), w, 0.0)  # ignore resampling ringing far from the dot
    v, u = np.mgrid[0 : image.shape[0], 0 : image.shape[1]]
    return np.array([(w * u).sum(), (w * v).sum()]) / w.sum()


@pytest.mark.parametrize(
    "src,dst",
    [((640, 480), (512, 384)), ((320, 240), (512, 384)), ((640, 360), (512, 384)), ((333, 517), (256, 256)), ((512, 384), (512, 384))],
)
def test_resize_and_crop_moves_projection_with_content(src, dst):
    cam = _camera(*src, f=0.6 * src[0])
    X = torch.tensor([[0.04, -0.02, 0.03]], dtype=torch.float64)
    uv, _, _ = project_points(cam, X)
    image = _dot_image(*src, uv[0], sigma=0.02 * max(src))
    out, cam2 = resize_and_crop(image, cam, *dst)
    assert out.shape == (dst[1], dst[0], 3) and (cam2.width, cam2.height) == dst
    uv2, _, _ = project_points(cam2, X)
    np.testing.assert_allclose(_centroid(out), uv2[0].numpy(), atol=0.03)


def test_resize_and_crop_grey_keeps_rank_and_rejects_bad_input():
    cam = _camera(40, 30)
    grey = np.zeros((30, 40), np.uint8)
    out, _ = resize_and_crop(grey, cam, 20, 20)
    assert out.shape == (20, 20)
    single, _ = resize_and_crop(np.zeros((30, 40, 1), np.uint8), cam, 20, 20)
    assert single.shape == (20, 20, 1)
    with pytest.raises(ValueError):
        resize_and_crop(grey, _camera(41, 30), 20, 20)
    with pytest.raises(ValueError):
        resize_and_crop(grey, cam, 0, 20)
    # what cv2.resize cannot take: a clear error, not a bare cv2.error
    for bad, match in ((grey.astype(bool), "dtype bool"), (grey.astype(np.int64), "dtype int64"), (grey.astype(np.float16), "dtype float16"),
                       (np.zeros((30, 40, 5), np.uint8), "C 1..4"), (torch.zeros(30, 40, 3), "numpy image")):
        with pytest.raises(ValueError, match=match):
            resize_and_crop(bad, cam, 20, 20)
    with pytest.raises(ValueError, match="positive integers"):
        resize_and_crop(grey, cam, 20.5, 20)


def test_resize_and_crop_nearest_keeps_depth_values_unblended():
    depth = np.full((60, 80), 2.0, np.float32)
    depth[:, 40:] = 4.0
    depth[10, 10] = np.nan
    cam = Camera(torch.tensor([[70.0, 0, 39.5], [0, 70.0, 29.5], [0, 0, 1]]), torch.eye(4), 80, 60)
    out, cam2 = resize_and_crop(depth, cam, 40, 40, interpolation=cv2.INTER_NEAREST)
    finite = out[np.isfinite(out)]
    assert out.shape == (40, 40) and (cam2.width, cam2.height) == (40, 40)
    assert set(np.unique(finite).tolist()) <= {2.0, 4.0}


@pytest.mark.parametrize("kind", ["uint8 array", "uint8 tensor", "float tensor, channel-first"])
def test_to_rgb_float_leaves_its_input_alone(kind):
    rng = np.random.default_rng(0)
    if kind == "float tensor, channel-first":
        image = torch.from_numpy(rng.random((3, 8, 10), dtype=np.float32))
    else:
        image = rng.integers(0, 256, (8, 10, 3), dtype=np.uint8)
        image = torch.from_numpy(image) if kind == "uint8 tensor" else image
    before = image.copy() if isinstance(image, np.ndarray) else image.clone()
    out = to_rgb_float(image)
    assert out.shape == (3, 8, 10) and out.is_contiguous()
    if isinstance(image, np.ndarray):
        np.testing.assert_array_equal(image, before)
    else:
        assert torch.equal(image, before)


@pytest.mark.parametrize("image", [torch.rand(3, 48, 64), torch.full((3, 8, 8), 0.25), torch.rand(3, 7, 5) * 1e-3,
                                   torch.rand(1, 4, 4), torch.rand(3, 6, 4, dtype=torch.float64)])
def test_image_std_is_the_std_over_every_channel_and_pixel(image):
    """The pipeline's uniform-view test: Tensor.std (unbiased) over the whole image, OpenCV's on the CPU."""
    assert image_std(image) == pytest.approx(float(image.std()), rel=1e-6, abs=1e-9)
    assert image_std(image[:, ::2]) == pytest.approx(float(image[:, ::2].std()), rel=1e-6, abs=1e-9)  # not contiguous
