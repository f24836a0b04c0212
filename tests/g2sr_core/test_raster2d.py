"""Block-local 2D splat rasterizer: gradients, analytic footprint, order, locality, chunking."""
import pytest
import torch

from g2sr_core.raster2d import rasterize_splats2d


def _random_splats(B, H, W, s, T, gen, dtype=torch.float32, max_alpha=0.9):
    Hb, Wb = H // s, W // s
    bv, bu = torch.meshgrid(torch.arange(Hb), torch.arange(Wb), indexing="ij")
    origin = torch.stack([bu, bv], -1).to(dtype).reshape(1, Hb * Wb, 1, 2) * s - 0.5
    means = (origin + s * torch.rand(B, Hb * Wb, T, 2, generator=gen, dtype=dtype)).reshape(B, -1, 2)
    N = means.shape[1]
    L = torch.randn(B, N, 2, 2, generator=gen, dtype=dtype) * 1.5
    covs = L @ L.transpose(-1, -2) + 0.5 * torch.eye(2, dtype=dtype)
    colors = torch.rand(B, N, 3, generator=gen, dtype=dtype)
    opac = 0.1 + (max_alpha - 0.1) * torch.rand(B, N, generator=gen, dtype=dtype)
    return means, covs, colors, opac


def test_gradcheck_all_parameters():
    gen = torch.Generator().manual_seed(0)
    s, T, H, W = 4, 2, 8, 12
    means, covs, colors, opac = _random_splats(1, H, W, s, T, gen, torch.float64, max_alpha=0.8)
    inputs = [t.clone().requires_grad_() for t in (means, covs, colors, opac)]

    def f(m, c, col, o):
        img, acc = rasterize_splats2d(m, c, col, o, H, W, s)
        return torch.cat([img.flatten(), acc.flatten()])

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, fast_mode=True)
    # And every parameter actually receives gradient.
    img, acc = rasterize_splats2d(*inputs, H, W, s)
    (img.sum() + acc.sum()).backward()
    for t in inputs:
        assert torch.isfinite(t.grad).all()
    assert (inputs[0].grad.abs().sum(-1) > 0).all()
    assert (inputs[2].grad.abs().sum(-1) > 0).all()
    assert (inputs[3].grad.abs() > 0).all()


def test_single_splat_matches_analytic_gaussian():
    s, H, W = 8, 24, 24
    N = 9  # T = 1, 3x3 blocks; only the centre block's splat is visible
    means = torch.zeros(1, N, 2)
    means[0, :, 0] = torch.tensor([3.0, 11.0, 19.0]).repeat(3)
    means[0, :, 1] = torch.tensor([3.0, 11.0, 19.0]).repeat_interleave(3)
    means[0, 4] = torch.tensor([11.3, 12.1])
    cov = torch.tensor([[4.0, 1.2], [1.2, 2.0]])
    covs = torch.eye(2).expand(1, N, 2, 2).clone()
    covs[0, 4] = cov
    colors = torch.zeros(1, N, 3)
    colors[0, 4] = torch.tensor([0.2, 0.6, 1.0])
    opac = torch.zeros(1, N)
    opac[0, 4] = 0.7
    img, acc = rasterize_splats2d(means, covs, colors, opac, H, W, s)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    d = torch.stack([u - 11.3, v - 12.1], -1)
    maha = torch.einsum("hwi,ij,hwj->hw", d, torch.linalg.inv(cov), d)
    expect = 0.7 * torch.exp(-0.5 * maha)
    torch.testing.assert_close(acc[0, 0], expect, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(img[0], expect[None] * colors[0, 4][:, None, None], atol=1e-5, rtol=1e-4)
    assert acc[0, 0, 12, 11] == pytest.approx(0.7 * float(torch.exp(torch.tensor(-0.5 * maha[12, 11].item()))), abs=1e-5)


def test_order_decides_which_overlapping_splat_is_in_front():
    s, H, W, T = 8, 8, 8, 2
    means = torch.tensor([[[3.5, 3.5], [3.6, 3.4]]])
    covs = (torch.eye(2) * 9.0).expand(1, 2, 2, 2)
    colors = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]])
    opac = torch.tensor([[0.9, 0.9]])
    red_front, _ = rasterize_splats2d(means, covs, colors, opac, H, W, s, order=torch.tensor([0, 1]))
    blue_front, _ = rasterize_splats2d(means, covs, colors, opac, H, W, s, order=torch.tensor([1, 0]))
    default, _ = rasterize_splats2d(means, covs, colors, opac, H, W, s)
    torch.testing.assert_close(default, red_front)
    # Front-to-back at the pixel (4, 3): c = a1 c1 + (1 - a1) a2 c2.
    p = torch.tensor([4.0, 3.0])
    a = 0.9 * torch.exp(-0.5 * ((p - means[0]) ** 2).sum(-1) / 9.0)
    px = red_front[0, :, 3, 4]
    torch.testing.assert_close(px, a[0] * colors[0, 0] + (1 - a[0]) * a[1] * colors[0, 1])
    assert red_front[0, 0, 3, 4] > red_front[0, 2, 3, 4]
    assert blue_front[0, 2, 3, 4] > blue_front[0, 0, 3, 4]


def test_splats_only_reach_their_3x3_block_neighbourhood():
    s, H, W = 4, 20, 20  # 5x5 blocks, T = 1
    N = 25
    means = torch.zeros(1, N, 2)
    bv, bu = torch.meshgrid(torch.arange(5), torch.arange(5), indexing="ij")
    means[0] = torch.stack([bu, bv], -1).reshape(-1, 2).float() * s + 1.5
    covs = (torch.eye(2) * 25.0).expand(1, N, 2, 2)
    opac = torch.zeros(1, N)
    opac[0, 0] = 0.9  # top-left block only, with a very wide footprint
    _, acc = rasterize_splats2d(means, covs, torch.ones(1, N, 3), opac, H, W, s)
    assert (acc[0, 0, :8, :8] > 0).all()
    assert (acc[0, 0, 8:, :] == 0).all() and (acc[0, 0, :, 8:] == 0).all()


def test_chunking_equals_unchunked_and_full_resolution_fits():
    gen = torch.Generator().manual_seed(1)
    s, T, H, W = 8, 4, 384, 512  # 12,288 splats
    means, covs, colors, opac = _random_splats(1, H, W, s, T, gen)
    order = torch.randperm(means.shape[1], generator=gen)
    img_a, acc_a = rasterize_splats2d(means, covs, colors, opac, H, W, s, order=order)  # auto chunks
    img_b, acc_b = rasterize_splats2d(means, covs, colors, opac, H, W, s, order=order, rows_per_chunk=H // s)
    img_c, acc_c = rasterize_splats2d(means, covs, colors, opac, H, W, s, order=order, rows_per_chunk=5)
    assert img_a.shape == (1, 3, H, W) and acc_a.shape == (1, 1, H, W)
    torch.testing.assert_close(img_a, img_b)
    torch.testing.assert_close(acc_a, acc_b)
    torch.testing.assert_close(img_c, img_b)
    assert float(acc_a.min()) >= 0 and float(acc_a.max()) <= 1


def test_batch_with_per_image_order_and_bad_sizes():
    gen = torch.Generator().manual_seed(2)
    means, covs, colors, opac = _random_splats(2, 16, 24, 8, 3, gen)
    order = torch.stack([torch.randperm(means.shape[1], generator=gen) for _ in range(2)])
    img, _ = rasterize_splats2d(means, covs, colors, opac, 16, 24, 8, order=order)
    one, _ = rasterize_splats2d(means[1:], covs[1:], colors[1:], opac[1:], 16, 24, 8, order=order[1])
    torch.testing.assert_close(img[1:], one)
    with pytest.raises(ValueError, match="17x24"):
        rasterize_splats2d(means, covs, colors, opac, 17, 24, 8)
