import numpy as np
import pytest
import torch

from g2sr_core.geometry import quat_to_rotmat, rotmat_to_quat, so3_exp
from g2sr_core.ply import GS_FIELDS, SH_C0, gs_records_to_surfels, read_splat_ply, surfels_to_gs_records, write_splat_ply
from g2sr_core.types import Surfels

HEADER_ORDER = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
                "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


def make_surfels(n=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return Surfels(
        means=torch.randn(n, 3, generator=g) * 2,
        quats=rotmat_to_quat(so3_exp(torch.randn(n, 3, generator=g))),
        scales=torch.rand(n, 2, generator=g) * 0.1 + 1e-3,
        colors=torch.rand(n, 3, generator=g),
        opacities=torch.rand(n, generator=g) * 0.98 + 0.01,
        valid=torch.arange(n) % 5 != 0,
    )


def test_write_read_round_trip(tmp_path):
    s = make_surfels()
    path = write_splat_ply(tmp_path / "sub" / "splats.ply", s)
    raw = path.read_bytes()
    header = raw[: raw.index(b"end_header\n") + len(b"end_header\n")].decode()
    assert "format binary_little_endian 1.0" in header
    n = int(s.valid.sum())
    # the third line: the 3DGS reference viewer (SIBR) reads the count there without parsing the header
    assert header.splitlines()[:3] == ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    assert [l.split()[2] for l in header.splitlines() if l.startswith("property")] == HEADER_ORDER
    assert all(l.split()[1] == "float" for l in header.splitlines() if l.startswith("property"))
    assert len(raw) == len(header) + n * 17 * 4
    back = read_splat_ply(path)
    v = s.only_valid()
    assert len(back) == n and back.valid.all()
    torch.testing.assert_close(back.means, v.means, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(back.scales, v.scales, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(back.colors, v.colors, rtol=0, atol=1e-6)
    torch.testing.assert_close(back.opacities, v.opacities, rtol=0, atol=1e-6)
    torch.testing.assert_close(quat_to_rotmat(back.quats), quat_to_rotmat(v.quats), rtol=0, atol=1e-6)
    assert not list(tmp_path.glob("sub/.*tmp"))  # no leftover temp file


def test_stored_values_follow_3dgs():
    s = make_surfels(8)
    rec = surfels_to_gs_records(s)
    v = s.only_valid()
    assert list(rec.dtype.names) == GS_FIELDS == HEADER_ORDER
    np.testing.assert_allclose(rec["opacity"], torch.logit(v.opacities.double()).numpy(), rtol=1e-5)
    np.testing.assert_allclose(rec["scale_0"], v.scales[:, 0].log().numpy(), rtol=1e-6)
    np.testing.assert_allclose(rec["scale_2"], np.log(1e-6), rtol=1e-6)
    np.testing.assert_allclose(rec["f_dc_1"], (v.colors[:, 1].numpy() - 0.5) / SH_C0, rtol=1e-5, atol=1e-6)
    normals = np.stack([rec["nx"], rec["ny"], rec["nz"]], -1)
    np.testing.assert_allclose(normals, quat_to_rotmat(v.quats)[:, :, 2].numpy(), atol=1e-6)
    np.testing.assert_allclose(np.stack([rec[f"rot_{i}"] for i in range(4)], -1), v.quats.numpy(), atol=1e-7)


def test_extreme_opacities_stay_finite():
    s = make_surfels(4)
    s.opacities = torch.tensor([0.0, 1.0, 0.5, 1e-9])
    s.valid = None
    rec = surfels_to_gs_records(s)
    assert np.isfinite(rec["opacity"]).all()
    back = gs_records_to_surfels(rec)
    torch.testing.assert_close(back.opacities, torch.tensor([0.0, 1.0, 0.5, 0.0]), atol=1e-5, rtol=0)


def test_foreign_ply_with_extra_properties_and_non_finite_row(tmp_path):
    # A 3DGS-trainer style file: extra f_rest/uchar properties interleaved, no normals, one NaN row.
    props = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("f_dc_0", "f4"), ("f_dc_1", "f4"), ("f_dc_2", "f4"),
             ("f_rest_0", "f4"), ("opacity", "f4"), ("scale_0", "f4"), ("scale_1", "f4"), ("scale_2", "f4"),
             ("rot_0", "f4"), ("rot_1", "f4"), ("rot_2", "f4"), ("rot_3", "f4")]
    dt = np.dtype([(n, "<" + t) for n, t in props])
    rec = np.zeros(3, dt)
    rec["x"] = [1, 2, np.nan]
    rec["rot_0"] = [2.0, 1.0, 1.0]  # unnormalised quaternion
    rec["scale_0"] = rec["scale_1"] = np.log(0.01)
    names = {"f4": "float", "u1": "uchar"}
    header = "ply\nformat binary_little_endian 1.0\nelement vertex 3\n" + "".join(f"property {names[t]} {n}\n" for n, t in props)
    path = tmp_path / "foreign.ply"
    path.write_bytes((header + "end_header\n").encode() + rec.tobytes())
    s = read_splat_ply(path)
    assert s.valid.tolist() == [True, True, False]
    torch.testing.assert_close(s.quats[0], torch.tensor([1.0, 0, 0, 0]))
    torch.testing.assert_close(s.colors[0], torch.full((3,), 0.5))
    assert torch.isfinite(s.means).all()  # invalid rows get finite placeholders


def test_a_comment_that_names_end_header_does_not_end_the_header(tmp_path):
    """The first "end_header" substring was taken for the header's end: a comment naming it read the data
    11 bytes off (every row garbage, no error) or, before the element line, found no vertices."""
    s = make_surfels(8)
    records = surfels_to_gs_records(s)
    props = "".join(f"property float {f}\n" for f in GS_FIELDS)
    for comment_at in ("after the properties", "before the element"):
        comment = "comment binary data follows end_header\n"
        header = ("ply\nformat binary_little_endian 1.0\n" + (comment if comment_at != "after the properties" else "")
                  + f"element vertex {len(records)}\n" + props + (comment if comment_at == "after the properties" else "")
                  + "end_header\r\n")
        path = tmp_path / "commented.ply"
        path.write_bytes(header.encode() + records.tobytes())
        back = read_splat_ply(path)
        assert len(back) == int(s.valid.sum()) and back.valid.all(), comment_at  # the writer keeps the valid rows
        torch.testing.assert_close(back.means, s.only_valid().means)


def test_surfels_of_the_wrong_shape_are_refused_and_negative_scales_keep_their_size(tmp_path):
    s = make_surfels(6)
    with pytest.raises(ValueError, match=r"cannot write surfels: scales must be \[N, 2\]"):
        write_splat_ply(tmp_path / "a.ply", Surfels(**{**vars(s), "scales": torch.full((6, 3), 0.1)}))
    with pytest.raises(ValueError, match=r"cannot write surfels: means must be \[N, 3\]"):
        write_splat_ply(tmp_path / "a.ply", Surfels(**{**vars(s), "means": s.means[:, :2]}))
    assert not (tmp_path / "a.ply").exists()
    # the renderer reads |s|; the writer clamped -0.05 to 1e-30, a surfel shrunk to nothing
    flipped = Surfels(**{**vars(s), "scales": -s.scales, "valid": None})
    back = read_splat_ply(write_splat_ply(tmp_path / "b.ply", flipped))
    torch.testing.assert_close(back.scales, s.scales, rtol=1e-5, atol=1e-7)


def test_rows_that_overflow_float32_are_invalid():
    rec = surfels_to_gs_records(make_surfels(4))  # its three valid rows
    rec = rec.astype([(n, "<f8") for n in rec.dtype.names])  # a double-precision file
    rec["x"][0] = 1e39  # finite as a double, inf as a float
    rec["scale_0"][1] = 100.0  # exp(100) overflows float32 only
    s = gs_records_to_surfels(rec)
    assert s.valid.tolist() == [False, False, True]
    assert torch.isfinite(s.means).all() and torch.isfinite(s.scales).all()


@pytest.mark.parametrize(
    "content, match",
    [
        (b"hello", "not a PLY"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n", "binary only"),
        (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nend_header\n\0\0\0\0", "lacks the 3DGS"),
        (b"ply\nformat binary_little_endian 1.0\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n", "list property"),
        (b"ply\nformat binary_little_endian 1.0\nelement vertex -1\nproperty float x\nend_header\n" + bytes(64), "element count"),
        (b"ply\nformat binary_little_endian 1.0\nelement vertex abc\nproperty float x\nend_header\n", "element count"),
    ],
)
def test_bad_files(tmp_path, content, match):
    path = tmp_path / "bad.ply"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=match):
        read_splat_ply(path)


def test_truncated_and_missing(tmp_path):
    path = write_splat_ply(tmp_path / "s.ply", make_surfels(10))
    path.write_bytes(path.read_bytes()[:-5])
    with pytest.raises(ValueError, match="truncated"):
        read_splat_ply(path)
    with pytest.raises(FileNotFoundError):
        read_splat_ply(tmp_path / "nope.ply")
