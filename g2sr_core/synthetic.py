"""Deterministic procedural indoor scene with exact ground truth, for the demo bag and the tests.

World frame ``map`` is z-up (REP 105). The room is the box ``ROOM_MIN``..``ROOM_MAX`` (6 x 5 x 3 m);
inside stand four boxes and two slanted panels. Every face is a planar rectangle ("quad") with its own
seeded texture (multi-octave value noise plus colour blobs, ``TEXEL`` metres per texel) sampled
bilinearly in the face's own 2D coordinates, with a constant per-face shade (view-independent, so
brightness constancy holds for optical flow). Geometry is fixed; the seed selects the textures.

Depth is exact analytic ray casting of the pixel-centre ray; ground-truth depth is the camera z of the
hit (not the ray length). Colour averages a 2 x 2 grid of sub-pixel rays.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

ROOM_MIN = np.array([-3.0, -2.5, 0.0])
ROOM_MAX = np.array([3.0, 2.5, 3.0])
TEXEL = 0.005  # metres per texel
START_NS = 1_000_000_000  # first stamp of a sequence: ROS treats time 0 as "unset"
_RAY_CHUNK = 8_192  # rays per batch: keeps the [quads, rays] temporaries cache-sized


@dataclass
class SyntheticFrame:
    rgb: np.ndarray  # [H, W, 3] uint8 RGB
    depth: np.ndarray  # [H, W] float32 metres (NaN where nothing is hit)
    K: np.ndarray  # [3, 3] float64
    T_world_cam: np.ndarray  # [4, 4] float64 camera-to-world, optical frame
    stamp_ns: int


@dataclass
class _Quad:
    centre: np.ndarray  # [3]
    e1: np.ndarray  # [3] unit in-plane axis (texture columns)
    e2: np.ndarray  # [3] unit in-plane axis (texture rows)
    half: tuple[float, float]  # half-lengths along e1, e2 (metres)


def _box_quads(centre, size, yaw: float) -> list[_Quad]:
    """Top and four sides of a box standing on the floor, rotated by ``yaw`` about z."""
    c, s = math.cos(yaw), math.sin(yaw)
    ax = np.array([c, s, 0.0])
    ay = np.array([-s, c, 0.0])
    az = np.array([0.0, 0.0, 1.0])
    sx, sy, sz = (0.5 * v for v in size)
    mid = np.array([centre[0], centre[1], sz])
    return [
        _Quad(mid + sz * az, ax, ay, (sx, sy)),
        _Quad(mid + sx * ax, ay, az, (sy, sz)),
        _Quad(mid - sx * ax, ay, az, (sy, sz)),
        _Quad(mid + sy * ay, ax, az, (sx, sz)),
        _Quad(mid - sy * ay, ax, az, (sx, sz)),
    ]


def _panel(bottom_a, bottom_b, top_offset) -> _Quad:
    """Rectangle with bottom edge a->b, leaning along ``top_offset`` (perpendicular to the edge)."""
    a, b, t = (np.asarray(v, dtype=np.float64) for v in (bottom_a, bottom_b, top_offset))
    e1 = b - a
    return _Quad(a + 0.5 * e1 + 0.5 * t, e1 / np.linalg.norm(e1), t / np.linalg.norm(t), (0.5 * np.linalg.norm(e1), 0.5 * np.linalg.norm(t)))


def _scene_quads() -> list[_Quad]:
    lo, hi = ROOM_MIN, ROOM_MAX
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    X, Y, Z = np.eye(3)
    room = [
        _Quad(mid - half[2] * Z, X, Y, (half[0], half[1])),  # floor
        _Quad(mid + half[2] * Z, X, Y, (half[0], half[1])),  # ceiling
        _Quad(mid + half[0] * X, Y, Z, (half[1], half[2])),  # wall +x
        _Quad(mid - half[0] * X, Y, Z, (half[1], half[2])),  # wall -x
        _Quad(mid + half[1] * Y, X, Z, (half[0], half[2])),  # wall +y
        _Quad(mid - half[1] * Y, X, Z, (half[0], half[2])),  # wall -y
    ]
    boxes = (
        _box_quads((2.2, -1.6), (0.8, 0.7, 0.9), 0.0)
        + _box_quads((-2.1, 1.5), (1.0, 0.6, 0.6), 0.5)
        + _box_quads((2.3, 1.8), (0.5, 0.5, 1.3), 0.0)
        + _box_quads((-2.2, -1.7), (0.6, 0.8, 0.45), -0.3)
    )
    panels = [
        _panel((-2.4, -0.9, 0.0), (-2.4, 0.4, 0.0), (-0.55, 0.0, 1.8)),  # board leaning on wall -x
        _panel((2.45, -0.6, 0.0), (2.2, 0.35, 0.0), (0.45, 0.12, 1.1)),  # tilted in two axes, toward wall +x
    ]
    return room + boxes + panels


def _value_noise(rng: np.random.Generator, h: int, w: int, cell: int, channels: int = 1) -> np.ndarray:
    """Smooth noise [h, w] (or [h, w, channels]) in ~[-1, 1]: random values every ``cell`` texels, bicubic."""
    gh, gw = h // cell + 3, w // cell + 3
    grid = rng.uniform(-1.0, 1.0, size=(gh, gw, channels)).astype(np.float32)
    up = cv2.resize(grid, (gw * cell, gh * cell), interpolation=cv2.INTER_CUBIC).reshape(gh * cell, gw * cell, channels)
    oy, ox = rng.integers(0, cell), rng.integers(0, cell)  # random phase: no grid-aligned features
    out = up[oy : oy + h, ox : ox + w]
    return out[..., 0] if channels == 1 else out


def _texture(rng: np.random.Generator, h: int, w: int, shade: float) -> np.ndarray:
    """Procedural texture [h, w, 3] uint8: multi-octave value noise in luminance and chroma plus blobs."""
    base = rng.uniform(0.3, 0.7, size=3).astype(np.float32)
    lum = np.zeros((h, w), np.float32)
    for cell_m, amp in ((0.40, 0.45), (0.15, 0.35), (0.06, 0.25), (0.025, 0.18)):
        lum += amp * _value_noise(rng, h, w, max(2, round(cell_m / TEXEL)))
    lum3 = lum[..., None]
    img = _value_noise(rng, h, w, round(0.2 / TEXEL), channels=3)  # chroma
    img *= 0.12
    img += base
    img += 0.3 * lum3  # in place throughout: textures total ~6 M texels
    # Colour blobs of 3-25 cm: distinct patches that a splat detector and flow can lock onto.
    n_blobs = int(10 * h * w * TEXEL * TEXEL) + 2
    blobs = np.zeros((h, w, 3), np.float32)
    mask = np.zeros((h, w), np.float32)
    for _ in range(n_blobs):
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = tuple(int(v) for v in rng.uniform(0.015, 0.125, size=2) / TEXEL)
        colour = tuple(float(v) for v in rng.uniform(0.05, 0.95, size=3))
        angle = float(rng.uniform(0, 180))
        cv2.ellipse(blobs, centre, axes, angle, 0, 360, colour, -1, cv2.LINE_AA)
        cv2.ellipse(mask, centre, axes, angle, 0, 360, 1.0, -1, cv2.LINE_AA)
    # img += m (blobs + noise - img): blobs keep the noise inside (no flat interiors for flow).
    np.clip(mask, 0.0, 1.0, out=mask)
    mask *= 0.8
    blobs += 0.35 * lum3
    blobs -= img
    blobs *= mask[..., None]
    img += blobs
    img *= shade * 255.0
    np.clip(img, 0, 255, out=img)
    return img.astype(np.uint8)


class SyntheticScene:
    """The procedural room; ``render`` returns ground-truth RGB and depth for any pinhole camera.

    ``quads`` lists the faces (centre, unit axes e1, e2, half-lengths; normal e1 x e2) and ``raycast``
    gives exact hits, so tests can derive any ground truth (normals, visibility) from the same geometry.
    """

    def __init__(self, seed: int = 0):
        self.seed = seed
        self.quads = _scene_quads()
        rng = np.random.default_rng(seed)
        light = np.array([0.3, 0.5, 0.81])
        textures, offsets, sizes = [], [0], []
        for quad in self.quads:
            w = max(2, round(2 * quad.half[0] / TEXEL))
            h = max(2, round(2 * quad.half[1] / TEXEL))
            n = np.cross(quad.e1, quad.e2)
            tex = _texture(rng, h, w, shade=0.7 + 0.3 * abs(float(n @ light)))
            textures.append(tex.reshape(-1, 3))
            offsets.append(offsets[-1] + h * w)
            sizes.append((w, h))
        self._atlas = np.concatenate(textures)  # [sum h*w, 3] uint8
        self._tex_offset = np.array(offsets[:-1], dtype=np.int64)  # [Q]
        self._tex_size = np.array(sizes, dtype=np.float32)  # [Q, 2] (w, h)
        halves = np.array([q.half for q in self.quads])  # [Q, 2]
        self._centres = np.stack([q.centre for q in self.quads])  # [Q, 3]
        # [3 kinds, Q, 3]: normals, e1 / h1, e2 / h2 (scaled so that |coordinate| <= 1 inside the quad).
        self._axes = np.stack(
            [
                np.stack([np.cross(q.e1, q.e2) for q in self.quads]),
                np.stack([q.e1 for q in self.quads]) / halves[:, :1],
                np.stack([q.e2 for q in self.quads]) / halves[:, 1:],
            ]
        )

    def raycast(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest hit of rays ``origin + t dirs`` (origin [3], dirs [R, 3] world, any length).

        -> t [R] (inf where nothing is hit; in units of |dirs|), face index [R] (-1 where none).
        """
        dirs = np.asarray(dirs, np.float64).reshape(-1, 3)
        t, face, _, _ = self._cast(np.asarray(origin, np.float64), dirs.T.astype(np.float32), np.eye(3))
        return t.astype(np.float64), face

    def _cast(self, origin: np.ndarray, g: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, ...]:
        """Rays ``origin + t B g`` for generators g [3, R] float32 (pixels (u, v, 1) with B = R K⁻¹).

        -> t [R] float32, face [R] int64, in-quad coordinates a, b [R] in [-1, 1]. Ray directions are
        linear in g, so one [3, Q, 3] map takes g straight to every quad's (normal, e1, e2) components.
        Plain numpy: single-threaded elementwise work, no thread pool to contend for.
        """
        rel = origin - self._centres  # [Q, 3]
        # Offsets in float64, per-ray work in float32 (1e-7 relative: 0.5 um at 5 m).
        o_n, o_a, o_b = (self._axes * rel).sum(-1).astype(np.float32)[..., None]  # [Q, 1] each
        M = (self._axes @ B).astype(np.float32)  # [3, Q, 3]: component = M[k, q] · g
        ts, faces, aa, bb = [], [], [], []
        for r0 in range(0, g.shape[1], _RAY_CHUNK):
            g0, g1, g2 = g[:, r0 : r0 + _RAY_CHUNK]  # [r] each
            dn, da, db = (M[k, :, :1] * g0 + M[k, :, 1:2] * g1 + M[k, :, 2:] * g2 for k in range(3))  # [Q, r]
            with np.errstate(divide="ignore", invalid="ignore"):  # rays parallel to a plane: inf / nan, masked
                t = -o_n / dn
                a = o_a + t * da
                b = o_b + t * db
                hit = (t > 1e-6) & (np.maximum(np.abs(a), np.abs(b)) <= 1.0)
            t = np.where(hit, t, np.inf)
            face = t.argmin(0)  # [r]
            tmin = np.take_along_axis(t, face[None], 0)[0]
            ts.append(tmin)
            faces.append(np.where(np.isfinite(tmin), face, -1))
            aa.append(np.take_along_axis(a, face[None], 0)[0])
            bb.append(np.take_along_axis(b, face[None], 0)[0])
        return np.concatenate(ts), np.concatenate(faces), np.concatenate(aa), np.concatenate(bb)

    def _shade(self, face: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Bilinear texture lookup -> rgb [R, 3] float32 in [0, 255] (0 where face == -1)."""
        f = np.maximum(face, 0)
        w, h = self._tex_size[f, 0], self._tex_size[f, 1]  # [R]
        x = np.clip((a + 1) * 0.5 * w - 0.5, 0, w - 1)
        y = np.clip((b + 1) * 0.5 * h - 0.5, 0, h - 1)
        x0 = np.minimum(np.floor(x), w - 2)
        y0 = np.minimum(np.floor(y), h - 2)
        fx, fy = (x - x0)[:, None], (y - y0)[:, None]
        wi = w.astype(np.int64)
        idx = self._tex_offset[f] + y0.astype(np.int64) * wi + x0.astype(np.int64)  # [R]
        at = self._atlas
        top = at[idx] * (1 - fx) + at[idx + 1] * fx
        bottom = at[idx + wi] * (1 - fx) + at[idx + wi + 1] * fx
        rgb = top * (1 - fy) + bottom * fy
        rgb[face < 0] = 0
        return rgb.astype(np.float32)

    def render(self, K: np.ndarray, T_world_cam: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """-> rgb [H, W, 3] uint8, depth [H, W] float32 metres (camera z of the hit, NaN where none)."""
        if width <= 0 or height <= 0:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        K = np.asarray(K, np.float64)
        T = np.asarray(T_world_cam, np.float64)
        if K.shape != (3, 3) or T.shape != (4, 4):
            raise ValueError(f"K must be 3x3 and T_world_cam 4x4, got {K.shape} and {T.shape}")
        B = T[:3, :3] @ np.linalg.inv(K)  # pixel (u, v, 1) -> world ray with camera z = 1
        v, u = np.mgrid[0:height, 0:width].reshape(2, -1).astype(np.float32)  # [H*W] each

        def pixels(du: float, dv: float) -> np.ndarray:  # [3, H*W]
            return np.stack([u + du, v + dv, np.ones_like(u)])

        t, _, _, _ = self._cast(T[:3, 3], pixels(0.0, 0.0), B)
        depth = np.where(np.isfinite(t), t, np.nan).reshape(height, width).astype(np.float32)
        rgb = np.zeros((height * width, 3), np.float32)
        for du in (-0.25, 0.25):
            for dv in (-0.25, 0.25):
                _, face, a, b = self._cast(T[:3, 3], pixels(du, dv), B)
                rgb += self._shade(face, a, b)
        rgb = np.clip(np.rint(rgb * 0.25), 0, 255).astype(np.uint8).reshape(height, width, 3)
        return rgb, depth


def default_intrinsics(width: int, height: int) -> np.ndarray:
    """[3, 3] pinhole with 60° horizontal field of view, square pixels, principal point at the image centre."""
    if width <= 0 or height <= 0:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    f = 0.5 * width / math.tan(math.radians(30.0))
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def _look(eye: np.ndarray, forward: np.ndarray) -> np.ndarray:
    """T_world_cam of an optical-frame camera at ``eye`` looking along ``forward``, no roll (world z up)."""
    z = forward / np.linalg.norm(forward)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, eye
    return T


MAX_STEP_M = 0.03  # translation per frame
MAX_STEP_DEG = 1.4  # rotation per frame


def camera_trajectory(num_frames: int, seed: int = 0) -> list[np.ndarray]:
    """Smooth T_world_cam path inside the room: at most ``MAX_STEP_M`` and ``MAX_STEP_DEG`` per frame.

    The camera circles an ellipse around the room centre at 1.3-1.5 m height, slowly panning and
    looking slightly down, so every view shows floor, walls and objects at about 1-5 m.
    """
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    rng = np.random.default_rng(seed)
    ph = rng.uniform(0, 2 * math.pi, size=4)
    direction = 1.0 if rng.uniform() < 0.5 else -1.0

    def pose_params(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = direction * tau + ph[0]
        eye = np.stack([1.1 * np.cos(s), 0.75 * np.sin(s), 1.4 + 0.1 * np.sin(2 * tau + ph[1])], -1)
        yaw = ph[2] + 0.4 * direction * tau + 0.15 * np.sin(0.8 * tau + ph[3])
        pitch = -0.2 + 0.06 * np.sin(0.7 * tau + ph[1])
        fwd = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)], -1)
        return eye, fwd

    # Reparametrise a dense sampling so each frame costs one unit of max(translation, rotation) budget.
    # Path speed is 0.75-1.1 m per radian of tau, so 0.1 rad per frame is ample; ~50 samples per 3 cm.
    step_rad = 0.02 * MAX_STEP_M
    tau = np.arange(0.0, 0.1 * (num_frames + 1), step_rad)
    eye, fwd = pose_params(tau)
    dp = np.linalg.norm(np.diff(eye, axis=0), axis=1)
    dang = np.degrees(np.arccos(np.clip((fwd[1:] * fwd[:-1]).sum(-1), -1.0, 1.0)))
    cost = np.concatenate([[0.0], np.cumsum(np.maximum(dp / MAX_STEP_M, dang / MAX_STEP_DEG))])
    tau_f = np.interp(np.arange(num_frames, dtype=np.float64), cost, tau)
    eye_f, fwd_f = pose_params(tau_f)
    return [_look(e, f) for e, f in zip(eye_f, fwd_f)]


def make_sequence(num_frames: int = 60, width: int = 512, height: int = 384, fps: float = 10.0, seed: int = 0) -> list[SyntheticFrame]:
    """Rendered frames along ``camera_trajectory``; stamps start at ``START_NS`` and advance by 1/fps."""
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    scene = SyntheticScene(seed)
    K = default_intrinsics(width, height)
    frames = []
    for i, T in enumerate(camera_trajectory(num_frames, seed)):
        rgb, depth = scene.render(K, T, width, height)
        frames.append(SyntheticFrame(rgb, depth, K.copy(), T, START_NS + round(i * 1e9 / fps)))
    return frames
