"""Self-supervised training of the splat detector Φ (DESIGN.md, "Frontend 1 — splat detection").

Loss 0.8·L1 + 0.2·(1 − SSIM) between the input crop and its splats rasterized in a fresh random
order every step, composited over a random background colour (so coverage is learned). Data: random crops of the HoloLens frames (frame index % 10 == 0 held out for
evaluation, never trained on) mixed with procedurally generated images. Never 7-Scenes. With
``--teacher``, a trained detector's splats of the same crops are a second target (distillation: how the
shipped small network was made from the large one, ``g2sr_core/weights/MODEL_CARD.md``).

    python -m g2sr_core.train_detector --steps 6000 --out runs/detector_s8_t4.pt
"""
from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from g2sr_core.detect import (GridDetector, LearnedDetector, SplatDetectorNet, decode_splats, load_detector_net,
                              save_detector_weights)
from g2sr_core.files import json_text, write_text_atomically
from g2sr_core.raster2d import rasterize_splats2d

EVAL_SIZE = (384, 512)  # (H, W)
HOLDOUT_EVERY = 10  # frame index % 10 == 0 -> evaluation only
DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "hololens-000"


# ---------------------------------------------------------------- loss
def _gauss_1d(size: int, sigma: float, device, dtype) -> Tensor:
    x = torch.arange(size, device=device, dtype=dtype) - (size - 1) / 2
    g = torch.exp(-(x * x) / (2 * sigma * sigma))
    return g / g.sum()  # [k]


def ssim(x: Tensor, y: Tensor, window: int = 11, sigma: float = 1.5) -> Tensor:
    """Mean SSIM of images [B, C, H, W] in [0, 1] (gaussian window, zero padding, as in 3DGS)."""
    C = x.shape[1]
    g = _gauss_1d(window, sigma, x.device, x.dtype)
    gv = g.reshape(1, 1, window, 1).expand(C, 1, window, 1).contiguous()
    gh = g.reshape(1, 1, 1, window).expand(C, 1, 1, window).contiguous()
    pad = window // 2

    def blur(t: Tensor) -> Tensor:  # separable gaussian: 2k instead of k² taps
        return F.conv2d(F.conv2d(t, gv, padding=(pad, 0), groups=C), gh, padding=(0, pad), groups=C)

    # One blur call over the five statistics stacked on channels.
    stats = blur(torch.cat([x, y, x * x, y * y, x * y], dim=1).reshape(-1, C, *x.shape[-2:]))
    stats = stats.reshape(x.shape[0], 5, C, *x.shape[-2:])
    mx, my = stats[:, 0], stats[:, 1]
    sxx = stats[:, 2] - mx * mx
    syy = stats[:, 3] - my * my
    sxy = stats[:, 4] - mx * my
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return s.mean()


def detection_loss(pred: Tensor, target: Tensor) -> Tensor:
    return 0.8 * (pred - target).abs().mean() + 0.2 * (1 - ssim(pred, target))


def distillation_loss(student: tuple[Tensor, ...], teacher: tuple[Tensor, ...], block_size: int) -> Tensor:
    """Mean L1 between two detectors' splats of the same images, splat by splat (both put token t of a
    block on the same prior sub-cell): means [B, N, 2] and covs [B, N, 2, 2] in block units (covs as
    std-dev-sized terms, / s²), colours [B, N, 3], opacities [B, N]. A dense target: a small network
    learns a trained one's splats in far fewer steps than from the rendering loss alone."""
    (m, c, rgb, a), (mt, ct, rgbt, at) = student, teacher
    s = float(block_size)
    return ((m - mt).abs().mean() / s + (c - ct).abs().mean() / (s * s) + (rgb - rgbt).abs().mean()
            + (a - at).abs().mean())


def psnr(pred: Tensor, target: Tensor) -> float:
    mse = ((pred.clamp(0, 1) - target) ** 2).mean().item()
    return float(10 * math.log10(1.0 / max(mse, 1e-12)))


# ---------------------------------------------------------------- data
def frame_paths(data: Path, held_out: bool) -> list[Path]:
    """Colour frames of a sequence; held_out selects index % 10 == 0, else the rest."""
    paths = sorted((data / "color").glob("*.jpg"))
    return [p for p in paths if (int(p.stem) % HOLDOUT_EVERY == 0) == held_out]


def load_frame(path: Path, size: tuple[int, int] = EVAL_SIZE) -> Tensor:
    """JPEG -> [3, H, W] float RGB in [0, 1], resized to size (H, W) with area interpolation."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"cannot read image {path}")
    rgb = cv2.cvtColor(cv2.resize(bgr, (size[1], size[0]), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)
    return torch.from_numpy(rgb).permute(2, 0, 1).float() / 255.0


def procedural_images(n: int, size: int, gen: torch.Generator) -> Tensor:
    """[n, 3, size, size] synthetic images: gradients, random colour regions with hard and soft
    edges (discs, half-planes, boxes, stripes), and noise — edge statistics the detector must
    learn to respect. Loops only over a few shapes, never over pixels."""
    r = lambda *s: torch.rand(*s, generator=gen)  # noqa: E731
    yy, xx = torch.meshgrid(torch.linspace(0, 1, size), torch.linspace(0, 1, size), indexing="ij")
    ang = r(n, 1, 1) * 2 * math.pi
    t = (xx * torch.cos(ang) + yy * torch.sin(ang) + 1) / 2  # [n, H, W]
    c0, c1 = r(n, 3, 1, 1), r(n, 3, 1, 1)
    img = c0 + (c1 - c0) * t[:, None]
    for _ in range(int(r(1).item() * 7) + 2):
        kind = torch.randint(0, 4, (n, 1, 1), generator=gen)
        cx, cy, rad = r(n, 1, 1), r(n, 1, 1), 0.05 + 0.4 * r(n, 1, 1)
        th = r(n, 1, 1) * math.pi
        du, dv = xx - cx, yy - cy
        along = du * torch.cos(th) + dv * torch.sin(th)
        across = -du * torch.sin(th) + dv * torch.cos(th)
        disc = du * du + dv * dv - rad * rad
        half = along
        box = torch.maximum(along.abs() - rad, across.abs() - rad * (0.3 + r(n, 1, 1)))
        stripe = torch.sin(along * (10 + 60 * r(n, 1, 1)) * math.pi)
        sd = torch.where(kind == 0, disc, torch.where(kind == 1, half, torch.where(kind == 2, box, stripe)))
        softness = torch.where(r(n, 1, 1) < 0.7, torch.full((n, 1, 1), 1e-3), 0.002 + 0.03 * r(n, 1, 1))
        mask = torch.sigmoid(-sd / softness)[:, None]  # [n, 1, H, W]
        col = r(n, 3, 1, 1) + (r(n, 3, 1, 1) - 0.5) * 0.5 * t[:, None]
        img = img * (1 - mask) + col * mask
    noise = (r(n, 1, 1, 1) ** 2) * 0.08
    img = img + noise * torch.randn(n, 3, size, size, generator=gen)
    return img.clamp(0, 1)


class CropSampler:
    """Random crops (with scale jitter and flips) of preloaded training frames + procedural images."""

    def __init__(self, frames: Tensor, crop: int, block_size: int, procedural_fraction: float, seed: int):
        self.frames = frames  # [F, 3, H, W] uint8
        self.crop = crop
        self.s = block_size
        self.procedural_fraction = procedural_fraction if len(frames) else 1.0
        self.gen = torch.Generator().manual_seed(seed)

    def _size(self) -> int:
        lo = max(self.s, (self.crop * 2 // 3) // self.s * self.s)
        sizes = list(range(lo, self.crop + 1, self.s))
        return sizes[int(torch.randint(0, len(sizes), (1,), generator=self.gen))]

    def batch(self, n: int) -> Tensor:
        size = self._size()
        n_proc = int(round(n * self.procedural_fraction))
        parts = []
        if n_proc:
            parts.append(procedural_images(n_proc, size, self.gen))
        if n - n_proc:
            Fn, _, H, W = self.frames.shape
            out = []
            for _ in range(n - n_proc):  # a few crops per step: loop over batch items only
                scale = 0.75 + 0.75 * torch.rand(1, generator=self.gen).item()
                win = min(H, W, int(size * scale))
                i = int(torch.randint(0, Fn, (1,), generator=self.gen))
                y = int(torch.randint(0, H - win + 1, (1,), generator=self.gen))
                x = int(torch.randint(0, W - win + 1, (1,), generator=self.gen))
                patch = self.frames[i, :, y : y + win, x : x + win].float()[None] / 255.0
                patch = F.interpolate(patch, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
                if torch.rand(1, generator=self.gen).item() < 0.5:
                    patch = patch.flip(-1)
                out.append(patch)
            parts.append(torch.cat(out))
        return torch.cat(parts).clamp(0, 1)


# ---------------------------------------------------------------- evaluation
@torch.no_grad()
def evaluate(net: SplatDetectorNet, images: list[Tensor], device: str = "cpu") -> dict:
    """Held-out PSNR and coverage (opacity >= 0.5) of learned vs grid detector, fixed order."""
    s, T = net.block_size, net.splats_per_block
    dets = {"learned": LearnedDetector(net, device, half_on_cuda=False, compile_decoder=False), "grid": GridDetector(s, T, device)}
    out = {}
    for name, det in dets.items():
        ps, cov = [], []
        for img in images:
            x = img[None].to(device)
            sp = det.detect(x)[0]
            rgb, acc = rasterize_splats2d(sp.means[None], sp.covs[None], sp.colors[None], sp.opacities[None],
                                          x.shape[-2], x.shape[-1], s)
            ps.append(psnr(rgb, x))
            cov.append(float((acc >= 0.5).float().mean()))
        out[name] = {"psnr_mean": float(np.mean(ps)), "psnr_min": float(np.min(ps)),
                     "coverage_mean": float(np.mean(cov)), "coverage_min": float(np.min(cov))}
    net.train()
    return out


# ---------------------------------------------------------------- outputs
LOSS_NAME = "0.8 L1 + 0.2 (1-SSIM)"


def write_curve(rows: list[tuple], csv_path: Path, png_path: Path, loss_name: str = LOSS_NAME) -> None:
    """loss_curve.csv (step, loss, loss_ema, lr, seconds) and a PNG of it drawn with cv2."""
    with open(csv_path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "loss", "loss_ema", "lr", "seconds"])
        w.writerows(rows)
    if len(rows) < 2:
        return
    Wp, Hp, m = 800, 480, 60
    img = np.full((Hp, Wp, 3), 255, np.uint8)
    steps = np.array([r[0] for r in rows], float)
    loss = np.array([r[1] for r in rows], float)
    ema = np.array([r[2] for r in rows], float)
    lo, hi = float(min(loss.min(), ema.min())), float(np.percentile(loss, 99))
    hi = max(hi, lo + 1e-6)

    def pts(y: np.ndarray) -> np.ndarray:
        px = m + (steps - steps[0]) / max(steps[-1] - steps[0], 1) * (Wp - 2 * m)
        py = Hp - m - (np.clip(y, lo, hi) - lo) / (hi - lo) * (Hp - 2 * m)
        return np.stack([px, py], 1).astype(np.int32).reshape(-1, 1, 2)

    cv2.rectangle(img, (m, m), (Wp - m, Hp - m), (0, 0, 0), 1)
    cv2.polylines(img, [pts(loss)], False, (200, 200, 200), 1, cv2.LINE_AA)
    cv2.polylines(img, [pts(ema)], False, (180, 60, 0), 2, cv2.LINE_AA)
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(img, f"training loss {loss_name}  (grey: step, blue: EMA)", (m, 35), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    for frac in (0.0, 0.5, 1.0):
        yv = lo + frac * (hi - lo)
        cv2.putText(img, f"{yv:.3f}", (5, int(Hp - m - frac * (Hp - 2 * m)) + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        sv = steps[0] + frac * (steps[-1] - steps[0])
        cv2.putText(img, f"{int(sv)}", (int(m + frac * (Wp - 2 * m)) - 15, Hp - m + 20), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "step", (Wp // 2 - 15, Hp - 15), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.imwrite(str(png_path), img)


# ---------------------------------------------------------------- main
def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="Train the G2SR splat detector (self-supervised).")
    p.add_argument("--steps", type=int, default=6000)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--crop", type=int, default=96, help="largest crop side (px); crops vary in [2/3 crop, crop]")
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--out", type=str, default="runs/detector_s8_t4.pt")
    p.add_argument("--data", type=str, default=str(DEFAULT_DATA), help="a sequence folder with color/NNNNNN.jpg")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", type=str, default="cpu")
    p.add_argument("--block-size", type=int, default=8)
    p.add_argument("--splats-per-block", type=int, default=4)
    p.add_argument("--procedural-fraction", type=float, default=0.25)
    p.add_argument("--max-minutes", type=float, default=None, help="stop early (and still save/evaluate) after this")
    p.add_argument("--checkpoint-every", type=int, default=250)
    p.add_argument("--eval-frames", type=int, default=0, help="held-out frames to evaluate (0 = all)")
    p.add_argument("--dim", type=int, default=64, help="block feature / token width")
    p.add_argument("--conv-channels", type=str, default="32,64", help="the first two convolutions' output channels")
    p.add_argument("--heads", type=int, default=4, help="attention heads (dim must divide by it)")
    p.add_argument("--ffn", type=int, default=128, help="the attention steps' MLP width")
    p.add_argument("--teacher", type=str, default=None,
                   help="weights of a trained detector (same s, T) to distil from: its splats are a second target")
    p.add_argument("--distill-weight", type=float, default=1.0, help="weight of the distillation term (with --teacher)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        conv_channels = tuple(int(c) for c in args.conv_channels.split(","))
    except ValueError:
        conv_channels = ()
    if len(conv_channels) != 2 or min(conv_channels) < 1 or args.dim < 1 or args.heads < 1 or args.dim % args.heads:
        raise SystemExit(f"--conv-channels needs two positive numbers and --dim must divide by --heads, got "
                         f"{args.conv_channels!r}, {args.dim}, {args.heads}")
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    csv_path, png_path = out.parent / "loss_curve.csv", out.parent / "loss_curve.png"
    eval_path = out.with_name(out.stem + "_eval.json")

    data = Path(args.data)
    train_paths = frame_paths(data, held_out=False) if data.is_dir() else []
    held_paths = frame_paths(data, held_out=True) if data.is_dir() else []
    if not train_paths:
        print(f"no frames under {data}/color: training on procedural images only", flush=True)
        frames = torch.zeros(0, 3, *EVAL_SIZE, dtype=torch.uint8)
    else:
        frames = torch.stack([(load_frame(p) * 255).round().to(torch.uint8) for p in train_paths])
    print(f"train frames {len(train_paths)}, held-out frames {len(held_paths)}", flush=True)
    sampler = CropSampler(frames, args.crop, args.block_size, args.procedural_fraction, args.seed)

    net = SplatDetectorNet(args.block_size, args.splats_per_block, dim=args.dim, conv_channels=conv_channels,
                           heads=args.heads, ffn=args.ffn).to(dev)
    teacher = None
    if args.teacher:
        teacher = load_detector_net(args.teacher, args.block_size, args.splats_per_block).to(dev).eval()
        teacher.freeze_for_inference()  # its attention folds once, not at every step (and no gradients)
    n_params = sum(p.numel() for p in net.parameters())
    print(f"parameters {n_params}", flush=True)
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    warm = min(200, args.steps // 10 + 1)
    budget_s = None if args.max_minutes is None else args.max_minutes * 60

    def set_lr(step: int, elapsed: float) -> tuple[float, float]:
        """Warm-up then cosine decay to 5 %; progress is steps or wall time, whichever is further,
        so a time-limited run still anneals."""
        progress = step / args.steps if budget_s is None else max(step / args.steps, elapsed / budget_s)
        progress = min(progress, 1.0)
        lr = args.lr * min(1.0, step / warm) * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * progress)))
        for group in opt.param_groups:
            group["lr"] = lr
        return lr, progress

    loss_name = LOSS_NAME if teacher is None else f"{LOSS_NAME} + {args.distill_weight:g} distillation"
    rows: list[tuple] = []
    ema = None
    t0 = time.time()
    step = 0

    def info(done: int) -> dict:
        return {"steps": done, "batch": args.batch, "crop": args.crop, "lr": args.lr, "seed": args.seed,
                "seconds": round(time.time() - t0, 1), "threads": args.threads, "device": args.device,
                "train_frames": len(train_paths), "data": data.name, "procedural_fraction": args.procedural_fraction,
                "parameters": n_params, "final_loss_ema": ema, "arch": dict(net.arch), "teacher": args.teacher,
                "distill_weight": args.distill_weight if args.teacher else None}

    for step in range(1, args.steps + 1):
        lr, progress = set_lr(step, time.time() - t0)
        x = sampler.batch(args.batch).to(dev)
        means, covs, colors, opac = decode_splats(net(x), args.block_size)
        order = torch.argsort(torch.rand(opac.shape, device=dev), dim=1)  # fresh random priority
        rgb, acc = rasterize_splats2d(means, covs, colors, opac, x.shape[-2], x.shape[-1], args.block_size, order=order)
        # Random background colour: uncovered pixels cost loss, so Φ cannot paint dark regions with
        # transparency (the black evaluation background would hide it, but 3D needs coverage).
        pred = rgb + (1 - acc) * torch.rand(x.shape[0], 3, 1, 1, device=dev)
        loss = detection_loss(pred, x)
        if teacher is not None:
            with torch.no_grad():
                target = decode_splats(teacher(x), args.block_size)
            loss = loss + args.distill_weight * distillation_loss((means, covs, colors, opac), target, args.block_size)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        lv = float(loss.detach())
        ema = lv if ema is None else 0.98 * ema + 0.02 * lv
        elapsed = time.time() - t0
        rows.append((step, round(lv, 5), round(ema, 5), lr, round(elapsed, 1)))
        if step % 25 == 0 or step == 1:
            rate = step / elapsed
            eta = (1 - progress) * elapsed / max(progress, 1e-9) if budget_s else (args.steps - step) / rate
            print(f"step {step}/{args.steps} loss {lv:.4f} ema {ema:.4f} lr {lr:.2e} {rate:.2f} steps/s "
                  f"ETA {eta / 60:.1f} min", flush=True)
        if step % args.checkpoint_every == 0:
            save_detector_weights(net, out, info(step))
            write_curve(rows, csv_path, png_path, loss_name)
        if progress >= 1.0 and step < args.steps:
            print(f"time limit reached at step {step}", flush=True)
            break

    save_detector_weights(net, out, info(step))
    write_curve(rows, csv_path, png_path, loss_name)
    if held_paths:
        sel = held_paths if args.eval_frames <= 0 else held_paths[: args.eval_frames]
        res = evaluate(net, [load_frame(p) for p in sel], args.device)
        res.update({"frames": [p.name for p in sel], "size_hw": list(EVAL_SIZE), "order": "fixed (index)",
                    "train_info": info(step)})
        write_text_atomically(eval_path, json_text(res))
        print(json_text({k: res[k] for k in ("learned", "grid")}), end="", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
