"""Surfels <-> 3D Gaussian Splatting PLY files (the layout 3DGS viewers and SuperSplat read).

Binary little-endian float32 per vertex, in this order:
``x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 opacity scale_0 scale_1 scale_2 rot_0 rot_1 rot_2 rot_3``.
Values are stored as 3DGS stores them: logit opacity, log scales (``scale_2 = log(1e-6)``: surfels are
flat), (w, x, y, z) quaternions, SH degree-0 colour ``f_dc = (rgb - 0.5) / C0``; ``n`` is the third
column of R (the surfel normal). Rows with ``valid == False`` are not written.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import torch

from g2sr_core.files import replace_atomically
from g2sr_core.geometry import quat_to_rotmat
from g2sr_core.types import Surfels

SH_C0 = 0.28209479177387814
FLAT_LOG_SCALE = float(np.log(1e-6))
GS_FIELDS: list[str] = [
    "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
    "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
]
GS_DTYPE = np.dtype([(name, "<f4") for name in GS_FIELDS])
# Normals and the flat third scale are derived data: files from other tools may omit them.
_REQUIRED = [f for f in GS_FIELDS if f not in ("nx", "ny", "nz", "scale_2")]
# Opacity is clamped before the logit so that 0 and 1 stay finite (|logit| <= ~13.8).
_OPACITY_CLAMP = 1e-6

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def surfels_to_gs_records(surfels: Surfels) -> np.ndarray:
    """Surfels (valid rows) -> structured array [N] with the 3DGS fields in PLY order."""
    problem = surfels.shape_problem()
    if problem is not None:
        raise ValueError(f"cannot write surfels: {problem}")
    s = surfels.only_valid()
    means = s.means.detach().to("cpu", torch.float64)  # [N, 3]
    quats = s.quats.detach().to("cpu", torch.float64)  # [N, 4] wxyz
    quats = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    normals = quat_to_rotmat(quats)[:, :, 2]  # [N, 3]
    scales = s.scales.detach().to("cpu", torch.float64).abs().clamp_min(1e-30)  # [N, 2]; |s|, as the renderer reads them
    colors = s.colors.detach().to("cpu", torch.float64)  # [N, 3]
    alpha = s.opacities.detach().to("cpu", torch.float64).clamp(_OPACITY_CLAMP, 1 - _OPACITY_CLAMP)  # [N]
    n = means.shape[0]
    cols = torch.cat([
        means, normals, (colors - 0.5) / SH_C0, torch.logit(alpha)[:, None],
        scales.log(), torch.full((n, 1), FLAT_LOG_SCALE, dtype=torch.float64), quats,
    ], dim=1).numpy().astype("<f4")  # [N, 17]
    return np.ascontiguousarray(cols).view(GS_DTYPE).reshape(n)


def gs_records_to_surfels(records: np.ndarray) -> Surfels:
    """Structured array with (at least) the 3DGS fields -> Surfels (float32, CPU, valid = finite rows)."""
    names = records.dtype.names or ()
    missing = [f for f in _REQUIRED if f not in names]
    if missing:
        raise ValueError(f"splat records lack the 3DGS fields {missing}")

    def col(*fields: str) -> torch.Tensor:
        return torch.from_numpy(np.stack([np.asarray(records[f], dtype=np.float64) for f in fields], axis=-1))

    f = torch.float32
    # in float64, then cast: a row is valid where it is finite *as float32* (a log-scale of 100 or a double
    # x of 1e39 overflows only in the cast)
    means = col("x", "y", "z").to(f)
    quats = col("rot_0", "rot_1", "rot_2", "rot_3")
    norm = quats.norm(dim=-1, keepdim=True)
    quats = (quats / norm.clamp_min(1e-12)).to(f)
    scales = col("scale_0", "scale_1").exp().to(f)
    colors = (col("f_dc_0", "f_dc_1", "f_dc_2") * SH_C0 + 0.5).clamp(0.0, 1.0).to(f)
    opacities = torch.sigmoid(col("opacity")[:, 0]).to(f)
    valid = (
        torch.isfinite(means).all(-1) & torch.isfinite(quats).all(-1) & (norm[:, 0] > 1e-12)
        & torch.isfinite(scales).all(-1) & torch.isfinite(colors).all(-1) & torch.isfinite(opacities)
    )
    z = lambda t: torch.where(valid.view(-1, *([1] * (t.dim() - 1))), t, torch.zeros_like(t))  # noqa: E731
    return Surfels(z(means), z(quats), z(scales), z(colors), z(opacities), valid, None)


def write_splat_ply(path, surfels: Surfels) -> Path:
    """Write a 3DGS PLY atomically (temp file in the same folder, then rename). Returns the path."""
    path = Path(path)
    records = surfels_to_gs_records(surfels)
    # "element vertex N" must be the third line: the 3DGS reference viewer (SIBR) and its forks read the count
    # from there without parsing the header (a comment there made them load 0 splats); comments go last
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {records.shape[0]}\n"
    header += "".join(f"property float {f}\n" for f in GS_FIELDS) + "comment written by g2sr_core.ply\nend_header\n"

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            fh.write(header.encode("ascii"))
            fh.write(records.tobytes())

    return replace_atomically(path, write)


_END_HEADER_LINE = re.compile(rb"^end_header[ \t]*\r?$", re.MULTILINE)


def _parse_header(path: Path, raw: bytes) -> tuple[int, int, np.dtype]:
    """-> (byte offset of the vertex data, vertex count, vertex dtype)."""
    # the end_header *line*: a comment naming it ("data after end_header") misplaced the data by its length
    match = _END_HEADER_LINE.search(raw)
    if not raw.startswith(b"ply") or match is None:
        raise ValueError(f"{path}: not a PLY file (missing 'ply' magic or 'end_header')")
    end = match.start()
    nl = raw.find(b"\n", end)
    if nl < 0:
        raise ValueError(f"{path}: PLY header is not terminated by a newline")
    lines = raw[:end].decode("ascii", errors="replace").replace("\r", "").split("\n")
    order = None
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    for line in lines[1:]:
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            if len(tok) < 2 or tok[1] not in ("binary_little_endian", "binary_big_endian"):
                raise ValueError(f"{path}: unsupported PLY format {' '.join(tok[1:])!r} (binary only)")
            order = "<" if tok[1] == "binary_little_endian" else ">"
        elif tok[0] == "element" and len(tok) == 3:
            if not tok[2].isdigit():  # a negative count read every trailing byte as vertices
                raise ValueError(f"{path}: bad PLY element count in {line!r} (expected an integer >= 0)")
            elements.append((tok[1], int(tok[2]), []))
        elif tok[0] == "property" and elements:
            if tok[1] == "list":
                raise ValueError(f"{path}: list property {tok[-1]!r} in element {elements[-1][0]!r} is not supported")
            if len(tok) != 3 or tok[1] not in _PLY_TYPES:
                raise ValueError(f"{path}: bad PLY property line {line!r}")
            elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
        else:
            raise ValueError(f"{path}: bad PLY header line {line!r}")
    if order is None:
        raise ValueError(f"{path}: PLY header has no format line")
    offset = nl + 1
    for name, count, props in elements:
        dtype = np.dtype([(p, order + t) for p, t in props])
        if name == "vertex":
            return offset, count, dtype
        offset += count * dtype.itemsize  # skip fixed-size elements stored before the vertices
    raise ValueError(f"{path}: PLY has no 'vertex' element")


def read_splat_ply(path) -> Surfels:
    """Read a 3DGS PLY (ours or another tool's; extra properties ignored) -> Surfels."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such PLY file")
    raw = path.read_bytes()
    offset, count, dtype = _parse_header(path, raw)
    missing = [f for f in _REQUIRED if f not in (dtype.names or ())]
    if missing:
        raise ValueError(f"{path}: PLY vertex element lacks the 3DGS properties {missing}")
    need = count * dtype.itemsize
    if len(raw) - offset < need:
        raise ValueError(f"{path}: truncated PLY: {len(raw) - offset} data bytes for {count} vertices of {dtype.itemsize} bytes")
    records = np.frombuffer(raw, dtype=dtype, count=count, offset=offset)
    return gs_records_to_surfels(records)
