"""Plain dataclasses of tensors, batched over splats and movable between devices."""
from __future__ import annotations

import numbers
from dataclasses import dataclass, fields, replace
from typing import Optional

import numpy as np
import torch
from torch import Tensor


def _move(obj, device=None, dtype=None):
    """Copy of a tensor dataclass with float tensors cast to ``dtype`` and all moved to ``device``."""
    changes = {}
    for f in fields(obj):
        value = getattr(obj, f.name)
        if isinstance(value, Tensor):
            if dtype is not None and value.is_floating_point():
                value = value.to(dtype=dtype)
            changes[f.name] = value.to(device) if device is not None else value
    return replace(obj, **changes)


@dataclass
class Camera:
    """Pinhole camera with its pose."""

    K: Tensor  # [3, 3] intrinsics
    T_world_cam: Tensor  # [4, 4] camera-to-world
    width: int
    height: int

    @classmethod
    def from_arrays(cls, K, T_world_cam, width: int, height: int, dtype: torch.dtype = torch.float32) -> "Camera":
        """From array-likes (numpy K [3, 3] and T_world_cam [4, 4], e.g. decoded messages)."""
        return cls(torch.as_tensor(K, dtype=dtype), torch.as_tensor(T_world_cam, dtype=dtype), width, height)

    @property
    def T_cam_world(self) -> Tensor:  # [4, 4]
        return torch.linalg.inv(self.T_world_cam)

    @property
    def R_cw(self) -> Tensor:  # [3, 3]
        return self.T_cam_world[:3, :3]

    @property
    def t_cw(self) -> Tensor:  # [3]
        return self.T_cam_world[:3, 3]

    @property
    def center(self) -> Tensor:  # [3] camera centre in world
        return self.T_world_cam[:3, 3]

    @property
    def device(self) -> torch.device:
        return self.K.device

    def to(self, device=None, dtype=None) -> "Camera":
        return _move(self, device, dtype)

    def scaled(self, sx: float, sy: float, width: int, height: int) -> "Camera":
        """Camera of an image resized by (sx, sy): pixel centres stay at integer coordinates."""
        K = self.K.clone()
        K[0, 0] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return Camera(K, self.T_world_cam, width, height)

    def cropped(self, left: int, top: int, width: int, height: int) -> "Camera":
        K = self.K.clone()
        K[0, 2] -= left
        K[1, 2] -= top
        return Camera(K, self.T_world_cam, width, height)


# |R^T R - I| and |bottom row - (0, 0, 0, 1)| beyond this: not a rigid pose (float32 round-off is ~1e-7)
RIGID_TOLERANCE = 1e-3
# Largest skew K[0, 1] accepted, as a fraction of fx: every projection here models none (fx, fy, cx, cy),
# so a skew s shifts a pixel v px off-centre vertically by s/fy * v px (here at most ~0.3 px at 300 px)
MAX_SKEW_RATIO = 1e-3


# Largest fx, fy, |cx|, |cy| accepted, in pixels: a 10,000-px image at a 0.06 degree field of view. Beyond, no
# camera: fx = 1e300 passed every other check, then overflowed float32 in the solver (every splat invalid)
MAX_INTRINSIC_PX = 1e7


def intrinsics_range_problem(fx: float, fy: float, cx: float, cy: float) -> str | None:
    """What is wrong with intrinsics beyond MAX_INTRINSIC_PX, or None (camera_problem's, msg_adapters'
    pinhole_problem's and g2sr-make-bag's one wording)."""
    if max(abs(fx), abs(fy), abs(cx), abs(cy)) <= MAX_INTRINSIC_PX:
        return None
    return (f"intrinsics fx {fx:g}, fy {fy:g}, cx {cx:g}, cy {cy:g} px beyond {MAX_INTRINSIC_PX:g} px, which no camera has "
            "(a 10,000-px image at a 0.06 degree field of view)")


def skew_problem(fx: float, skew: float) -> str | None:
    """What is wrong with a camera's skew K[0, 1] beyond MAX_SKEW_RATIO fx, or None (camera_problem's and
    msg_adapters' pinhole_problem's one wording)."""
    if abs(skew) <= MAX_SKEW_RATIO * fx:
        return None
    return (f"a skew of {skew:g} px, which the projection does not model (at most {MAX_SKEW_RATIO:g} fx): "
            "rectify the images, or calibrate without skew")


def integer_settings_problem(config) -> str | None:
    """The first field of a settings dataclass annotated ``int`` (or ``int | None``) whose value is not an
    integer, or None: a float block size looked for the weights file "detector_s8.0_t4.pt", a float
    iteration count failed inside the solver's loop."""
    for f in fields(config):
        kind = "int" if f.type is int else str(f.type).replace(" ", "").replace("typing.", "")  # a string under PEP 563
        if kind in ("int", "int|None", "None|int", "Optional[int]"):
            value = getattr(config, f.name)
            if not (value is None and kind != "int") and (isinstance(value, bool) or not isinstance(value, numbers.Integral)):
                return f"{f.name} must be an integer, got {value!r}"
    return None


def camera_problem(cam: Camera) -> str | None:
    """What makes ``cam`` no pinhole camera with a rigid pose, or None: K [3, 3] finite with fx, fy > 0,
    K[1, 0] = 0, no skew (|K[0, 1]| <= MAX_SKEW_RATIO fx), fx, fy, |cx|, |cy| <= MAX_INTRINSIC_PX and last row (0, 0, 1); T_world_cam [4, 4] finite with bottom row (0, 0, 0, 1) and a
    right-handed rotation; width and height positive integers. A transposed K or pose, a scaled K or a
    mirrored rotation otherwise reconstruct silently wrong (at 64-109 % AbsRel)."""
    if not isinstance(cam, Camera):
        return f"expected a Camera (Camera.from_arrays builds one from K and a pose), got {type(cam).__name__}"
    K, T = cam.K, cam.T_world_cam
    if not (isinstance(K, Tensor) and isinstance(T, Tensor)):
        return f"K and T_world_cam must be tensors (Camera.from_arrays converts arrays), got {type(K).__name__}, {type(T).__name__}"
    if tuple(K.shape) != (3, 3) or tuple(T.shape) != (4, 4):
        return f"K must be [3, 3] and T_world_cam [4, 4], got {tuple(K.shape)}, {tuple(T.shape)}"
    if not all(isinstance(n, numbers.Integral) and not isinstance(n, bool) and n > 0 for n in (cam.width, cam.height)):
        return f"width and height must be positive integers, got {cam.width!r} x {cam.height!r}"
    # numpy on the host: ~20 checks on 3x3 and 4x4 values, each a torch op of ~15 us (0.4 ms a camera, 0.05 in numpy)
    K64, T64 = K.detach().to("cpu", torch.float64).numpy(), T.detach().to("cpu", torch.float64).numpy()
    if not (np.isfinite(K64).all() and np.isfinite(T64).all()):
        return "non-finite intrinsics or pose"
    if not (K64[0, 0] > 0 and K64[1, 1] > 0):
        return f"focal lengths must be positive, got fx {float(K64[0, 0]):g}, fy {float(K64[1, 1]):g}"
    if K64[1, 0] != 0 or np.abs(K64[2] - (0.0, 0.0, 1.0)).max() > 1e-6:
        return f"K is not a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] (transposed?): {K64.tolist()}"
    skew = skew_problem(float(K64[0, 0]), float(K64[0, 1]))
    if skew is not None:
        return f"K has {skew}"
    beyond = intrinsics_range_problem(*(float(K64[i, j]) for i, j in ((0, 0), (1, 1), (0, 2), (1, 2))))
    if beyond is not None:
        return f"K has {beyond}"
    return rigid_pose_problem(T64)


def rigid_pose_problem(T: np.ndarray) -> str | None:
    """What makes a finite [4, 4] float64 T_world_cam no rigid transform with a right-handed rotation, or None."""
    R = T[:3, :3]
    bottom = np.abs(T[3] - (0.0, 0.0, 0.0, 1.0)).max()
    if bottom > RIGID_TOLERANCE or np.abs(R.T @ R - np.eye(3)).max() > RIGID_TOLERANCE:
        return f"T_world_cam is not a rigid transform [[R, t], [0, 0, 0, 1]] (transposed?): {T.tolist()}"
    if np.linalg.det(R) < 0:
        return "T_world_cam's rotation is a reflection (det -1): a left-handed frame"
    return None


def take_rows(t: Tensor, idx: Tensor) -> Tensor:
    """t[idx] for non-negative integer indices idx [M] into dim 0 -> [M, ...]. index_select copies whole
    rows: on CPU 2-3x faster than advanced indexing of an [N, ...] tensor (docs/performance-log.md, session 15)."""
    return t.index_select(0, idx.to(t.device))


def put_rows(t: Tensor, idx: Tensor, rows: Tensor) -> None:
    """t[idx] = rows in place, for distinct non-negative int64 indices idx [M] (index_copy_: ~1.7x faster on CPU)."""
    t.index_copy_(0, idx, rows)


def as_index(mask: Tensor) -> Tensor:
    """A selection as indices for ``take_rows``: bool [N] -> the indices where True (searched once, where
    indexing each field with the mask would search it per field); integer indices [M] pass through."""
    if mask.dtype != torch.bool:
        if mask.is_floating_point() or mask.is_complex():
            raise ValueError(f"a selection must be a bool mask or integer indices, got {mask.dtype}")
        if mask.ndim != 1:
            raise ValueError(f"selection indices must be [M], got shape {tuple(mask.shape)}")
        if mask.numel() and int(mask.min()) < 0:
            raise ValueError("selection indices must be >= 0 (no counting from the end)")
        return mask
    if mask.ndim != 1:
        raise ValueError(f"a selection mask must be [N], got shape {tuple(mask.shape)}")
    return mask.nonzero()[:, 0]


@dataclass
class Splats2D:
    """2D Gaussian splats in one image."""

    means: Tensor  # [N, 2] (u, v) pixels
    covs: Tensor  # [N, 2, 2] pixel^2
    colors: Tensor  # [N, 3] rgb in [0, 1]
    opacities: Tensor  # [N] in [0, 1]

    def __len__(self) -> int:
        return self.means.shape[0]

    def to(self, device=None, dtype=None) -> "Splats2D":
        return _move(self, device, dtype)

    def select(self, mask: Tensor) -> "Splats2D":
        """The splats where mask [N] (bool or indices) selects."""
        idx = as_index(mask)
        return Splats2D(*(take_rows(t, idx) for t in (self.means, self.covs, self.colors, self.opacities)))


@dataclass
class Surfels:
    """3D Gaussian surfels (flat 3D Gaussians) in the world frame."""

    means: Tensor  # [N, 3] metres
    quats: Tensor  # [N, 4] (w, x, y, z), R = [t_u t_v n]
    scales: Tensor  # [N, 2] (s_u, s_v) metres
    colors: Tensor  # [N, 3] rgb in [0, 1]
    opacities: Tensor  # [N] in [0, 1]
    valid: Optional[Tensor] = None  # [N] bool
    residual: Optional[Tensor] = None  # [N] final squared-Hellinger objective (sum over views)

    def __len__(self) -> int:
        return self.means.shape[0]

    def shape_problem(self) -> str | None:
        """None when every field has the shape documented above, else what differs (the public entry points
        refuse it: e.g. 3DGS-style [N, 3] scales or [N, 1] opacities failed deep in torch, and a short
        ``valid`` silently dropped the surfels it did not cover)."""
        if self.means.ndim != 2 or self.means.shape[1] != 3:
            return f"means must be [N, 3], got {tuple(self.means.shape)}"
        n = self.means.shape[0]
        fields = (("quats", self.quats, (4,)), ("scales", self.scales, (2,)), ("colors", self.colors, (3,)),
                  ("opacities", self.opacities, ()), ("valid", self.valid, ()), ("residual", self.residual, ()))
        for name, t, tail in fields:
            if t is not None and tuple(t.shape) != (n, *tail):
                return f"{name} must be [{', '.join(['N', *map(str, tail)])}] with N = {n} (means), got {tuple(t.shape)}"
        return None

    @property
    def device(self) -> torch.device:
        return self.means.device

    def to(self, device=None, dtype=None) -> "Surfels":
        return _move(self, device, dtype)

    def select(self, mask: Tensor) -> "Surfels":
        """The surfels where mask [N] (bool or indices) selects."""
        idx = as_index(mask)
        return Surfels(
            *(take_rows(t, idx) for t in (self.means, self.quats, self.scales, self.colors, self.opacities)),
            None if self.valid is None else take_rows(self.valid, idx),
            None if self.residual is None else take_rows(self.residual, idx),
        )

    def only_valid(self) -> "Surfels":
        # valid is a mask: an integer 0/1 one must not be read as row indices
        return self if self.valid is None else self.select(self.valid.to(torch.bool))

    @staticmethod
    def cat(parts: list["Surfels"]) -> "Surfels":
        if not parts:
            raise ValueError("Surfels.cat needs at least one part")

        def opt(name):
            vals = [getattr(p, name) for p in parts]
            return None if any(v is None for v in vals) else torch.cat(vals)

        return Surfels(
            torch.cat([p.means for p in parts]),
            torch.cat([p.quats for p in parts]),
            torch.cat([p.scales for p in parts]),
            torch.cat([p.colors for p in parts]),
            torch.cat([p.opacities for p in parts]),
            opt("valid"),
            opt("residual"),
        )

    @staticmethod
    def empty(device=None, dtype=torch.float32) -> "Surfels":
        z = lambda *s: torch.zeros(*s, device=device, dtype=dtype)  # noqa: E731
        return Surfels(z(0, 3), z(0, 4), z(0, 2), z(0, 3), z(0), torch.zeros(0, dtype=torch.bool, device=device), z(0))
