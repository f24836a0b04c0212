"""Frontend 1: 2D Gaussian splat detection (DESIGN.md, "Frontend 1 — splat detection").

Two detectors behind one protocol:
- ``learned``: the network Φ (3 conv layers -> per-block features; a decoder that adds one token
  per block per iteration and attends among the block's tokens; a head -> 10 numbers per token),
  trained self-supervised by ``g2sr_core.train_detector``; weights ship in ``g2sr_core/weights``.
- ``grid``: a regular grid of T isotropic splats per block coloured by the local mean; needs no
  weights and is the fallback and the baseline.

Splat layout in every output: index = (block_row * Wb + block_col) * T + t, centres inside their
block, which is what ``g2sr_core.raster2d`` expects.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from g2sr_core.compiled import Kernels
from g2sr_core.types import Splats2D

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
# Splat std-dev bounds in pixels. The upper bound keeps a splat's footprint mostly inside the
# 3x3-block neighbourhood the rasterizer blends (truncation would otherwise be visible).
SIGMA_MIN = 0.35
SIGMA_MAX_PER_BLOCK = 0.5  # x block_size
PARAMS_PER_SPLAT = 10


@dataclass
class DetectorConfig:
    kind: str = "learned"  # "learned" | "grid" (classical, no weights)
    block_size: int = 8  # s
    splats_per_block: int = 4  # T
    weights_path: str | None = None  # None -> the weights shipped in g2sr_core/weights/
    device: str = "cpu"
    half_on_cuda: bool = True
    compile_decoder: bool = True  # fuse the inference decoder with torch.compile (g2sr_core.compiled)
    # bfloat16 autocast on CPUs with native bf16 arithmetic (AVX512-BF16 / AMX): ~2x faster, replay
    # accuracy unchanged (README); elsewhere float32 (emulated bf16 would be slower)
    bf16_on_cpu: bool = True


class Detector(Protocol):
    def detect(self, images: Tensor, blocks: Tensor | None = None) -> list[Splats2D]:
        """images [B, 3, H, W] float in [0, 1], H and W multiples of block_size; blocks [B, Hb, Wb] bool:
        only these blocks' splats, in the same order (None: every block)."""
        ...


def default_weights_path(block_size: int, splats_per_block: int) -> Path:
    return WEIGHTS_DIR / f"detector_s{block_size}_t{splats_per_block}.pt"


def weights_file(weights_path: str | None, block_size: int, splats_per_block: int) -> Path:
    """The weights a learned detector loads: weights_path, or the shipped default for s, T when None/""."""
    return Path(weights_path) if weights_path else default_weights_path(block_size, splats_per_block)


def _check_images(images: Tensor, block_size: int, blocks: Tensor | None = None) -> None:
    if images.dim() != 4 or images.shape[1] != 3:
        raise ValueError(f"images must be [B, 3, H, W], got {tuple(images.shape)}")
    H, W = images.shape[-2:]
    if H % block_size or W % block_size:
        raise ValueError(f"image size {H}x{W} (HxW) is not a multiple of block_size {block_size}")
    want = (images.shape[0], H // block_size, W // block_size)
    if blocks is not None and (tuple(blocks.shape) != want or blocks.dtype != torch.bool):
        raise ValueError(f"blocks must be a bool [B, Hb, Wb] = {list(want)} mask, got {blocks.dtype} {list(blocks.shape)}")


def _conv_strides(block_size: int) -> list[int]:
    """Three strides whose product is block_size (prime factors, largest merged first)."""
    if block_size < 1:
        raise ValueError(f"block_size must be >= 1, got {block_size}")
    factors, n, p = [], block_size, 2
    while n > 1:
        while n % p == 0:
            factors.append(p)
            n //= p
        p += 1
    factors.sort()
    while len(factors) > 3:  # merge the two smallest so the first layer takes the big stride
        factors = sorted([factors[0] * factors[1]] + factors[2:])
    strides = sorted(factors, reverse=True) + [1] * (3 - len(factors))
    return strides


def _grid_shape(splats_per_block: int) -> tuple[int, int]:
    """Most square factorisation T = gx * gy (gx >= gy): the sub-block grid of the baseline."""
    gy = max(d for d in range(1, math.isqrt(splats_per_block) + 1) if splats_per_block % d == 0)
    return splats_per_block // gy, gy


def _logit(p: Tensor | float) -> Tensor:
    p = torch.as_tensor(p, dtype=torch.float32)
    return torch.log(p) - torch.log1p(-p)


class _CrossAttentionStep(nn.Module):
    """The new token (query) attends to all of its block's tokens so far, then an MLP."""

    def __init__(self, dim: int, heads: int, ffn: int):
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, ffn), nn.GELU(), nn.Linear(ffn, dim))

    def forward(self, new: Tensor, tokens: Tensor) -> Tensor:  # new: [M, 1, dim], tokens: [M, t, dim]
        kv = self.norm_kv(tokens)
        x = new + self.attn(self.norm_q(new), kv, kv, need_weights=False)[0]
        return x + self.mlp(self.norm2(x))


class SplatDetectorNet(nn.Module):
    """Φ: images [B, 3, H, W] -> raw splat parameters [B, H/s, W/s, T, 10] (see decode_splats).

    Encoder: 3 strided convs (product of strides = s) -> [B, dim, H/s, W/s]. Decoder: T iterations;
    iteration t makes one token per block from the block feature + an iteration embedding and
    cross-attends it to the block's tokens 0..t (all blocks batched as [B*Hb*Wb, t, dim]).
    Head: token -> 10 numbers, added to a per-iteration prior that places the splats on the
    baseline sub-block grid; the colour channels also get the logit of the sub-cell mean colour
    (a skip connection), so training starts at the grid baseline and learns the refinement.
    """

    def __init__(
        self,
        block_size: int = 8,
        splats_per_block: int = 4,
        dim: int = 64,
        conv_channels: tuple[int, int] = (32, 64),
        heads: int = 4,
        ffn: int = 128,
    ):
        super().__init__()
        self.block_size = block_size
        self.splats_per_block = splats_per_block
        self.arch = {"dim": dim, "conv_channels": list(conv_channels), "heads": heads, "ffn": ffn}
        chans = [3, *conv_channels, dim]
        layers: list[nn.Module] = []
        for i, st in enumerate(_conv_strides(block_size)):
            # Even stride: kernel 2*st keeps each output centred on its input cell (block centre).
            k, p = (2 * st, st // 2) if st % 2 == 0 else (st + 2, 1)
            layers.append(nn.Conv2d(chans[i], chans[i + 1], kernel_size=k, stride=st, padding=p))
            if i < 2:
                layers.append(nn.GELU())
        self.encoder = nn.Sequential(*layers)
        T = splats_per_block
        self.iter_embed = nn.Parameter(torch.randn(T, dim) * 0.5)
        self.make_token = nn.ModuleList(
            nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim)) for _ in range(T)
        )
        self.steps = nn.ModuleList(_CrossAttentionStep(dim, heads, ffn) for _ in range(T))
        self.head = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, PARAMS_PER_SPLAT))
        self.gx, self.gy = _grid_shape(T)
        self.token_prior = nn.Parameter(self._grid_prior())  # [T, 10]
        with torch.no_grad():  # start exactly at the prior
            self.head[-1].weight.mul_(0.01)
            self.head[-1].bias.zero_()
        self.kernels = Kernels(False)  # the inference decoder's compilation (LearnedDetector configures it)
        self.frozen_folds: list[tuple[Tensor, Tensor, Tensor, Tensor]] | None = None  # see freeze_for_inference

    def _grid_prior(self) -> Tensor:
        T, gx, gy, s = self.splats_per_block, self.gx, self.gy, float(self.block_size)
        t = torch.arange(T)
        prior = torch.zeros(T, PARAMS_PER_SPLAT)
        prior[:, 0] = _logit((t % gx + 0.5) / gx)
        prior[:, 1] = _logit((t // gx + 0.5) / gy)
        sigma = 0.6 * s / max(gx, gy)
        sig_max = SIGMA_MAX_PER_BLOCK * s
        frac = min(max((sigma - SIGMA_MIN) / (sig_max - SIGMA_MIN), 0.05), 0.95)
        prior[:, 2:4] = _logit(frac)
        prior[:, 5] = 1.0  # cos θ = 1
        prior[:, 9] = _logit(0.9)
        return prior

    def _fold_step(self, step: "_CrossAttentionStep") -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Fold one attention step's linear maps for the inference path (see ``_decode_fast``):
        A [dim, H*dim], a [H*dim] (query -> per-head key-space vector, scale included), G [dim, H*dim],
        c [dim] (per-head weighted normalised tokens -> attention output, value/out projections and
        norm_kv's affine included)."""
        attn = step.attn
        D, H = attn.embed_dim, attn.num_heads
        hd = D // H
        Wq, Wk, Wv = attn.in_proj_weight.split(D, 0)  # [D, D] each
        bq, bk, bv = attn.in_proj_bias.split(D, 0)
        w, b = step.norm_kv.weight, step.norm_kv.bias  # kv input = w * x̂ + b
        Wk_h = (Wk * w).view(H, hd, D)  # [H, hd, D]
        Wq_h, bq_h = Wq.view(H, hd, D), bq.view(H, hd)
        scale = 1.0 / math.sqrt(hd)
        # score_hj = q_h · (Wk_h kv_j + bk_h); the terms constant over j cancel in the softmax.
        A = torch.einsum("hid,hie->dhe", Wq_h, Wk_h).reshape(D, H * D) * scale  # qn @ A = q̃ (all heads)
        a = torch.einsum("hi,hie->he", bq_h, Wk_h).reshape(H * D) * scale
        Wo = attn.out_proj.weight  # [D, D]
        Wv_h = (Wv * w).view(H, hd, D)
        G = torch.einsum("ohi,hie->ohe", Wo.view(D, H, hd), Wv_h).reshape(D, H * D)  # y (all heads) @ G.T
        c = Wo @ (Wv @ b + bv) + attn.out_proj.bias  # softmax weights sum to 1
        return A, a, G, c

    def freeze_for_inference(self, bf16: bool = False) -> None:
        """Fix the weights of an inference-only copy: the attention folds are computed once here rather
        than in every forward pass, and with ``bf16`` (bfloat16 autocast on CPU) the convolutions' and
        linear layers' weights are stored in bfloat16, which autocast would otherwise cast on every call
        (the same values: a cast rounds the same way). The network must not be trained afterwards."""
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            self.frozen_folds = [self._fold_step(step) for step in self.steps]
        if bf16:
            for m in self.modules():
                if isinstance(m, (nn.Conv2d, nn.Linear)):
                    m.to(torch.bfloat16)
        self.requires_grad_(False)

    def _decode_fast(self, feat: Tensor) -> Tensor:
        """Inference decoder with the same numerics as the module path, as plain batched ops.

        feat [M, dim] -> final tokens [M, T, dim]. Keys and values are never formed: with
        x̂_j = LayerNorm(token_j) without affine (fixed once the token exists), the scores are
        q̃_h · x̂_j with q̃_h folded from the query, key and norm_kv weights, and the attention
        output is Σ_h G_h (Σ_j a_hj x̂_j) + c (value, out-projection and norm_kv affine folded).
        """
        M, D = feat.shape
        T = self.splats_per_block
        H = self.steps[0].attn.num_heads
        X: list[Tensor] = []  # normalised (no affine) tokens [M, D] the next step attends to
        out: list[Tensor] = []
        for t in range(T):
            mt, step = self.make_token[t], self.steps[t]
            h = F.layer_norm(feat + self.iter_embed[t], (D,), mt[0].weight, mt[0].bias, mt[0].eps)
            new = mt[3](F.gelu(mt[1](h)))  # [M, D]
            X.append(F.layer_norm(new, (D,), None, None, step.norm_kv.eps))
            A, a, G, c = self._fold_step(step) if self.frozen_folds is None else self.frozen_folds[t]
            if t == 0:  # one token: softmax weight 1 in every head
                att = torch.addmm(c, X[0], G.view(D, H, D).sum(1).T)
            else:
                qn = F.layer_norm(new, (D,), step.norm_q.weight, step.norm_q.bias, step.norm_q.eps)
                qt = torch.addmm(a, qn, A).view(M, H, D)  # [M, H, D]
                # t+1 <= T keys: per-key dot products rather than a bmm (fuses into one loop when
                # compiled; an attention kernel is all overhead at this sequence length)
                w = torch.softmax(torch.stack([(qt * Xj[:, None]).sum(-1) for Xj in X], -1), -1)  # [M, H, t+1]
                y = w[..., 0, None] * X[0][:, None]
                for j in range(1, t + 1):
                    y = y + w[..., j, None] * X[j][:, None]  # [M, H, D]
                att = torch.addmm(c, y.reshape(M, H * D), G.T)
            x = new + att
            x = x + step.mlp(F.layer_norm(x, (D,), step.norm2.weight, step.norm2.bias, step.norm2.eps))
            out.append(x)
            if t + 1 < T:  # the finished token replaces the new one in the next step's keys
                X[t] = F.layer_norm(x, (D,), None, None, self.steps[t + 1].norm_kv.eps)
        return torch.stack(out, 1)  # [M, T, D]

    def forward(self, images: Tensor) -> Tensor:
        _check_images(images, self.block_size)
        B = images.shape[0]
        T = self.splats_per_block
        Hb, Wb = images.shape[-2] // self.block_size, images.shape[-1] // self.block_size
        if not (self.training or torch.is_grad_enabled()):  # inference: the fast path, image by image
            return torch.stack([self.infer_blocks(images[b:b + 1])[0] for b in range(B)]).reshape(B, Hb, Wb, T, PARAMS_PER_SPLAT)
        feat = self.encoder(images * 2.0 - 1.0)  # [B, dim, Hb, Wb]
        feat = feat.permute(0, 2, 3, 1).reshape(B * Hb * Wb, 1, -1)  # [M, 1, dim], M = blocks
        tokens = feat[:, :0]  # [M, 0, dim]
        for t in range(T):
            new = self.make_token[t](feat + self.iter_embed[t])  # [M, 1, dim]
            tokens = torch.cat([tokens, new], dim=1)
            tokens = torch.cat([tokens[:, :t], self.steps[t](new, tokens)], dim=1)  # [M, t+1, dim]
        raw = self.head(tokens).reshape(B, Hb * Wb, T, PARAMS_PER_SPLAT) + self.token_prior  # [B, Hb*Wb, T, 10]
        skip = F.pad(_colour_logit(self._cell_colours(images)), (6, PARAMS_PER_SPLAT - 9))  # [B, Hb*Wb, T, 10]
        return (raw + skip).reshape(B, Hb, Wb, T, PARAMS_PER_SPLAT)

    def _cell_colours(self, images: Tensor) -> Tensor:
        """images [B, 3, H, W] -> [B, Hb*Wb, T, 3]: each sub-cell's mean colour (the colour skip's input).
        Whole-pixel cells (s = 8, T = 4: 4x4) by a box pool, 2x faster than area interpolation, which
        gives the same box means and handles fractional cells."""
        B, T, gx, gy, s = images.shape[0], self.splats_per_block, self.gx, self.gy, self.block_size
        Hb, Wb = images.shape[-2] // s, images.shape[-1] // s
        if s % gx == 0 and s % gy == 0:
            cells = F.avg_pool2d(images, (s // gy, s // gx))
        else:
            cells = F.interpolate(images, size=(Hb * gy, Wb * gx), mode="area")
        return cells.reshape(B, 3, Hb, gy, Wb, gx).permute(0, 2, 4, 3, 5, 1).reshape(B, Hb * Wb, T, 3)

    def infer_blocks(self, image: Tensor, keep: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Inference on one image [1, 3, H, W] -> raw splat parameters [m, T, 10] of the blocks that keep
        [Hb, Wb] bool selects (None: all), and their flat indices [m] (block_row * Wb + block_col, ascending).

        The encoder runs on the whole image; the decoder, two thirds of the time in float32, only on the
        kept blocks. Blocks are independent: a kept block's numbers are a full pass's (eager float32 bit for
        bit; compiled, to the rounding of the loops' vector tails). Both parts are the compiled programs when
        configured (B = 1 always: dynamo specialises size 1)."""
        H, W = image.shape[-2:]
        feat = self.kernels.run(_encode_images, H * W, self, image)  # [1, dim, Hb, Wb]
        Hb, Wb = feat.shape[-2:]
        feat = feat.permute(0, 2, 3, 1).reshape(Hb * Wb, -1)  # [M, dim]
        if keep is None:
            idx = torch.arange(Hb * Wb, device=feat.device)
        else:
            if tuple(keep.shape) != (Hb, Wb):
                raise ValueError(f"blocks must be [{Hb}, {Wb}] for a {W}x{H} image, got {list(keep.shape)}")
            idx = keep.to(feat.device).reshape(-1).nonzero()[:, 0]
            feat = feat.index_select(0, idx)
        raw = self.kernels.run(_decode_tokens, feat.shape[0], self, feat) + self.token_prior  # [m, T, 10]
        cells = self._cell_colours(image)[0]  # [M, T, 3]
        # the colour skip of the kept blocks only, into the colour channels (the others' skip is zero)
        raw[..., 6:9] += _colour_logit(cells if keep is None else cells.index_select(0, idx))
        return raw, idx


def _colour_logit(cells: Tensor) -> Tensor:
    """The colour skip: the logit of mean colours [..., 3], clamped to [0.02, 0.98] first."""
    cells = cells.clamp(0.02, 0.98)
    return torch.log(cells) - torch.log1p(-cells)


def _encode_images(net: SplatDetectorNet, images: Tensor) -> Tensor:
    """Inference encoder: images [B, 3, H, W] in [0, 1] -> block features [B, dim, Hb, Wb]. Compiled, each
    GELU becomes one pass fused after its convolution (eager, the GELUs were a third of the encoder's time:
    4.5 -> 3.5 ms per 512x384 image in bf16, the same features). A free function, as ``_decode_tokens``."""
    return net.encoder((images * 2.0 - 1.0).contiguous(memory_format=torch.channels_last))


def _decode_tokens(net: SplatDetectorNet, feat: Tensor) -> Tensor:
    """Inference decoder and head: block features [M, dim] -> raw splat parameters [M, T, 10]
    (before the prior and the colour skip). A free function so that one compiled program serves
    every network instance (dynamo guards on the module it is given)."""
    return net.head(net._decode_fast(feat))


def decode_splats(raw: Tensor, block_size: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """raw [B, Hb, Wb, T, 10] -> means [B, N, 2], covs [B, N, 2, 2], colors [B, N, 3], opacities [B, N].

    N = Hb * Wb * T, every block (``decode_block_splats`` for the channels).
    """
    B, Hb, Wb, T, P = raw.shape
    bv, bu = torch.meshgrid(torch.arange(Hb, device=raw.device), torch.arange(Wb, device=raw.device), indexing="ij")
    blocks = torch.stack([bu, bv], -1).reshape(1, Hb * Wb, 2).expand(B, -1, -1).reshape(B * Hb * Wb, 2)
    out = decode_block_splats(raw.reshape(B * Hb * Wb, T, P), blocks, block_size)
    N = Hb * Wb * T
    return tuple(t.reshape((B, N) + t.shape[1:]) for t in out)  # type: ignore[return-value]


def decode_block_splats(raw: Tensor, blocks: Tensor, block_size: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """raw [M, T, 10] of the blocks at blocks [M, 2] (block column, block row) -> means [M*T, 2], covs
    [M*T, 2, 2], colors [M*T, 3], opacities [M*T], block by block.

    Channels: centre offset (2, sigmoid, inside the block), s_u, s_v (2, sigmoid into [SIGMA_MIN,
    SIGMA_MAX]), sin θ, cos θ (2, normalised), rgb (3, sigmoid), α (1, sigmoid).
    """
    M, T, P = raw.shape
    if P != PARAMS_PER_SPLAT:
        raise ValueError(f"raw splat parameters need {PARAMS_PER_SPLAT} channels, got {P}")
    s = float(block_size)
    raw = raw.float()
    dev = raw.device
    origin = blocks.to(raw.dtype)[:, None, :] * s - 0.5  # [M, 1, 2]
    # Block covers pixel centres origin+0.5 .. origin+s-0.5, i.e. the open interval (origin, origin+s).
    means = origin + s * torch.sigmoid(raw[..., 0:2])
    sig_max = SIGMA_MAX_PER_BLOCK * s
    scales = SIGMA_MIN + (sig_max - SIGMA_MIN) * torch.sigmoid(raw[..., 2:4])  # [.., 2]
    sc = F.normalize(raw[..., 4:6] + torch.tensor([0.0, 1e-6], device=dev), dim=-1)
    sin, cos = sc[..., 0], sc[..., 1]
    rot = torch.stack([cos, -sin, sin, cos], dim=-1).reshape(raw.shape[:-1] + (2, 2))
    m = rot * scales[..., None, :]  # R diag(s)
    covs = m @ m.transpose(-1, -2)
    covs = 0.5 * (covs + covs.transpose(-1, -2))  # exact symmetry
    colors = torch.sigmoid(raw[..., 6:9])
    opacities = torch.sigmoid(raw[..., 9])
    N = M * T
    return means.reshape(N, 2), covs.reshape(N, 2, 2), colors.reshape(N, 3), opacities.reshape(N)


def _split(means: Tensor, covs: Tensor, colors: Tensor, opacities: Tensor) -> list[Splats2D]:
    return [Splats2D(means[b], covs[b], colors[b], opacities[b]) for b in range(means.shape[0])]


def cpu_has_native_bf16() -> bool:
    """Whether this CPU has bfloat16 arithmetic (AVX512-BF16 or AMX-BF16; Linux /proc/cpuinfo)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return bool(flags & {"avx512_bf16", "amx_bf16"})
    except OSError:
        pass
    return False


class LearnedDetector:
    """Φ with loaded weights; fp16 on CUDA, bf16 autocast on CPUs with native bf16, when configured."""

    def __init__(self, net: SplatDetectorNet, device: str = "cpu", half_on_cuda: bool = True, compile_decoder: bool = True,
                 bf16_on_cpu: bool = True):
        self.device = torch.device(device)
        self.half = half_on_cuda and self.device.type == "cuda"
        self.bf16 = bf16_on_cpu and self.device.type == "cpu" and cpu_has_native_bf16()
        net = copy.deepcopy(net).to(self.device).eval()  # its own copy: its weights get frozen below
        if self.half:
            net = net.half()
        net.freeze_for_inference(bf16=self.bf16)
        net.kernels = Kernels(compile_decoder)
        self.net = net
        self.block_size = net.block_size
        self.splats_per_block = net.splats_per_block

    @torch.no_grad()
    def detect(self, images: Tensor, blocks: Tensor | None = None) -> list[Splats2D]:
        _check_images(images, self.block_size, blocks)
        x = images.to(self.device, torch.float16 if self.half else torch.float32)
        Wb = images.shape[-1] // self.block_size
        out = []
        for b in range(x.shape[0]):  # image by image, as the encoder (a batch of 1 would compile again)
            with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
                raw, idx = self.net.infer_blocks(x[b:b + 1], None if blocks is None else blocks[b])
            # decoded outside inference mode: the returned splats are ordinary tensors (in-place safe); one
            # fused kernel when compiling (eager it is ~20 passes over the splats: 1.9 -> 0.7 ms per image)
            uv = torch.stack([idx % Wb, idx // Wb], -1)  # [m, 2] block column, row
            out.append(Splats2D(*self.net.kernels.run(decode_block_splats, idx.numel(), raw, uv, self.block_size)))
        return out


class GridDetector:
    """Classical baseline: T isotropic splats per block on a sub-block grid, mean colour, α = 0.9."""

    def __init__(self, block_size: int = 8, splats_per_block: int = 4, device: str = "cpu",
                 opacity: float = 0.9, sigma_per_spacing: float = 0.6):
        if block_size < 1 or splats_per_block < 1:
            raise ValueError(f"block_size and splats_per_block must be >= 1, got {block_size}, {splats_per_block}")
        self.block_size = block_size
        self.splats_per_block = splats_per_block
        self.device = torch.device(device)
        self.opacity = opacity
        self.sigma_per_spacing = sigma_per_spacing
        self.gx, self.gy = _grid_shape(splats_per_block)

    @torch.no_grad()
    def detect(self, images: Tensor, blocks: Tensor | None = None) -> list[Splats2D]:
        _check_images(images, self.block_size, blocks)
        x = images.to(self.device, torch.float32)
        B, _, H, W = x.shape
        s, gx, gy = self.block_size, self.gx, self.gy
        Hb, Wb = H // s, W // s
        # Area interpolation = mean colour of each (possibly fractional) sub-cell.
        cells = F.interpolate(x, size=(Hb * gy, Wb * gx), mode="area")  # [B, 3, Hb*gy, Wb*gx]
        colors = cells.reshape(B, 3, Hb, gy, Wb, gx).permute(0, 2, 4, 3, 5, 1).reshape(B, -1, 3)
        su, sv = s / gx, s / gy  # sub-cell spacing
        cu = (torch.arange(Wb * gx, device=x.device, dtype=x.dtype) + 0.5) * su - 0.5
        cv = (torch.arange(Hb * gy, device=x.device, dtype=x.dtype) + 0.5) * sv - 0.5
        gv, gu = torch.meshgrid(cv, cu, indexing="ij")  # [Hb*gy, Wb*gx]
        means = torch.stack([gu, gv], dim=-1).reshape(Hb, gy, Wb, gx, 2).permute(0, 2, 1, 3, 4).reshape(1, -1, 2)
        N = means.shape[1]
        var = torch.tensor([(self.sigma_per_spacing * su) ** 2, (self.sigma_per_spacing * sv) ** 2], device=x.device)
        covs = torch.diag_embed(var).expand(B, N, 2, 2)
        opac = torch.full((B, N), self.opacity, device=x.device)
        splats = _split(means.expand(B, N, 2), covs, colors, opac)
        if blocks is None:
            return splats
        T = self.splats_per_block  # splat index = block index * T + t
        return [sp.select(blocks[b].to(x.device).reshape(-1).repeat_interleave(T)) for b, sp in enumerate(splats)]


def save_detector_weights(net: SplatDetectorNet, path: str | Path, train_info: dict | None = None) -> None:
    """Write {state_dict (fp16), config, arch, train_info}; fp16 keeps the file small."""
    state = {k: v.detach().to("cpu", torch.float16 if v.is_floating_point() else v.dtype) for k, v in net.state_dict().items()}
    blob = {
        "state_dict": state,
        "config": {"block_size": net.block_size, "splats_per_block": net.splats_per_block},
        "arch": dict(net.arch),
        "train_info": dict(train_info or {}),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)  # atomic: a reader never sees a half-written checkpoint


def load_detector_net(path: str | Path, block_size: int | None = None, splats_per_block: int | None = None) -> SplatDetectorNet:
    """Load Φ from a weights file; refuse a file whose s/T differ from the requested ones."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"detector weights not found: {path}")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
        cfg, arch, state = blob["config"], blob["arch"], blob["state_dict"]
        s, T = int(cfg["block_size"]), int(cfg["splats_per_block"])
    except Exception as exc:  # any unpickling / format problem means the file is unusable
        raise ValueError(f"detector weights file {path} is corrupt or not a detector checkpoint: {exc}") from exc
    if (block_size is not None and block_size != s) or (splats_per_block is not None and splats_per_block != T):
        raise ValueError(
            f"detector weights {path} were trained for block_size={s}, splats_per_block={T}; "
            f"config asks for block_size={block_size}, splats_per_block={splats_per_block}"
        )
    net = SplatDetectorNet(s, T, dim=int(arch["dim"]), conv_channels=tuple(arch["conv_channels"]),
                           heads=int(arch["heads"]), ffn=int(arch["ffn"]))
    try:
        net.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()})
    except (RuntimeError, AttributeError) as exc:
        raise ValueError(f"detector weights file {path} does not match its architecture: {exc}") from exc
    return net


def build_detector(config: DetectorConfig) -> Detector:
    if config.kind == "grid":
        return GridDetector(config.block_size, config.splats_per_block, config.device)
    if config.kind == "learned":
        path = weights_file(config.weights_path, config.block_size, config.splats_per_block)
        net = load_detector_net(path, config.block_size, config.splats_per_block)
        return LearnedDetector(net, config.device, config.half_on_cuda, config.compile_decoder, config.bf16_on_cpu)
    raise ValueError(f"unknown detector kind {config.kind!r}; expected 'learned' or 'grid'")
