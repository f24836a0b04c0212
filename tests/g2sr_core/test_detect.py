"""Splat detectors: held-out quality of the shipped weights, shapes, validity, errors, training CLI."""
from pathlib import Path

import pytest
import torch

from g2sr_core.detect import (
    WEIGHTS_DIR,
    DetectorConfig,
    GridDetector,
    LearnedDetector,
    SplatDetectorNet,
    build_detector,
    decode_splats,
    default_weights_path,
    load_detector_net,
    save_detector_weights,
)
from g2sr_core.raster2d import rasterize_splats2d

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "hololens-000"


def _render(sp, H, W, s):
    return rasterize_splats2d(sp.means[None], sp.covs[None], sp.colors[None], sp.opacities[None], H, W, s)


def _psnr(a, b):
    return float(10 * torch.log10(1.0 / ((a.clamp(0, 1) - b) ** 2).mean()))


SHIPPED_WEIGHTS = [default_weights_path(8, 4), WEIGHTS_DIR / "detector_s8_t4_large.pt"]


@pytest.mark.skipif(not (DATA / "color").is_dir(), reason="../shared/data/hololens-000 not available")
@pytest.mark.parametrize("weights", SHIPPED_WEIGHTS, ids=lambda p: p.name)
def test_learned_detector_on_held_out_frames_beats_grid(weights):
    from g2sr_core.train_detector import frame_paths, load_frame

    held = frame_paths(DATA, held_out=True)
    assert held and all(int(p.stem) % 10 == 0 for p in held)
    picks = [held[0], held[len(held) // 2], held[-1]]
    learned = build_detector(DetectorConfig(kind="learned", weights_path=str(weights)))
    grid = build_detector(DetectorConfig(kind="grid"))
    for path in picks:
        img = load_frame(path)[None]  # [1, 3, 384, 512]
        rgb_l, acc_l = _render(learned.detect(img)[0], 384, 512, 8)
        rgb_g, _ = _render(grid.detect(img)[0], 384, 512, 8)
        p_l, p_g = _psnr(rgb_l, img), _psnr(rgb_g, img)
        assert p_l >= 24.0, f"{path.name}: learned PSNR {p_l:.2f} dB"
        assert float((acc_l >= 0.5).float().mean()) >= 0.95, path.name
        assert p_l > p_g, f"{path.name}: learned {p_l:.2f} dB vs grid {p_g:.2f} dB"


@pytest.mark.parametrize("path", SHIPPED_WEIGHTS, ids=lambda p: p.name)
def test_shipped_weights_load_and_are_small(path):
    assert path.is_file(), f"shipped weights missing: {path}"
    assert path.stat().st_size <= 2 * 1024 * 1024
    net = load_detector_net(path, 8, 4)
    assert sum(p.numel() for p in net.parameters()) <= 500_000


def test_default_weights_are_the_small_network():
    """The default is the network distilled for CPUs without native bf16 (MODEL_CARD.md): a third of
    the large one's parameters or fewer."""
    small, large = (load_detector_net(p) for p in SHIPPED_WEIGHTS)
    assert small.arch == {"dim": 32, "conv_channels": [16, 32], "heads": 2, "ffn": 64}
    assert 3 * sum(p.numel() for p in small.parameters()) <= sum(p.numel() for p in large.parameters())


@pytest.mark.parametrize("s,T", [(8, 4), (4, 2), (16, 3), (8, 1)])
def test_network_shapes_and_splat_validity(s, T):
    torch.manual_seed(0)
    net = SplatDetectorNet(s, T).eval()
    assert sum(p.numel() for p in net.parameters()) <= 500_000
    H, W = 3 * s * 2, 5 * s
    x = torch.rand(2, 3, H, W)
    with torch.no_grad():
        raw = net(x)
    Hb, Wb = H // s, W // s
    assert raw.shape == (2, Hb, Wb, T, 10)
    # Large raw values stress the bounded activations.
    means, covs, colors, opac = decode_splats(raw * 20, s)
    N = Hb * Wb * T
    assert means.shape == (2, N, 2) and covs.shape == (2, N, 2, 2) and colors.shape == (2, N, 3) and opac.shape == (2, N)
    blk = torch.arange(N) // T
    block_uv = torch.stack([blk % Wb, blk // Wb], -1).float()  # [N, 2] (col, row)
    lo = block_uv * s - 0.5
    assert ((means >= lo) & (means <= lo + s)).all(), "centres must lie inside their block"
    torch.testing.assert_close(covs, covs.transpose(-1, -2))
    assert (torch.linalg.eigvalsh(covs.double()) > 0).all()
    assert ((colors >= 0) & (colors <= 1)).all() and ((opac >= 0) & (opac <= 1)).all()
    # Images are independent within a batch.
    with torch.no_grad():
        single = net(x[1:])
    torch.testing.assert_close(single, raw[1:], atol=1e-5, rtol=1e-4)


def test_grid_detector_layout_and_colours():
    img = torch.zeros(1, 3, 16, 24)
    img[:, 0, :, 12:] = 1.0  # right half red
    det = GridDetector(8, 4)
    sp = det.detect(img)[0]
    assert len(sp) == 2 * 3 * 4
    # Block (0, 0): sub-cell centres at 1.5 and 5.5 px.
    torch.testing.assert_close(sp.means[:4], torch.tensor([[1.5, 1.5], [5.5, 1.5], [1.5, 5.5], [5.5, 5.5]]))
    red = sp.colors[:, 0]
    assert torch.equal(red > 0.5, sp.means[:, 0] > 12)
    assert torch.allclose(sp.covs[:, 0, 1], torch.zeros(())) and (sp.covs[:, 0, 0] == sp.covs[:, 1, 1]).all()
    _, acc = _render(sp, 16, 24, 8)
    assert float(acc.min()) > 0.5


def test_learned_detector_returns_splats_per_image(tmp_path):
    torch.manual_seed(0)
    path = tmp_path / "d.pt"
    save_detector_weights(SplatDetectorNet(8, 4), path, {"steps": 0})
    det = build_detector(DetectorConfig(kind="learned", weights_path=str(path)))
    assert isinstance(det, LearnedDetector)
    out = det.detect(torch.rand(3, 3, 32, 48))
    assert len(out) == 3
    assert all(len(sp) == 4 * 6 * 4 and sp.means.dtype == torch.float32 for sp in out)
    black = det.detect(torch.zeros(1, 3, 32, 32))[0]
    for t in (black.means, black.covs, black.colors, black.opacities):
        assert torch.isfinite(t).all()
    shipped_black = build_detector(DetectorConfig()).detect(torch.zeros(1, 3, 32, 32))[0]
    assert torch.isfinite(shipped_black.covs).all() and torch.isfinite(shipped_black.colors).all()


def test_bad_inputs_and_weights(tmp_path):
    det = GridDetector(8, 4)
    with pytest.raises(ValueError, match="30x64"):
        det.detect(torch.rand(1, 3, 30, 64))
    with pytest.raises(ValueError, match="32x60"):
        SplatDetectorNet(8, 4)(torch.rand(1, 3, 32, 60))
    missing = tmp_path / "nope.pt"
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        build_detector(DetectorConfig(weights_path=str(missing)))
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"definitely not a torch checkpoint")
    with pytest.raises(ValueError, match="corrupt.pt"):
        build_detector(DetectorConfig(weights_path=str(corrupt)))
    wrong = tmp_path / "wrong.pt"
    torch.save({"hello": 1}, wrong)
    with pytest.raises(ValueError, match="wrong.pt"):
        build_detector(DetectorConfig(weights_path=str(wrong)))
    good = tmp_path / "s8t4.pt"
    save_detector_weights(SplatDetectorNet(8, 4), good)
    with pytest.raises(ValueError, match="splats_per_block=4"):
        build_detector(DetectorConfig(weights_path=str(good), splats_per_block=2))
    with pytest.raises(ValueError, match="block_size=8"):
        build_detector(DetectorConfig(weights_path=str(good), block_size=16))
    with pytest.raises(ValueError, match="kind"):
        build_detector(DetectorConfig(kind="superpixel"))


def test_weights_round_trip_is_close(tmp_path):
    torch.manual_seed(1)
    net = SplatDetectorNet(8, 4).eval()
    path = tmp_path / "rt.pt"
    save_detector_weights(net, path, {"steps": 3})
    loaded = load_detector_net(path, 8, 4).eval()
    x = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        a = decode_splats(net(x), 8)
        b = decode_splats(loaded(x), 8)
    for u, v in zip(a, b):
        torch.testing.assert_close(u, v, atol=5e-3, rtol=1e-2)  # fp16 storage


def test_training_cli_writes_loadable_weights_and_curve(tmp_path):
    from g2sr_core import train_detector

    out = tmp_path / "w" / "det.pt"
    rc = train_detector.main(["--steps", "3", "--batch", "2", "--crop", "32", "--out", str(out),
                              "--data", str(tmp_path / "no_data"), "--threads", "1", "--checkpoint-every", "2"])
    assert rc == 0
    assert (out.parent / "loss_curve.csv").read_text().count("\n") == 4  # header + 3 steps
    assert (out.parent / "loss_curve.png").stat().st_size > 0
    net = load_detector_net(out, 8, 4)
    assert sum(p.numel() for p in net.parameters()) <= 500_000


def test_training_cli_distils_a_smaller_network_from_a_teacher(tmp_path):
    from g2sr_core import train_detector

    out = tmp_path / "small.pt"
    rc = train_detector.main(["--steps", "2", "--batch", "2", "--crop", "32", "--out", str(out), "--data", str(tmp_path / "no_data"),
                              "--threads", "1", "--dim", "16", "--conv-channels", "8,16", "--heads", "2", "--ffn", "32",
                              "--teacher", str(default_weights_path(8, 4))])
    assert rc == 0
    net = load_detector_net(out, 8, 4)
    assert net.arch == {"dim": 16, "conv_channels": [8, 16], "heads": 2, "ffn": 32}
    assert torch.load(out, weights_only=True)["train_info"]["teacher"] == str(default_weights_path(8, 4))
    for bad in (["--dim", "30", "--heads", "4"], ["--conv-channels", "16"], ["--conv-channels", "a,b"], ["--heads", "0"]):
        with pytest.raises(SystemExit, match="divide"):
            train_detector.main(["--steps", "1", "--out", str(tmp_path / "x.pt"), *bad])


def test_distillation_loss_is_zero_for_the_same_splats_and_grows_with_the_gap():
    from g2sr_core.train_detector import distillation_loss

    torch.manual_seed(0)
    raw = torch.randn(1, 4, 5, 4, 10)
    same = decode_splats(raw, 8)
    assert float(distillation_loss(same, same, 8)) == 0.0
    near = decode_splats(raw + 0.1 * torch.randn_like(raw), 8)
    far = decode_splats(raw + 1.0 * torch.randn_like(raw), 8)
    assert 0.0 < float(distillation_loss(near, same, 8)) < float(distillation_loss(far, same, 8))


def test_ssim_is_one_for_identical_and_lower_for_noise():
    from g2sr_core.train_detector import detection_loss, procedural_images, ssim

    gen = torch.Generator().manual_seed(0)
    x = procedural_images(2, 48, gen)
    assert x.shape == (2, 3, 48, 48) and float(x.min()) >= 0 and float(x.max()) <= 1
    assert float(ssim(x, x)) == pytest.approx(1.0, abs=1e-5)
    noisy = (x + 0.2 * torch.randn(x.shape, generator=gen)).clamp(0, 1)
    assert float(ssim(x, noisy)) < 0.8
    assert float(detection_loss(x, x)) == pytest.approx(0.0, abs=1e-5)


@pytest.mark.parametrize("s,T,shipped", [(8, 4, True), (8, 4, False), (4, 2, False), (16, 3, False), (8, 1, False)])
def test_fast_inference_path_equals_module_path(s, T, shipped):
    """The inference decoder (folded attention as plain batched ops) equals the nn.MultiheadAttention
    module path used in training, on the shipped weights and on random weights."""
    torch.manual_seed(1)
    net = load_detector_net(default_weights_path(8, 4)) if shipped else SplatDetectorNet(s, T)
    if not shipped:  # random (non-trivial) head and norms so every folded term matters
        with torch.no_grad():
            for p in net.parameters():
                p.add_(0.1 * torch.randn_like(p))
    net.eval()
    img = torch.rand(2, 3, 6 * s, 8 * s)
    ref = net(img).detach()  # grad enabled: module path (nn.MultiheadAttention, LayerNorms)
    with torch.inference_mode():
        fast = net(img)
    with torch.no_grad():
        fast_ng = net(img)
    assert fast.shape == ref.shape
    assert torch.allclose(fast, ref, atol=1e-4, rtol=0), float((fast - ref).abs().max())
    assert torch.allclose(fast_ng, ref, atol=1e-4, rtol=0)
    # detections are ordinary (not inference-mode) tensors: callers may edit them in place
    det = LearnedDetector(net).detect(img)[0]
    det.means.add_(0.0)


@pytest.mark.parametrize("s,T", [(8, 4), (4, 2), (6, 4), (16, 3)])
def test_cell_colours_are_each_sub_cells_mean_colour(s, T):
    """The colour skip's input: splat t of a block gets the mean colour of its sub-cell (row t // gx, column
    t % gx of the block's gy x gx grid); whole-pixel cells by a box pool, fractional ones (16 px / 3) by
    area interpolation."""
    torch.manual_seed(3)
    net = SplatDetectorNet(s, T)
    img = torch.rand(2, 3, 5 * s, 7 * s)
    cells = net._cell_colours(img)  # [B, Hb*Wb, T, 3]
    assert cells.shape == (2, 5 * 7, T, 3)
    gx, gy = net.gx, net.gy
    for b, row, col, t in [(0, 0, 0, 0), (1, 4, 6, T - 1), (1, 2, 3, T // 2)]:
        got = cells[b, row * 7 + col, t]
        if s % gx == 0 and s % gy == 0:
            h, w = s // gy, s // gx
            y0, x0 = row * s + (t // gx) * h, col * s + (t % gx) * w
            want = img[b, :, y0:y0 + h, x0:x0 + w].mean((1, 2))
        else:
            area = torch.nn.functional.interpolate(img, size=(5 * gy, 7 * gx), mode="area")
            want = area[b, :, row * gy + t // gx, col * gx + t % gx]
        torch.testing.assert_close(got, want, rtol=0, atol=1e-6)


def test_compiled_encoder_and_decoder_match_eager(compiling):
    CK = compiling
    net = load_detector_net(default_weights_path(8, 4))
    imgs = torch.rand(2, 3, 96, 128, generator=torch.Generator().manual_seed(4))
    eager = LearnedDetector(net, compile_decoder=False, bf16_on_cpu=False).detect(imgs)
    det = LearnedDetector(net, compile_decoder=True, bf16_on_cpu=False)
    compiled = det.detect(imgs)  # the encoder runs image by image: a batch of 2 is the batch of each alone
    assert CK.Kernels.failed() == {}, CK.Kernels.failed()
    assert {"g2sr_core.detect._encode_images", "g2sr_core.detect._decode_tokens"} <= set(CK.Kernels._compiled)
    for b in range(2):
        alone = det.detect(imgs[b:b + 1])[0]
        for a, c, d in ((eager[b].means, compiled[b].means, alone.means), (eager[b].covs, compiled[b].covs, alone.covs),
                        (eager[b].colors, compiled[b].colors, alone.colors),
                        (eager[b].opacities, compiled[b].opacities, alone.opacities)):
            torch.testing.assert_close(a, c, atol=1e-4, rtol=1e-4)
            assert torch.equal(c, d)


def test_compiled_detector_kernels_see_one_image_per_call(monkeypatch):
    """Batches of 1 and 2 images (3-view pairs: both references, then in sliding windows only the new
    one) must share the compiled programs: dynamo specialises a size-1 dim, so the encoder gets one
    image at a time, and the decoding of splats one image's blocks at a time."""
    import g2sr_core.compiled as CK

    seen: dict[str, list] = {}
    run = CK.Kernels.run

    def spy(self, fn, n, *args):
        if fn.__name__ in ("_encode_images", "decode_block_splats"):
            seen.setdefault(fn.__name__, []).append(args[1].shape[0] if fn.__name__ == "_encode_images" else args[0].shape[0])
        return run(self, fn, n, *args)

    monkeypatch.setattr(CK.Kernels, "run", spy)
    det = LearnedDetector(load_detector_net(default_weights_path(8, 4)))
    imgs = torch.rand(2, 3, 48, 64, generator=torch.Generator().manual_seed(1))
    both, first = det.detect(imgs), det.detect(imgs[:1])
    assert seen == {"_encode_images": [1, 1, 1], "decode_block_splats": [48, 48, 48]}  # 6 x 8 blocks per image
    assert len(both) == 2 and torch.equal(both[0].means, first[0].means) and not torch.equal(both[0].means, both[1].means)


def test_detection_in_some_blocks_is_those_blocks_of_a_full_detection():
    """detect(images, blocks) returns the selected blocks' splats of a full pass, in block order: the
    decoder's blocks are independent (the pipeline skips blocks that cannot track)."""
    g = torch.Generator().manual_seed(3)
    imgs = torch.rand(2, 3, 48, 64, generator=g)
    blocks = torch.rand(2, 6, 8, generator=g) < 0.4
    blocks[1] = False  # an image with no block to decode
    for det in (LearnedDetector(load_detector_net(default_weights_path(8, 4)), compile_decoder=False, bf16_on_cpu=False),
                GridDetector(8, 4)):
        full, part = det.detect(imgs), det.detect(imgs, blocks)
        for b in range(2):
            rows = blocks[b].reshape(-1).repeat_interleave(4)  # splat index = block index * T + t
            assert len(part[b]) == int(rows.sum())
            for name in ("means", "covs", "colors", "opacities"):
                # the grid exactly; the network to the rounding of a GEMM over fewer rows (bit for bit on session 17's AVX2 box)
                tol = 0.0 if isinstance(det, GridDetector) else 1e-5
                torch.testing.assert_close(getattr(part[b], name), getattr(full[b], name)[rows], atol=tol, rtol=tol)
        assert len(part[1]) == 0 and part[1].covs.shape == (0, 2, 2)
    det = GridDetector(8, 4)
    for bad in (blocks[:1], blocks[:, :5], blocks.float()):
        with pytest.raises(ValueError, match="blocks must be a bool"):
            det.detect(imgs, bad)


def test_bf16_on_cpu_only_where_native(monkeypatch):
    import g2sr_core.detect as D

    net = load_detector_net(default_weights_path(8, 4))
    monkeypatch.setattr(D, "cpu_has_native_bf16", lambda: False)
    assert not LearnedDetector(net, bf16_on_cpu=True).bf16  # emulated bf16 would be slower: float32
    monkeypatch.setattr(D, "cpu_has_native_bf16", lambda: True)
    assert not LearnedDetector(net, bf16_on_cpu=False).bf16
    assert LearnedDetector(net, bf16_on_cpu=True).bf16


def _cpu_runs_bf16() -> bool:
    try:  # oneDNN's bf16 convolutions need AVX512 (or AVX-NE-CONVERT); elsewhere torch refuses them
        return torch.backends.mkldnn.is_available() and bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


@pytest.mark.skipif(not _cpu_runs_bf16(), reason="this CPU cannot run bf16 convolutions")
def test_bf16_detections_are_close_to_float32(monkeypatch):
    import g2sr_core.detect as D

    net = load_detector_net(default_weights_path(8, 4))
    monkeypatch.setattr(D, "cpu_has_native_bf16", lambda: True)  # also where bf16 is emulated (slow but exact enough)
    fast = LearnedDetector(net, bf16_on_cpu=True)
    img = torch.rand(1, 3, 96, 128, generator=torch.Generator().manual_seed(5))
    ref = LearnedDetector(net, bf16_on_cpu=False).detect(img)[0]
    got = fast.detect(img)[0]
    assert got.means.dtype == torch.float32 and len(got) == len(ref)
    err = (got.means - ref.means).norm(dim=-1)
    assert err.median() < 0.05 and err.max() < 1.0  # pixels
    sig = lambda c: c.diagonal(dim1=-2, dim2=-1).sqrt()  # noqa: E731
    assert ((sig(got.covs) - sig(ref.covs)).abs() / sig(ref.covs)).median() < 0.02
    assert (got.colors - ref.colors).abs().median() < 0.01 and (got.opacities - ref.opacities).abs().median() < 0.01


@pytest.mark.parametrize("bf16", [False, pytest.param(True, marks=pytest.mark.skipif(not _cpu_runs_bf16(), reason="no bf16 convolutions"))])
def test_inference_copy_is_frozen_once_with_the_same_output_and_the_network_untouched(bf16, monkeypatch):
    import g2sr_core.detect as D

    monkeypatch.setattr(D, "cpu_has_native_bf16", lambda: True)
    net = load_detector_net(default_weights_path(8, 4)).eval()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    img = torch.rand(1, 3, 96, 128, generator=torch.Generator().manual_seed(6))
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        expected = net(img)  # the folds computed inside the forward pass, weights cast by autocast
    det = LearnedDetector(net, compile_decoder=False, bf16_on_cpu=bf16)
    assert det.bf16 == bf16 and det.net is not net and det.net.frozen_folds is not None
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        got = det.net(img)
    assert torch.equal(got, expected)  # folded and cast once: the same values
    if bf16:
        assert det.net.encoder[0].weight.dtype == torch.bfloat16
    # the caller's network is not frozen, cast or changed
    assert net.frozen_folds is None and all(p.dtype == torch.float32 for p in net.parameters())
    assert all(torch.equal(v, before[k]) for k, v in net.state_dict().items())
