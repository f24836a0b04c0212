"""Dense flow: DIS estimator, registry, forward/backward pairs and bad input."""
import cv2
import numpy as np
import pytest
import torch

from g2sr_core import flow as flow_mod
from g2sr_core.flow import (
    DISFlow,
    FlowConfig,
    PhotometricCheck,
    build_flow,
    flow_forward_backward,
    photometric_residual,
    warp_backward,
)
from g2sr_core.image import to_rgb_float


def _texture(h: int, w: int, seed: int) -> np.ndarray:
    """Seeded multi-octave value noise, uint8 RGB [h, w, 3]."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.float32)
    for o, cell in enumerate([32, 16, 8, 4]):
        n = rng.random((h // cell + 3, w // cell + 3, 3)).astype(np.float32)
        big = cv2.resize(n, ((w // cell + 3) * cell, (h // cell + 3) * cell), interpolation=cv2.INTER_CUBIC)
        img += big[cell : cell + h, cell : cell + w] * 0.7**o
    img -= img.min()
    return (255 * img / img.max()).astype(np.uint8)


def _shifted_pair(du: float, dv: float, h: int = 120, w: int = 160, seed: int = 0):
    """(image0, image1) with image1(x) = image0(x - (du, dv)): the true flow is (du, dv) everywhere.

    Sub-pixel shifts are exact: both images are 4x area-downsampled from a finer texture shifted by
    whole fine pixels (interpolating a sub-pixel shift would blur and bias the truth).
    """
    f = 4
    su, sv = round(du * f), round(dv * f)
    assert (su, sv) == (du * f, dv * f), "shifts must be multiples of 1/4 px"
    m = 8 * f
    fine = _texture(f * h + 2 * m, f * w + 2 * m, seed)
    crop = lambda ou, ov: fine[m - ov : m - ov + f * h, m - ou : m - ou + f * w]  # noqa: E731
    down = lambda im: cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA)  # noqa: E731
    return to_rgb_float(down(crop(0, 0))), to_rgb_float(down(crop(su, sv)))


def _interior(flow: torch.Tensor, margin: int = 16) -> torch.Tensor:
    return flow[margin:-margin, margin:-margin].reshape(-1, 2)


def test_default_build_is_checked_dis_and_recovers_a_shift():
    est = build_flow(FlowConfig())
    assert isinstance(est, PhotometricCheck) and isinstance(est.estimator, DISFlow)
    assert isinstance(build_flow(FlowConfig(photometric_max=None)), DISFlow)
    a, b = _shifted_pair(5.0, -3.0)
    fwd = est(a, b)
    assert fwd.shape == (120, 160, 2) and fwd.dtype == torch.float32 and fwd.device == a.device
    err = (_interior(fwd) - torch.tensor([5.0, -3.0])).norm(dim=-1)
    assert err.median() < 0.05 and (err < 0.25).float().mean() > 0.98


def test_forward_backward_are_opposite():
    a, b = _shifted_pair(-4.0, 2.5, seed=1)
    fwd, bwd = flow_forward_backward(build_flow(FlowConfig()), a, b)
    assert fwd.shape == bwd.shape == (120, 160, 2)
    torch.testing.assert_close(_interior(fwd).median(0).values, torch.tensor([-4.0, 2.5]), atol=0.05, rtol=0)
    torch.testing.assert_close(_interior(bwd).median(0).values, torch.tensor([4.0, -2.5]), atol=0.05, rtol=0)


def test_subpixel_shift_is_accurate():
    a, b = _shifted_pair(2.25, -1.75, seed=2)
    err = (_interior(build_flow(FlowConfig())(a, b)) - torch.tensor([2.25, -1.75])).norm(dim=-1)
    assert err.median() < 0.1 and (err < 0.3).float().mean() > 0.98


def test_warp_backward_undoes_a_shift():
    a, b = _shifted_pair(3.0, -2.0, seed=5)
    flow = torch.zeros(120, 160, 2)
    flow[..., 0], flow[..., 1] = 3.0, -2.0
    warped = warp_backward(b, flow)  # b(x + d) = a(x)
    torch.testing.assert_close(warped[:, 4:-4, 4:-4], a[:, 4:-4, 4:-4], atol=1e-5, rtol=0)


def test_photometric_residual_separates_matches_from_unrelated_texture():
    a, b = _shifted_pair(3.0, -2.0, seed=6)
    flow = torch.zeros(120, 160, 2)
    flow[..., 0], flow[..., 1] = 3.0, -2.0
    b_occluded = b.clone()
    b_occluded[:, 40:90, 50:120] = to_rgb_float(_texture(50, 70, 99))  # unrelated patch in image 1
    rho_ok = photometric_residual(a, (b + 0.1).clamp(0, 1), flow, 5.0)  # brightness offset is no mismatch
    rho_occ = photometric_residual(a, b_occluded, flow, 5.0)
    assert rho_ok[10:-10, 10:-10].max() < 0.1
    # Pixels whose match lands inside the patch (x + d in [50, 120) x [40, 90)) by 3 window stds.
    assert (rho_occ[57:77, 62:102] > 0.5).float().mean() > 0.95
    black = torch.zeros(3, 30, 40)
    assert photometric_residual(black, black, torch.zeros(30, 40, 2), 5.0).abs().max() == 0


def test_photometric_check_marks_occluded_flow_nan():
    a, b = _shifted_pair(3.0, -2.0, seed=7)
    b = b.clone()
    b[:, 40:90, 50:120] = to_rgb_float(_texture(50, 70, 98))
    checked = build_flow(FlowConfig())(a, b)
    bare = build_flow(FlowConfig(photometric_max=None))(a, b)
    assert torch.isfinite(bare).all()
    nan = torch.isnan(checked).any(-1)
    assert nan[57:77, 62:102].float().mean() > 0.85  # the occluded content (see above); DIS may still find stray matches
    assert nan[:30, :].float().mean() < 0.02  # far from the patch everything is kept
    keep = ~nan
    torch.testing.assert_close(checked[keep], bare[keep])


def test_window_mean_paths_agree():
    from g2sr_core.flow import _window_mean, _window_mean_torch

    maps = torch.rand(3, 37, 53)
    torch.testing.assert_close(_window_mean(maps, 2.5), _window_mean_torch(maps, 2.5), atol=1e-5, rtol=0)


@pytest.mark.parametrize("sigma", [2.5, 5.0, 9.0])
def test_window_is_almost_gaussian_with_the_requested_std(sigma):
    """The box cascade's impulse response: sums to 1, centred, std within 0.25 px of sigma, and its
    profile within a few % of the peak of a Gaussian of that std (what the check's window statistics assume)."""
    from g2sr_core.flow import _window_mean_torch, box_widths

    assert all(k % 2 == 1 for k in box_widths(sigma))
    n = 81
    impulse = torch.zeros(1, n, n, dtype=torch.float64)
    impulse[0, n // 2, n // 2] = 1.0
    w = _window_mean_torch(impulse, sigma)[0]
    assert abs(float(w.sum()) - 1.0) < 1e-9
    x = torch.arange(n, dtype=torch.float64) - n // 2
    profile = w.sum(0)  # separable: the 1-D window
    assert abs(float((profile * x).sum())) < 1e-9
    std = float((profile * x * x).sum().sqrt())
    assert abs(std - sigma) < 0.25
    gauss = torch.exp(-0.5 * (x / std) ** 2)  # the shape: a Gaussian of the cascade's own std
    gauss /= gauss.sum()
    assert float((profile - gauss).abs().max()) < 0.08 * float(gauss.max())  # three boxes: 5-7 %
    flat = torch.full((1, 20, 30), 0.3, dtype=torch.float64)
    torch.testing.assert_close(_window_mean_torch(flat, sigma), flat)


@pytest.mark.parametrize("preset", ["ultrafast", "fast", "medium"])
def test_presets_run_on_odd_sizes(preset):
    a, b = _shifted_pair(3.0, 1.0, h=77, w=101, seed=4)
    fwd = build_flow(FlowConfig(dis_preset=preset, photometric_max=None))(a, b)
    assert fwd.shape == (77, 101, 2) and torch.isfinite(fwd).all()
    assert (_interior(fwd, 12).median(0).values - torch.tensor([3.0, 1.0])).norm() < 0.5


def test_black_images_give_finite_flow():
    black = torch.zeros(3, 64, 80)
    fwd, bwd = flow_forward_backward(build_flow(FlowConfig()), black, black)
    assert torch.isfinite(fwd).all() and torch.isfinite(bwd).all()
    assert fwd.abs().max() < 1e-3


def test_size_mismatch_and_bad_shapes_raise():
    est = build_flow(FlowConfig())
    with pytest.raises(ValueError, match="differ"):
        est(torch.rand(3, 40, 50), torch.rand(3, 40, 52))
    with pytest.raises(ValueError, match="differ"):
        flow_forward_backward(est, torch.rand(3, 40, 50), torch.rand(3, 41, 50))
    with pytest.raises(ValueError):
        est(torch.rand(40, 50), torch.rand(40, 50))


def test_config_errors():
    with pytest.raises(ValueError, match="unknown flow method"):
        build_flow(FlowConfig(method="raft"))
    with pytest.raises(ValueError, match="preset"):
        build_flow(FlowConfig(dis_preset="slow"))
    with pytest.raises(ValueError):
        build_flow(FlowConfig(photometric_sigma=0.0))
    with pytest.raises(ValueError):
        build_flow(FlowConfig(variational_alpha=0.0))
    with pytest.raises(ValueError):
        build_flow(FlowConfig(finest_scale=-1))


def test_registry_is_pluggable(monkeypatch):
    calls = []

    def constant(config: FlowConfig):
        def estimate(image0, image1):
            calls.append(config.method)
            return torch.ones(image0.shape[1], image0.shape[2], 2)

        return estimate

    monkeypatch.setitem(flow_mod.FLOW_ESTIMATORS, "constant", constant)
    est = build_flow(FlowConfig(method="constant", photometric_max=None))
    fwd, bwd = flow_forward_backward(est, torch.rand(3, 8, 9), torch.rand(3, 8, 9))
    assert calls == ["constant", "constant"] and fwd.shape == (8, 9, 2)


def test_flows_go_to_the_device_asked_for(monkeypatch):
    """device=None: the images' device; otherwise the given one (the pipeline keeps DIS's flows on the host
    for trackable_blocks and moves them once), for DIS and for any other estimator."""
    from g2sr_core.flow import flows_forward_backward

    a, b = _shifted_pair(2.0, 1.0, seed=4)
    dis = build_flow(FlowConfig())
    (fwd, bwd), = flows_forward_backward(dis, [(a, b)])
    assert fwd.device.type == bwd.device.type == "cpu"
    (mf, mb), = flows_forward_backward(dis, [(a, b)], device="meta")
    assert mf.device.type == mb.device.type == "meta" and mf.shape == fwd.shape

    monkeypatch.setitem(flow_mod.FLOW_ESTIMATORS, "ones", lambda config: lambda i0, i1: torch.ones(i0.shape[1], i0.shape[2], 2))
    other = build_flow(FlowConfig(method="ones", photometric_max=None))
    (of, ob), = flows_forward_backward(other, [(a, b)], device="meta")
    assert of.device.type == ob.device.type == "meta"


def test_several_pairs_at_once_match_one_pair_at_a_time(monkeypatch):
    """flows_forward_backward (3-view: a middle image shared by two pairs) = flow_forward_backward per pair."""
    from g2sr_core.flow import flows_forward_backward

    a, b = _shifted_pair(3.0, -2.0, seed=8)
    c = torch.roll(b, shifts=(2, -3), dims=(1, 2))
    est = build_flow(FlowConfig())
    for parallel in (True, False):
        monkeypatch.setattr(flow_mod, "PARALLEL_FORWARD_BACKWARD", parallel)
        got = flows_forward_backward(est, [(a, b), (b, c)])
        assert len(got) == 2
        for (fwd, bwd), (x, y) in zip(got, [(a, b), (b, c)]):
            torch.testing.assert_close(fwd, est(x, y), equal_nan=True, rtol=0, atol=0)
            torch.testing.assert_close(bwd, est(y, x), equal_nan=True, rtol=0, atol=0)
    with pytest.raises(ValueError, match="differ in size"):
        flows_forward_backward(est, [(a, b), (b, torch.rand(3, 10, 10))])
    assert flows_forward_backward(est, []) == []


def test_fast_forward_backward_matches_two_estimator_calls(monkeypatch):
    """The CPU fast path (greys made once, both directions on the pool) gives the estimator's own flows."""
    a, b = _shifted_pair(3.0, -2.0, seed=8)
    b = b.clone()
    b[:, 40:90, 50:120] = to_rgb_float(_texture(50, 70, 97))  # some NaN from the photometric check
    for config in (FlowConfig(), FlowConfig(photometric_max=None), FlowConfig(dis_preset="fast")):
        est = build_flow(config)
        ref = est(a, b), est(b, a)
        for parallel in (True, False):
            monkeypatch.setattr(flow_mod, "PARALLEL_FORWARD_BACKWARD", parallel)
            fwd, bwd = flow_forward_backward(est, a, b)
            assert fwd.dtype == torch.float32 and fwd.shape == (120, 160, 2)
            torch.testing.assert_close(fwd, ref[0], equal_nan=True, rtol=0, atol=0)
            torch.testing.assert_close(bwd, ref[1], equal_nan=True, rtol=0, atol=0)
        if config.photometric_max is not None:
            assert torch.isnan(fwd).any()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_images_get_the_cpu_flows_on_their_device():
    """DIS runs on the CPU either way: CUDA images take the same pooled path, the flows come back to CUDA."""
    from g2sr_core.flow import flows_forward_backward

    a, b = _shifted_pair(3.0, -2.0, seed=8)
    est = build_flow(FlowConfig())
    cpu = flows_forward_backward(est, [(a, b)])[0]
    gpu = flows_forward_backward(est, [(a.cuda(), b.cuda())])[0]
    for c, g in zip(cpu, gpu):
        assert g.device.type == "cuda"
        torch.testing.assert_close(g.cpu(), c, equal_nan=True, rtol=0, atol=0)


def test_photometric_residual_cpu_path_matches_torch_maths():
    """The OpenCV path equals the torch formulation (warp_backward + window mean) up to remap's 1/32 px grid."""
    from g2sr_core.flow import _PHOTOMETRIC_VAR_FLOOR, _grey, _window_mean_torch

    a, b = _shifted_pair(2.25, -1.5, seed=9)
    g = torch.Generator().manual_seed(0)
    flow = torch.empty(120, 160, 2)
    flow[..., 0], flow[..., 1] = 2.25, -1.5
    flow += 0.3 * torch.randn(120, 160, 2, generator=g)  # sub-pixel, non-uniform
    g0, g1 = _grey(a), _grey(b)
    w1 = warp_backward(g1[None], flow)[0]
    e = w1 - g0
    m = _window_mean_torch(torch.stack([e, e * e, g0, g0 * g0, w1, w1 * w1]), 5.0)
    var = lambda i: (m[i + 1] - m[i] ** 2).clamp_min(0.0)  # noqa: E731
    expected = var(0) / (var(2) + var(4) + _PHOTOMETRIC_VAR_FLOOR)
    rho = photometric_residual(a, b, flow, 5.0)
    assert rho.shape == (120, 160) and rho.dtype == torch.float32
    assert (rho - expected).abs().max() < 0.02 and (rho - expected).abs().mean() < 2e-3


def test_photometric_residual_scratch_buffers_do_not_leak_between_calls_threads_or_sizes():
    """The CPU path reuses per-thread work buffers: a returned residual must survive later calls, two
    threads checking at once must get what one thread alone gets, and a new image size must not reuse
    the old buffers."""
    from concurrent.futures import ThreadPoolExecutor

    pairs = [_shifted_pair(1.0, 0.5, seed=s) for s in (3, 4)]
    flows = [torch.full((120, 160, 2), 0.75) for _ in pairs]
    flows[1][40:60, 50:80] = float("nan")
    alone = [photometric_residual(a, b, f, 5.0) for (a, b), f in zip(pairs, flows)]
    assert not torch.equal(alone[0], alone[1])
    first = alone[0].clone()
    photometric_residual(*pairs[1], flows[1], 5.0)
    assert torch.equal(alone[0], first)  # not a view of the buffer the next call overwrote
    with ThreadPoolExecutor(2) as pool:
        for _ in range(3):
            both = list(pool.map(lambda i: photometric_residual(*pairs[i], flows[i], 5.0), [0, 1]))
            assert all(torch.equal(x, y) for x, y in zip(both, alone))
    small = photometric_residual(pairs[0][0][:, :64, :96], pairs[0][1][:, :64, :96], flows[0][:64, :96].contiguous(), 5.0)
    assert small.shape == (64, 96) and torch.isfinite(small).all()
    assert torch.equal(photometric_residual(*pairs[0], flows[0], 5.0), alone[0])


def test_grey_cpu_path_matches_torch_including_nan_and_out_of_range():
    from g2sr_core.flow import _grey, _grey_np

    img = torch.rand(3, 31, 47, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(torch.from_numpy(_grey_np(img)), _grey(img), atol=1e-6, rtol=0)
    bad = img.clone()
    bad[0, 3, 4], bad[1, 5, 6], bad[2, 7, 8] = float("nan"), 1.7, -0.4  # clamped (NaN -> 0) first
    out = _grey_np(bad)
    assert np.isfinite(out).all()
    torch.testing.assert_close(torch.from_numpy(out), _grey(bad), atol=1e-6, rtol=0)


def test_a_tiny_image_changes_no_later_flow_and_one_dis_refuses_is_a_clear_error():
    dis = DISFlow()
    g0, g1 = (_texture(120, 160, s)[..., 0].copy() for s in (0, 1))  # grey uint8
    before = dis.calc_grey(g0, g1)
    tiny = _texture(16, 16, 2)[..., 0].copy()
    dis.calc_grey(tiny, tiny)  # DIS lowers its finest scale for this one and would keep it
    np.testing.assert_array_equal(dis.calc_grey(g0, g1), before)
    with pytest.raises(ValueError, match="DIS flow cannot work on 8x8 images"):
        dis.calc_grey(_texture(8, 8, 3)[..., 0].copy(), _texture(8, 8, 4)[..., 0].copy())
    np.testing.assert_array_equal(dis.calc_grey(g0, g1), before)
