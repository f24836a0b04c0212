"""Reconstructor: 2/3 rendered views of the synthetic room -> surfels on the true surface."""
import math

import numpy as np
import pytest
import torch

from g2sr_core.metrics import depth_metrics
from g2sr_core.pipeline import Reconstructor, ReconstructorConfig, override_config
from g2sr_core.render import render_surfels
from g2sr_core.synthetic import make_sequence
from g2sr_core.types import Camera

W, H, GAP = 256, 192, 4


@pytest.fixture(scope="module")
def frames():
    return make_sequence(num_frames=2 * GAP + 1, width=W, height=H, seed=3)


@pytest.fixture(scope="module")
def reconstructor():
    return Reconstructor(ReconstructorConfig())


def _camera(f) -> Camera:
    return Camera(torch.from_numpy(f.K), torch.from_numpy(f.T_world_cam), f.rgb.shape[1], f.rgb.shape[0])


def _score(surfels, frame):
    r = render_surfels(_camera(frame), surfels)
    return depth_metrics(r.depth.numpy(), r.opacity.numpy(), frame.depth)


def test_two_views_reconstruct_the_surface_seen_from_a_third(frames, reconstructor):
    ctx = [frames[0], frames[GAP]]
    out = reconstructor.reconstruct([f.rgb for f in ctx], [_camera(f) for f in ctx])
    assert set(out.timings_ms) == {"detect", "flow", "track", "triangulate", "total"}
    assert 0 < out.num_tracked <= out.num_detected
    assert len(out.surfels) > 0.5 * out.num_tracked and bool(out.surfels.valid.all())
    m = _score(out.surfels, frames[GAP // 2])  # the target between the two context views
    assert m.abs_rel < 0.03 and m.delta_125 > 0.98 and m.coverage > 0.6, m  # measured 1.9 %, 70 % (256 x 192)


@pytest.mark.parametrize("mode", ["joint", "pairs"])
def test_three_views_both_modes(frames, mode):
    rec = Reconstructor(ReconstructorConfig(three_view_mode=mode))
    ctx = [frames[0], frames[GAP], frames[2 * GAP]]
    out = rec.reconstruct([f.rgb for f in ctx], [_camera(f) for f in ctx])
    n_ref = W // 8 * (H // 8) * 4
    # pairs detects in views 0 and 1 (two references); joint only in view 0
    assert out.num_detected > n_ref if mode == "pairs" else out.num_detected <= n_ref
    for target in (GAP // 2, GAP + GAP // 2):
        m = _score(out.surfels, frames[target])
        assert m.abs_rel < 0.035 and m.delta_125 > 0.98 and m.coverage > 0.6, (mode, target, m)  # measured 1.5-2.4 %, 73-82 %


@pytest.mark.parametrize("views,mode", [(2, "joint"), (3, "joint"), (3, "pairs")])
def test_blocks_that_cannot_track_are_not_decoded_and_nothing_else_changes(frames, views, mode, monkeypatch):
    """The detector skips the blocks trackable_blocks drops (the border ring at least): the same surfels
    as when every block is decoded, from fewer detections. The grid detector, whose blocks are exactly
    independent on any machine (the learned one's are to the GEMM's rounding: test_detect)."""
    import g2sr_core.pipeline as P

    rec = Reconstructor(ReconstructorConfig(detector="grid", three_view_mode=mode))
    ctx = [frames[0], frames[GAP], frames[2 * GAP]][:views]
    args = [f.rgb for f in ctx], [_camera(f) for f in ctx]
    skipping = rec.reconstruct(*args)
    monkeypatch.setattr(P, "trackable_blocks", lambda flow, s, m: torch.ones(flow.shape[0] // s, flow.shape[1] // s, dtype=torch.bool))
    every = rec.reconstruct(*args)
    refs = 2 if mode == "pairs" else 1
    border_ring = refs * 4 * 2 * (W // 8 + H // 8 - 2)  # T = 4 splats per block, never trackable
    assert skipping.num_detected <= every.num_detected - border_ring, (skipping.num_detected, every.num_detected)
    assert skipping.num_tracked == every.num_tracked > 0
    for name in ("means", "quats", "scales", "colors", "opacities", "residual"):
        assert torch.equal(getattr(skipping.surfels, name), getattr(every.surfels, name)), name


def test_sizes_not_divisible_by_the_block_are_cropped_with_intrinsics_kept(frames, reconstructor):
    ctx = [frames[0], frames[GAP]]
    imgs = [f.rgb[:190, :250] for f in ctx]  # 250 x 190: neither a multiple of 8
    cams = [Camera(torch.from_numpy(f.K), torch.from_numpy(f.T_world_cam), 250, 190) for f in ctx]
    out = reconstructor.reconstruct(imgs, cams)
    assert all(c.width % 8 == 0 and c.height % 8 == 0 for c in out.cameras)
    m = _score(out.surfels, frames[GAP // 2])
    assert m.abs_rel < 0.03 and m.coverage > 0.55, m  # measured 2.1 %, 64 %: as good as the uncropped window


def test_bad_windows_raise_clear_errors(frames, reconstructor):
    f0, f1 = frames[0], frames[GAP]
    cams = [_camera(f0), _camera(f1)]
    with pytest.raises(ValueError, match="2 or 3 views"):
        reconstructor.reconstruct([f0.rgb], cams[:1])
    with pytest.raises(ValueError, match="images but"):
        reconstructor.reconstruct([f0.rgb, f1.rgb], cams[:1])
    with pytest.raises(ValueError, match="view 1: image is"):
        reconstructor.reconstruct([f0.rgb, f1.rgb[:100]], cams)
    chw = torch.from_numpy(f1.rgb).permute(2, 0, 1)  # [3, H, W] is accepted, so its size is read as such
    with pytest.raises(ValueError, match=f"view 1: image is {W}x{H - 8} but its camera is {W}x{H}"):
        reconstructor.reconstruct([f0.rgb, chw[:, : H - 8]], cams)
    with pytest.raises(ValueError, match="view 1: expected a Camera .* got tuple"):
        reconstructor.reconstruct([f0.rgb, f1.rgb], [cams[0], (cams[1].K, cams[1].T_world_cam)])
    small = Camera(cams[1].K, cams[1].T_world_cam, W, H - 8)
    with pytest.raises(ValueError, match="one size"):
        reconstructor.reconstruct([f0.rgb, f1.rgb[: H - 8]], [cams[0], small])
    T = torch.from_numpy(f1.T_world_cam).clone()
    T[0, 3] = math.nan
    with pytest.raises(ValueError, match="non-finite"):
        reconstructor.reconstruct([f0.rgb, f1.rgb], [cams[0], Camera(cams[1].K, T, W, H)])
    far = [Camera(c.K, c.T_world_cam.clone(), W, H) for c in cams]
    for c in far:  # a UTM-framed map: float32 resolves half a metre there, so this would be garbage, not surfels
        c.T_world_cam[:3, 3] += torch.tensor([4.5e5, 5.3e6, 0.0], dtype=c.T_world_cam.dtype)
    with pytest.raises(ValueError, match="view 0: camera is 5.3e\\+06 m from the world origin .* local map frame"):
        reconstructor.reconstruct([f0.rgb, f1.rgb], far)
    K = cams[1].K.clone()
    K[0, 0], K[1, 1] = -K[0, 0], -K[1, 1]  # a mirrored camera: every depth would come out wrong
    with pytest.raises(ValueError, match="view 1: focal lengths must be positive"):
        reconstructor.reconstruct([f0.rgb, f1.rgb], [cams[0], Camera(K, cams[1].T_world_cam, W, H)])
    # a column-major K and a transposed pose reconstructed silently wrong (109 % AbsRel) or empty
    with pytest.raises(ValueError, match="view 1: K is not a pinhole matrix"):
        reconstructor.reconstruct([f0.rgb, f1.rgb], [cams[0], Camera(cams[1].K.T.contiguous(), cams[1].T_world_cam, W, H)])
    with pytest.raises(ValueError, match="view 0: T_world_cam is not a rigid transform"):
        reconstructor.reconstruct([f0.rgb, f1.rgb], [Camera(cams[0].K, cams[0].T_world_cam.T.contiguous(), W, H), cams[1]])
    tiny = [Camera(c.K, c.T_world_cam, 15, 15) for c in cams]
    # cropped to the 8-px block: no pixel is 8 px (the default margin) from both borders
    with pytest.raises(ValueError, match="border_margin_px 8 leaves no pixel of a 8x8 image to track"):
        reconstructor.reconstruct([f0.rgb[:15, :15], f1.rgb[:15, :15]], tiny)
    with pytest.raises(ValueError, match="DIS flow cannot work on 8x8 images"):  # where the margin allows it
        Reconstructor(ReconstructorConfig(detector="grid", border_margin_px=0.0)).reconstruct([f0.rgb[:15, :15], f1.rgb[:15, :15]], tiny)
    huge = Reconstructor(ReconstructorConfig(detector="grid", border_margin_px=1e300))  # finite: valid as a setting
    with pytest.raises(ValueError, match=f"border_margin_px 1e\\+300 leaves no pixel of a {W}x{H} image to track \\(at most"):
        huge.reconstruct([f0.rgb, f1.rgb], cams)


def test_a_uniform_view_gives_no_surfels(frames, reconstructor):
    """A capped lens or a black frame: no correspondence, so no surfel (two constant images triangulated
    into hundreds of valid phantom surfels)."""
    f0, f1 = frames[0], frames[GAP]
    for value in (0, 128):
        flat = np.full_like(f1.rgb, value)
        out = reconstructor.reconstruct([f0.rgb, flat], [_camera(f0), _camera(f1)])
        assert len(out.surfels) == 0 and out.uniform_views == (1,)  # named, so callers can say why the window is empty
        assert {"detect", "flow", "track", "triangulate", "total"} <= set(out.timings_ms)  # every stage, skipped at 0
        assert out.timings_ms["triangulate"] == 0.0
        out = reconstructor.reconstruct([flat, flat.copy()], [_camera(f0), _camera(f1)])
        assert len(out.surfels) == 0 and out.uniform_views == (0, 1)
    out = reconstructor.reconstruct([f0.rgb, f1.rgb], [_camera(f0), _camera(f1)])
    assert len(out.surfels) > 1000 and out.uniform_views == ()


def test_zero_baseline_gives_no_surfels_and_no_error(frames, reconstructor):
    f0 = frames[0]
    out = reconstructor.reconstruct([f0.rgb, f0.rgb.copy()], [_camera(f0), _camera(f0)])
    assert len(out.surfels) == 0



def test_only_tracked_splats_are_triangulated_with_the_same_surfels(frames, reconstructor, monkeypatch):
    """Splats tracked into no other view are left out of the solve; the surfels are those of solving all."""
    import g2sr_core.pipeline as pipeline

    f0, f1 = frames[0], frames[GAP]
    imgs, cams = [f0.rgb, f1.rgb], [_camera(f0), _camera(f1)]
    solved, full = [], []
    real = pipeline.triangulate_surfels

    def spy(cameras, means2d, covs2d, affines, valid, colors, opacities, config):
        solved.append(valid)
        return real(cameras, means2d, covs2d, affines, valid, colors, opacities, config)

    monkeypatch.setattr(pipeline, "triangulate_surfels", spy)
    out = reconstructor.reconstruct(imgs, cams)
    assert solved[0][1].all() and 0 < solved[0].shape[1]  # every splat solved has its tracked view
    # the same window with nothing left out: wrap the tracker so that every splat looks tracked...
    real_track = pipeline.track_splats

    def track_all(*args, **kwargs):
        t = real_track(*args, **kwargs)
        full.append(t.valid.clone())
        t.valid[:] = True  # ...except that the solver is told which views are really valid below
        return t

    monkeypatch.setattr(pipeline, "track_splats", track_all)
    monkeypatch.setattr(pipeline, "triangulate_surfels",
                        lambda c, m, S, A, v, col, op, cfg: real(c, m, S, A, torch.stack([v[0], full[0]]), col, op, cfg))
    everything = reconstructor.reconstruct(imgs, cams)
    assert (~full[0]).any()  # some splats were untracked, so the first call did leave some out
    assert len(out.surfels) == len(everything.surfels) > 0
    # equal up to float32 rounding (eager transcendental functions differ in the last bit between
    # vectorised and tail elements, and the splats sit at other positions of the batch)
    torch.testing.assert_close(out.surfels.means, everything.surfels.means, rtol=0, atol=1e-6)
    torch.testing.assert_close(out.surfels.scales, everything.surfels.scales, rtol=1e-5, atol=1e-7)


def test_a_window_where_nothing_tracks_gives_no_surfels_and_no_error(frames, reconstructor, monkeypatch):
    import g2sr_core.pipeline as pipeline

    real_track = pipeline.track_splats

    def track_none(*args, **kwargs):
        t = real_track(*args, **kwargs)
        t.valid[:] = False
        return t

    monkeypatch.setattr(pipeline, "track_splats", track_none)
    f0, f1 = frames[0], frames[GAP]
    out = reconstructor.reconstruct([f0.rgb, f1.rgb], [_camera(f0), _camera(f1)])
    assert len(out.surfels) == 0 and out.num_tracked == 0

@pytest.mark.parametrize(
    "changes, match",
    [
        ({"detector": "sift"}, "detector must be"),
        ({"three_view_mode": "all"}, "three_view_mode must be"),
        ({"fb_threshold_px": 0.0}, "fb_threshold_px"),
        ({"border_margin_px": -1.0}, "border_margin_px"),
        ({"border_margin_px": math.nan}, "border_margin_px must be >= 0 and finite"),
        ({"border_margin_px": math.inf}, "border_margin_px must be >= 0 and finite"),
        ({"fb_threshold_px": math.nan}, "fb_threshold_px must be > 0 and finite"),
        ({"min_splat_opacity": -0.1}, "min_splat_opacity must be in"),
        ({"min_splat_opacity": 1.0}, "min_splat_opacity must be in"),
        ({"min_splat_opacity": math.nan}, "min_splat_opacity must be in"),
        ({"block_size": 1}, "block_size"),
        ({"block_size": 100000}, "block_size must be 2..64"),
        ({"block_size": 8, "splats_per_block": 65}, "splats_per_block 1..block_size"),
        ({"flow_finest_scale": -1}, "flow_finest_scale"),
        ({"block_size": 8.0}, "block_size must be an integer, got 8.0"),  # looked for "detector_s8.0_t4.pt"
        ({"flow_finest_scale": 1.5}, "flow_finest_scale must be an integer"),
        ({"splats_per_block": True}, "splats_per_block must be an integer, got True"),
    ],
)
def test_config_is_validated(changes, match):
    with pytest.raises(ValueError, match=match):
        Reconstructor(ReconstructorConfig(**changes))


def test_override_config_reads_settings_by_field_type():
    base = ReconstructorConfig()
    c = override_config(base, ["fb_threshold_px=2", "triangulation.min_parallax_deg=1", "flow_finest_scale=0",
                               "detector_bf16=false", "three_view_mode=joint", "weights_path=none"])
    assert (c.fb_threshold_px, c.triangulation.min_parallax_deg, c.flow_finest_scale) == (2.0, 1.0, 0)
    assert (c.detector_bf16, c.three_view_mode, c.weights_path) == (False, "joint", None)
    assert base.fb_threshold_px == 3.0 and base.triangulation.min_parallax_deg == 0.5  # a copy
    assert override_config(c, ["flow_finest_scale=none"]).flow_finest_scale is None
    with pytest.raises(ValueError, match="unknown setting 'nope'; settable: .*triangulation.max_stretch"):
        override_config(base, ["nope=1"])
    with pytest.raises(ValueError, match="cannot read 'x' as float"):
        override_config(base, ["fb_threshold_px=x"])
    with pytest.raises(ValueError, match="not NAME=VALUE"):
        override_config(base, ["fb_threshold_px"])
    with pytest.raises(ValueError, match="fb_threshold_px must be > 0"):  # validated
        override_config(base, ["fb_threshold_px=0"])
    with pytest.raises(ValueError, match="min_parallax_deg must be in"):  # the triangulation's settings too
        override_config(base, ["triangulation.min_parallax_deg=-1"])


def test_full_resolution_flow_is_selectable(frames, reconstructor):
    rec = Reconstructor(ReconstructorConfig(flow_finest_scale=0))
    assert rec.flow.estimator._instance().getFinestScale() == 0
    assert reconstructor.flow.estimator._instance().getFinestScale() == 1  # DIS medium's
    ctx = [frames[0], frames[GAP]]
    m = _score(rec.reconstruct([f.rgb for f in ctx], [_camera(f) for f in ctx]).surfels, frames[GAP // 2])
    assert m.abs_rel < 0.03 and m.coverage > 0.6, m


def test_grid_detector_is_selectable_and_needs_no_weights(frames):
    rec = Reconstructor(ReconstructorConfig(detector="grid", weights_path="/nonexistent.pt"))
    ctx = [frames[0], frames[GAP]]
    out = rec.reconstruct([f.rgb for f in ctx], [_camera(f) for f in ctx])
    assert np.isfinite(_score(out.surfels, frames[GAP // 2]).abs_rel)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(frames, reconstructor):
    ctx = [frames[0], frames[GAP]]
    cpu = reconstructor.reconstruct([f.rgb for f in ctx], [_camera(f) for f in ctx])
    gpu = Reconstructor(ReconstructorConfig(device="cuda")).reconstruct([f.rgb for f in ctx], [_camera(f) for f in ctx])
    assert gpu.surfels.means.device.type == "cuda"
    assert abs(len(gpu.surfels) - len(cpu.surfels)) <= 0.03 * len(cpu.surfels)  # fp16 detector on CUDA
    m_cpu, m_gpu = _score(cpu.surfels, frames[GAP // 2]), _score(gpu.surfels.to("cpu"), frames[GAP // 2])
    assert abs(m_gpu.abs_rel - m_cpu.abs_rel) < 0.005 and abs(m_gpu.coverage - m_cpu.coverage) < 0.03


def test_sliding_pairs_windows_reuse_the_shared_pair(frames):
    rec = Reconstructor(ReconstructorConfig(three_view_mode="pairs"))
    a, b, c, d = frames[0], frames[GAP // 2], frames[GAP], frames[GAP + GAP // 2]
    first = rec.reconstruct([f.rgb for f in (a, b, c)], [_camera(f) for f in (a, b, c)], keys=["a", "b", "c"])
    assert len(first.new_surfels) == len(first.surfels)
    second = rec.reconstruct([f.rgb for f in (b, c, d)], [_camera(f) for f in (b, c, d)], keys=["b", "c", "d"])
    fresh = Reconstructor(ReconstructorConfig(three_view_mode="pairs")).reconstruct(
        [f.rgb for f in (b, c, d)], [_camera(f) for f in (b, c, d)])
    # the (b, c) problem came from the cache: same window result, only (c, d) is new
    assert torch.equal(second.surfels.means, fresh.surfels.means)
    assert 0 < len(second.new_surfels) < len(second.surfels)
    n_bc = len(second.surfels) - len(second.new_surfels)
    assert torch.equal(second.surfels.means[:n_bc], first.surfels.means[len(first.surfels) - n_bc:])
    assert second.num_detected == fresh.num_detected
    rec.clear_cache()
    again = rec.reconstruct([f.rgb for f in (b, c, d)], [_camera(f) for f in (b, c, d)], keys=["b", "c", "d"])
    assert len(again.new_surfels) == len(again.surfels)
    with pytest.raises(ValueError, match="keys"):
        rec.reconstruct([a.rgb, b.rgb], [_camera(a), _camera(b)], keys=["a"])


def test_warm_up_runs_every_kernel_and_is_skipped_when_nothing_compiles(reconstructor, monkeypatch):
    import g2sr_core.compiled as LK

    assert reconstructor.warm_up() == 0.0  # tests/conftest.py turns compiling off
    monkeypatch.setenv(LK.COMPILE_ENV, "1")
    monkeypatch.setattr(LK.Kernels, "_compiled", {})
    monkeypatch.setattr(LK.Kernels, "_failed", {})
    monkeypatch.setattr(LK, "compile_kernel", lambda fn, name: fn)  # stands in for the (slow) real compiler
    assert reconstructor.warm_up(3) > 0.0
    assert set(LK.Kernels._compiled) == {
        "g2sr_core.detect._encode_images",
        "g2sr_core.detect._decode_tokens",
        "g2sr_core.detect.decode_block_splats",
        "g2sr_core.triangulate.setup_problem",
        "g2sr_core.lm_kernels.normal_equations",
        "g2sr_core.lm_kernels.lm_iteration",
        "g2sr_core.triangulate.finish_problem",
        "g2sr_core.render._footprints",
        "g2sr_core.render._blend",
        "g2sr_core.render._finish",
    }


def test_a_cuda_device_the_machine_lacks_is_refused_by_index(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(ValueError, match=r"'cuda:3' requested but this machine has 1 CUDA device\(s\): cuda:0..cuda:0"):
        ReconstructorConfig(device="cuda:3").validate()
    for device in ("cuda", "cuda:0"):
        ReconstructorConfig(device=device).validate()


def test_stage_times_wait_for_the_reconstructions_own_gpu(monkeypatch):
    from g2sr_core.pipeline import _StageTimer

    waited = []
    monkeypatch.setattr(torch.cuda, "synchronize", lambda device=None: waited.append(device))
    timer = _StageTimer(torch.device("cuda:1"))
    with timer("flow"):
        pass
    assert waited == [torch.device("cuda:1")] * 2  # a bare synchronize() waits for cuda:0 only
    waited.clear()
    with _StageTimer(torch.device("cpu"))("flow"):
        pass
    assert waited == []


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_compiled_cuda_kernels_match_eager_cuda(frames, compiling, kernel_store):
    # the suite runs kernels eagerly (tests/conftest.py): this is the one check of the triton programs
    ctx = [frames[0], frames[GAP]]
    config = ReconstructorConfig(device="cuda")
    with compiling.eager_kernels():
        eager = Reconstructor(config).reconstruct([f.rgb for f in ctx], [_camera(f) for f in ctx])
    compiled = Reconstructor(config).reconstruct([f.rgb for f in ctx], [_camera(f) for f in ctx])
    assert compiling.Kernels.failed() == {}, compiling.Kernels.failed()
    assert compiling.Kernels._compiled  # the detector's and the triangulation's kernels did compile
    assert abs(len(compiled.surfels) - len(eager.surfels)) <= 0.01 * len(eager.surfels)
    m_eager, m_compiled = (_score(r.surfels.to("cpu"), frames[GAP // 2]) for r in (eager, compiled))
    assert abs(m_compiled.abs_rel - m_eager.abs_rel) < 0.002 and abs(m_compiled.coverage - m_eager.coverage) < 0.01
