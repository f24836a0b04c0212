"""Detect–track–triangulate: 2 or 3 posed RGB images -> metric surfels (DESIGN.md, "The method")."""
from __future__ import annotations

import math
import time
from collections import OrderedDict
from contextlib import contextmanager
from dataclasses import dataclass, field, fields, replace
from typing import Hashable, Iterator, Sequence

import numpy as np
import torch
from torch import Tensor

from g2sr_core.detect import DetectorConfig, build_detector
from g2sr_core.flow import FlowConfig, build_flow, flows_forward_backward
from g2sr_core.image import fit_to_multiple, image_std, to_rgb_float
from g2sr_core.render import render_surfels
from g2sr_core.profiling import synchronize
from g2sr_core.track import BORDER_MARGIN_PX, track_splats, trackable_blocks
from g2sr_core.triangulate import TriangulationConfig, triangulate_surfels
from g2sr_core.types import Camera, Splats2D, Surfels, as_index, camera_problem, integer_settings_problem

THREE_VIEW_MODES = ("joint", "pairs")
# Camera centres farther than this from the world origin are refused: cameras, 2D splats and surfels are
# float32 (~1 mm resolution at 10 km, 0.5 m at UTM northings), so a UTM-framed map would give garbage
# quietly (a window 5,400 km out: AbsRel 2.4 -> 52 %). Map in a local frame (REP 105 map/odom).
MAX_WORLD_COORDINATE_M = 1.0e4
# A view whose pixels all but agree (a capped lens, a black frame) carries no correspondence: flow over it
# is whatever the smoothness term makes of nothing, and it triangulated into a phantom surface (468 "valid"
# surfels at 35 % AbsRel from two constant images). Its problems are skipped. Real images: std >= 0.05.
UNIFORM_VIEW_STD = 1.0 / 255.0
# what such a view usually is, for the messages that name one (node, replay)
UNIFORM_VIEW_CAUSES = "a black frame, a covered lens, or 10/12-bit data in a 16-bit encoding (read as a fraction of 65535)"
# Block size s ceiling: a block holds T splats, so s = 64 already means a splat per 1,000 pixels or fewer
MAX_BLOCK_SIZE = 64


@dataclass
class ReconstructorConfig:
    """Everything the reconstruction step needs; the node's parameters map onto this."""

    detector: str = "learned"  # "learned" | "grid"
    weights_path: str | None = None  # None: the weights shipped in g2sr_core/weights/
    block_size: int = 8  # s
    splats_per_block: int = 4  # T
    flow_preset: str = "medium"  # OpenCV DIS preset
    # DIS finest pyramid level, None = the preset's (medium: 1, half resolution). 0 (full resolution) is
    # more accurate on real data and ~3x the flow time (README, "Accuracy knobs")
    flow_finest_scale: int | None = None
    fb_threshold_px: float = 3.0  # forward-backward check
    border_margin_px: float = BORDER_MARGIN_PX  # sigma points closer to an image border: DIS flow unreliable there
    min_splat_opacity: float = 0.05  # near-transparent detections are not worth triangulating
    # "pairs": (0,1) + (1,2) concatenated (the paper; better AbsRel, delta and coverage on 7-Scenes, README);
    # "joint": the reference tracked into both other views, one 3-observation triangulation per splat
    three_view_mode: str = "pairs"
    device: str = "cpu"
    compile_detector: bool = True  # fuse the learned detector's decoder with torch.compile (g2sr_core.compiled)
    detector_bf16: bool = True  # bfloat16 detector on CPUs with native bf16 (DetectorConfig.bf16_on_cpu)
    triangulation: TriangulationConfig = field(default_factory=TriangulationConfig)

    def validate(self) -> None:
        problem = integer_settings_problem(self)
        if problem is not None:
            raise ValueError(problem)
        try:
            kind = torch.device(self.device).type
        except (RuntimeError, TypeError):
            kind = None
        if kind not in ("cpu", "cuda"):
            raise ValueError(f"device must be 'cpu' or 'cuda[:N]', got {self.device!r}")
        if self.detector not in ("learned", "grid"):
            raise ValueError(f"detector must be 'learned' or 'grid', got {self.detector!r}")
        if not 2 <= self.block_size <= MAX_BLOCK_SIZE or not 1 <= self.splats_per_block <= self.block_size ** 2:
            raise ValueError(f"block_size must be 2..{MAX_BLOCK_SIZE} and splats_per_block 1..block_size² (a splat per "
                             f"pixel at most), got {self.block_size}, {self.splats_per_block}")
        if self.three_view_mode not in THREE_VIEW_MODES:
            raise ValueError(f"three_view_mode must be one of {THREE_VIEW_MODES}, got {self.three_view_mode!r}")
        # written as "not in range" so that NaN fails too (it would fail every track, silently)
        if not 0 < self.fb_threshold_px < math.inf:
            raise ValueError(f"fb_threshold_px must be > 0 and finite, got {self.fb_threshold_px}")
        if self.flow_finest_scale is not None and self.flow_finest_scale < 0:
            raise ValueError(f"flow_finest_scale must be None or >= 0, got {self.flow_finest_scale}")
        if not 0 <= self.border_margin_px < math.inf:
            raise ValueError(f"border_margin_px must be >= 0 and finite, got {self.border_margin_px}")
        if not 0 <= self.min_splat_opacity < 1:
            raise ValueError(f"min_splat_opacity must be in [0, 1), got {self.min_splat_opacity}")
        if kind == "cuda":
            if not torch.cuda.is_available():
                raise ValueError(f"device {self.device!r} requested but CUDA is not available")
            index, count = torch.device(self.device).index, torch.cuda.device_count()
            if index is not None and index >= count:  # else "invalid device ordinal" deep in the detector
                raise ValueError(f"device {self.device!r} requested but this machine has {count} CUDA device(s): cuda:0..cuda:{count - 1}")
        self.triangulation.validate()

    def flow_config(self) -> FlowConfig:
        """The flow these settings ask for (the dense baseline takes it too, to share the flow)."""
        return FlowConfig(dis_preset=self.flow_preset, finest_scale=self.flow_finest_scale)


def _parse_setting(name: str, kind: str, text: str):
    """text -> a value of the field annotation ``kind`` ("float", "int | None", ...)."""
    if "None" in kind and text.lower() == "none":
        return None
    base = kind.split("|")[0].strip()
    if base == "bool":
        if text.lower() in ("true", "1", "yes"):
            return True
        if text.lower() in ("false", "0", "no"):
            return False
        raise ValueError(f"{name}: expected true or false, got {text!r}")
    try:
        return {"int": int, "float": float, "str": str}[base](text)
    except (KeyError, ValueError):
        raise ValueError(f"{name}: cannot read {text!r} as {kind}") from None


def override_config(config: "ReconstructorConfig", settings: Sequence[str]) -> "ReconstructorConfig":
    """A copy of config with NAME=VALUE settings applied (command lines: ``--set``). NAME is a field of
    ReconstructorConfig or ``triangulation.FIELD``; VALUE is read by the field's type ("none" for
    optional fields). Unknown names and unreadable values raise ValueError naming what can be set."""
    top = {f.name: str(f.type) for f in fields(ReconstructorConfig) if f.name != "triangulation"}
    tri = {f.name: str(f.type) for f in fields(TriangulationConfig)}
    changes: dict[str, object] = {}
    tri_changes: dict[str, object] = {}
    for item in settings:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep:
            raise ValueError(f"setting {item!r} is not NAME=VALUE")
        if name.startswith("triangulation.") and name[len("triangulation."):] in tri:
            key = name[len("triangulation."):]
            tri_changes[key] = _parse_setting(name, tri[key], text.strip())
        elif name in top:
            changes[name] = _parse_setting(name, top[name], text.strip())
        else:
            names = sorted(top) + sorted(f"triangulation.{k}" for k in tri)
            raise ValueError(f"unknown setting {name!r}; settable: {', '.join(names)}")
    out = replace(config, **changes)
    if tri_changes:
        out = replace(out, triangulation=replace(out.triangulation, **tri_changes))
    out.validate()
    return out


@dataclass
class Reconstruction:
    surfels: Surfels  # valid surfels only, world frame
    timings_ms: dict[str, float]  # per stage: detect, flow, track, triangulate, total
    num_detected: int  # splats detected (all reference views; in the blocks that can track, ``trackable_blocks``)
    num_tracked: int  # splats with enough valid tracks to triangulate
    cameras: list[Camera]  # the cameras actually used (cropped to multiples of block_size)
    # the surfels of this call's own triangulation problems, without those reused from the cache
    # (``keys``): what a map should add, where ``surfels`` is the whole window
    new_surfels: Surfels | None = None
    # views whose pixels all but agree (std < UNIFORM_VIEW_STD): their problems gave no surfel
    uniform_views: tuple[int, ...] = ()


class _StageTimer:
    STAGES = ("flow", "detect", "track", "triangulate", "total")

    def __init__(self, device: torch.device):
        self.device = device
        self.ms: dict[str, float] = dict.fromkeys(self.STAGES, 0.0)  # every stage, 0 where a window skips it

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        synchronize(self.device)
        t0 = time.perf_counter()
        yield
        synchronize(self.device)
        self.ms[name] = self.ms.get(name, 0.0) + 1e3 * (time.perf_counter() - t0)


class Reconstructor:
    """Holds the detector and flow estimator; ``reconstruct`` runs one window."""

    PROBLEM_CACHE_SIZE = 4  # solved (reference, tracked views) problems kept for reuse

    def __init__(self, config: ReconstructorConfig | None = None):
        self.config = config or ReconstructorConfig()
        self.config.validate()
        self.device = torch.device(self.config.device)
        self.detector = build_detector(
            DetectorConfig(
                kind=self.config.detector,
                block_size=self.config.block_size,
                splats_per_block=self.config.splats_per_block,
                weights_path=self.config.weights_path,
                device=self.config.device,
                compile_decoder=self.config.compile_detector,
                bf16_on_cpu=self.config.detector_bf16,
            )
        )
        self.flow = build_flow(self.config.flow_config())
        # (reference key, tracked keys) -> valid surfels, for windows that share a view pair (3-view
        # pairs mode over sliding keyframe windows recomputes every pair once otherwise)
        self._problem_cache: OrderedDict[tuple, tuple[Surfels, int, int]] = OrderedDict()

    @property
    def compiles_kernels(self) -> bool:
        """Whether this reconstructor's detector or triangulation kernels get compiled (see warm_up)."""
        from g2sr_core.compiled import will_compile

        detector_compiles = self.config.detector == "learned" and will_compile(self.config.compile_detector)
        return detector_compiles or will_compile(self.config.triangulation.compile_kernels)

    def warm_up(self, views: int = 2) -> float:
        """Compile the detector's, the triangulation's and the renderer's kernels now rather than in the
        first real window: reconstructs one small synthetic window of ``views`` views and renders it (the
        node, replay and bench render every window). -> seconds taken (0 when nothing compiles).
        May run in one thread while another reconstructs (the node does): it passes no keys, so the
        reuse cache is untouched, and the detector and flow only read shared state."""
        from g2sr_core.synthetic import make_sequence

        if not self.compiles_kernels:
            return 0.0
        t0 = time.perf_counter()
        frames = make_sequence(2 * views - 1, width=16 * self.config.block_size, height=12 * self.config.block_size)[::2]
        cams = [Camera.from_arrays(f.K, f.T_world_cam, f.rgb.shape[1], f.rgb.shape[0]) for f in frames]
        out = self.reconstruct([f.rgb for f in frames], cams)
        render_surfels(cams[0], out.surfels)  # the renderer moves the camera and keeps only valid surfels itself
        return time.perf_counter() - t0

    def clear_cache(self) -> None:
        """Forget reusable problems (e.g. when the map they were added to is reset)."""
        self._problem_cache.clear()

    def _prepare(self, images: Sequence[np.ndarray | Tensor], cameras: Sequence[Camera]) -> tuple[list[Tensor], list[Camera]]:
        if len(images) != len(cameras):
            raise ValueError(f"got {len(images)} images but {len(cameras)} cameras")
        if len(images) not in (2, 3):
            raise ValueError(f"a window has 2 or 3 views, got {len(images)}")
        out_imgs, out_cams = [], []
        for i, (img, cam) in enumerate(zip(images, cameras)):
            problem = camera_problem(cam)
            if problem is not None:
                raise ValueError(f"view {i}: {problem}")
            t = to_rgb_float(img, device=self.device)  # [3, H, W], from [H, W, 3] or [3, H, W]
            h, w = int(t.shape[1]), int(t.shape[2])  # of the image as read: a [3, H, W] one was "W x 3"
            if (w, h) != (cam.width, cam.height):
                raise ValueError(f"view {i}: image is {w}x{h} but its camera is {cam.width}x{cam.height}")
            far = float(cam.T_world_cam[:3, 3].abs().max())
            if far > MAX_WORLD_COORDINATE_M:
                raise ValueError(f"view {i}: camera is {far:.6g} m from the world origin (limit {MAX_WORLD_COORDINATE_M:g} m): "
                                 "the float32 maths cannot resolve millimetres there; use a local map frame near the robot")
            t, c = fit_to_multiple(t, cam.to(self.device), self.config.block_size)
            if 2 * self.config.border_margin_px > min(c.width, c.height) - 1:
                raise ValueError(f"border_margin_px {self.config.border_margin_px:g} leaves no pixel of a {c.width}x{c.height} "
                                 f"image to track (at most {(min(c.width, c.height) - 1) / 2:g} px for this size)")
            if out_imgs and (w, h) != (cameras[0].width, cameras[0].height):
                raise ValueError(f"view {i} is {w}x{h} but view 0 is {cameras[0].width}x{cameras[0].height}: "
                                 "the views of a window must have one size")
            out_imgs.append(t)
            out_cams.append(c)
        return out_imgs, out_cams

    def _detect(self, images: list[Tensor], blocks: list[Tensor]) -> list[Splats2D]:
        """Detect in each [3, H, W] image, in its blocks [Hb, Wb] (bool) only; one call (3-view pairs: both
        references at once)."""
        if not images:
            return []
        return [s.select(s.opacities >= self.config.min_splat_opacity)
                for s in self.detector.detect(torch.stack(images), torch.stack(blocks))]

    def _triangulate_tracks(self, cams: list[Camera], ref: Splats2D, tracks: list) -> Surfels:
        n = len(ref)
        eye = torch.eye(2, dtype=ref.covs.dtype, device=ref.covs.device).expand(n, 2, 2)
        means2d = torch.stack([ref.means] + [t.splats.means for t in tracks])  # [K, N, 2]
        covs2d = torch.stack([ref.covs] + [t.splats.covs for t in tracks])  # [K, N, 2, 2]
        affines = torch.stack([eye] + [t.affines for t in tracks])  # [K, N, 2, 2]
        valid = torch.stack([torch.ones(n, dtype=torch.bool, device=ref.means.device)] + [t.valid for t in tracks])  # [K, N]
        return triangulate_surfels(cams, means2d, covs2d, affines, valid, ref.colors, ref.opacities, self.config.triangulation)

    @torch.inference_mode()
    def reconstruct(self, images: Sequence[np.ndarray | Tensor], cameras: Sequence[Camera],
                    keys: Sequence[Hashable] | None = None) -> Reconstruction:
        """images: 2-3 x [H, W, 3] RGB (uint8 or float), view 0 = reference; cameras: matching posed cameras.

        keys: optional identity per view (e.g. keyframe stamps; same key = same image and pose). A
        triangulation problem whose views were all solved in a recent call is reused, not recomputed.
        """
        if keys is not None and len(keys) != len(images):
            raise ValueError(f"got {len(keys)} keys for {len(images)} images")
        timer = _StageTimer(self.device)
        with timer("total"):
            imgs, cams = self._prepare(images, cameras)
            joint = len(imgs) == 2 or self.config.three_view_mode == "joint"
            # (reference index, tracked view indices) per triangulation problem
            problems = [(0, list(range(1, len(imgs))))] if joint else [(0, [1]), (1, [2])]
            parts: list[Surfels | None] = [None] * len(problems)
            new_parts, todo, n_det, n_trk = [], [], 0, 0
            uniform = [image_std(im) < UNIFORM_VIEW_STD for im in imgs]
            for p, (ref_i, others) in enumerate(problems):
                key = None if keys is None else (keys[ref_i], tuple(keys[k] for k in others))
                if any(uniform[k] for k in (ref_i, *others)):
                    parts[p] = Surfels.empty(self.device)
                    new_parts.append(parts[p])
                elif key in self._problem_cache:
                    self._problem_cache.move_to_end(key)
                    parts[p], det, trk = self._problem_cache[key]
                    n_det, n_trk = n_det + det, n_trk + trk
                else:
                    todo.append((p, key, ref_i, others))
            with timer("flow"):  # every view pair of every problem at once: the flow pool stays busy
                pairs = [(ref_i, k) for _, _, ref_i, others in todo for k in others]
                # on the host, where DIS makes them and trackable_blocks reads them; then to the device once
                host_flows = dict(zip(pairs, flows_forward_backward(self.flow, [(imgs[r], imgs[k]) for r, k in pairs], "cpu")))
                flows = {pair: (f.to(self.device), b.to(self.device)) for pair, (f, b) in host_flows.items()}
            with timer("detect"):
                # only in the blocks where some splat can track into some other view (the rest would be
                # decoded to be dropped: ~24 % of the blocks of a 7-Scenes pair)
                blocks = [torch.stack([trackable_blocks(host_flows[(ref_i, k)][0], self.config.block_size, self.config.border_margin_px)
                                       for k in others]).any(0) for _, _, ref_i, others in todo]
                refs = self._detect([imgs[ref_i] for _, _, ref_i, _ in todo], blocks)
            for (p, key, ref_i, others), ref in zip(todo, refs):
                with timer("track"):
                    tracks = [track_splats(ref, *flows[(ref_i, k)], fb_threshold_px=self.config.fb_threshold_px,
                                           border_margin_px=self.config.border_margin_px) for k in others]
                    seen = as_index(torch.stack([t.valid for t in tracks]).any(0))  # splats tracked into some other view
                    trk = seen.numel()
                with timer("triangulate"):
                    # only the tracked splats: the rest cannot triangulate (on the 7-Scenes pairs ~45 % of
                    # the detections), and the solver's set-up would pay for them
                    surfels = self._triangulate_tracks([cams[ref_i]] + [cams[k] for k in others], ref.select(seen),
                                                       [t.select(seen) for t in tracks]).only_valid()
                parts[p] = surfels
                new_parts.append(surfels)
                n_det, n_trk = n_det + len(ref), n_trk + trk
                if key is not None:
                    self._problem_cache[key] = (surfels, len(ref), trk)
                    while len(self._problem_cache) > self.PROBLEM_CACHE_SIZE:
                        self._problem_cache.popitem(last=False)
            out = Surfels.cat(parts)
            if len(new_parts) == len(parts):
                new = out
            else:
                new = Surfels.cat(new_parts) if new_parts else out.select(torch.zeros(len(out), dtype=torch.bool, device=out.means.device))
        return Reconstruction(out, timer.ms, n_det, n_trk, cams, new, tuple(i for i, u in enumerate(uniform) if u))
