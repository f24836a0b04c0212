import numpy as np
import pytest
import torch
from sensor_msgs.msg import PointField

from g2sr_core.geometry import quat_to_rotmat, so3_exp, rotmat_to_quat
from g2sr_core.types import Surfels
from msg_adapters.errors import MessageDecodeError
from msg_adapters.pointcloud import (
    SPLAT_FIELDS, pack_rgb, pointcloud2_to_array, pointcloud2_to_surfels, surfels_to_pointcloud2, unpack_rgb,
)


def make_surfels(n=50, seed=0):
    g = torch.Generator().manual_seed(seed)
    quats = rotmat_to_quat(so3_exp(torch.randn(n, 3, generator=g)))
    return Surfels(
        means=torch.randn(n, 3, generator=g) * 3,
        quats=quats,
        scales=torch.rand(n, 2, generator=g) * 0.05 + 1e-3,
        colors=torch.rand(n, 3, generator=g),
        opacities=torch.rand(n, generator=g) * 0.98 + 0.01,
        valid=torch.rand(n, generator=g) > 0.2,
    )


def test_pack_unpack_and_layout():
    s = make_surfels()
    msg = surfels_to_pointcloud2(s, 42, "map")
    n = int(s.valid.sum())
    assert [f.name for f in msg.fields] == SPLAT_FIELDS
    assert [f.offset for f in msg.fields] == [4 * i for i in range(len(SPLAT_FIELDS))]
    assert all(f.datatype == PointField.FLOAT32 and f.count == 1 for f in msg.fields)
    assert (msg.height, msg.width, msg.point_step, msg.row_step, msg.is_dense) == (1, n, 72, 72 * n, True)
    back = pointcloud2_to_surfels(msg)
    v = s.only_valid()
    assert back.valid.all() and len(back) == n
    torch.testing.assert_close(back.means, v.means, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(back.scales, v.scales, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(back.colors, v.colors, atol=1e-6, rtol=0)
    torch.testing.assert_close(back.opacities, v.opacities, atol=1e-6, rtol=0)
    torch.testing.assert_close(quat_to_rotmat(back.quats), quat_to_rotmat(v.quats), atol=1e-6, rtol=0)
    arr = pointcloud2_to_array(msg)
    np.testing.assert_allclose(np.stack([arr["nx"], arr["ny"], arr["nz"]], -1), quat_to_rotmat(v.quats)[:, :, 2].numpy(), atol=1e-6)
    np.testing.assert_array_equal(unpack_rgb(arr["rgb"]), np.round(v.colors.numpy() * 255).astype(np.uint8))


def test_packed_rgb_bits():
    bits = pack_rgb(np.array([[1.0, 0.0, 0.5]])).view(np.uint32)[0]
    assert bits == (255 << 16) | (0 << 8) | 128


class FakeField:
    def __init__(self, name, offset, datatype, count=1):
        self.name, self.offset, self.datatype, self.count = name, offset, datatype, count


class FakeCloud:
    """A foreign cloud: padded points, big-endian, mixed types, padded rows."""

    def __init__(self):
        self.height, self.width = 2, 3
        self.point_step, self.row_step = 16, 16 * 3 + 8
        self.is_bigendian = True
        self.fields = [FakeField("x", 0, PointField.FLOAT32), FakeField("i", 4, PointField.UINT16),
                       FakeField("d", 8, PointField.FLOAT64)]
        dtype = np.dtype({"names": ["x", "i", "d"], "formats": [">f4", ">u2", ">f8"], "offsets": [0, 4, 8], "itemsize": 16})
        pts = np.zeros(6, dtype)
        pts["x"], pts["i"], pts["d"] = np.arange(6) * 1.5, np.arange(6) + 1000, np.arange(6) * -2.25
        rows = np.zeros((2, self.row_step), np.uint8)
        rows[:, :48] = pts.view(np.uint8).reshape(2, 48)
        self.data = rows.tobytes()


def test_generic_reader_honours_offsets_order_and_row_padding():
    arr = pointcloud2_to_array(FakeCloud())
    np.testing.assert_array_equal(arr["x"], np.arange(6) * 1.5)
    np.testing.assert_array_equal(arr["i"], np.arange(6) + 1000)
    np.testing.assert_array_equal(arr["d"], np.arange(6) * -2.25)
    assert arr.dtype["d"].isnative


def test_bad_clouds():
    c = FakeCloud()
    c.data = c.data[:-1]
    with pytest.raises(MessageDecodeError, match="row_step\\*height"):
        pointcloud2_to_array(c)
    c = FakeCloud()
    c.fields[2].offset = 12
    with pytest.raises(MessageDecodeError, match="overflows point_step"):
        pointcloud2_to_array(c)
    c = FakeCloud()
    c.fields[0].datatype = 99
    with pytest.raises(MessageDecodeError, match="unknown datatype"):
        pointcloud2_to_array(c)
    with pytest.raises(MessageDecodeError, match="not a splat cloud"):
        pointcloud2_to_surfels(FakeCloud())
    c = FakeCloud()
    c.point_step, c.row_step, c.fields, c.data = 0, 0, [], b""
    with pytest.raises(MessageDecodeError, match="point_step 0"):
        pointcloud2_to_array(c)
    c = FakeCloud()
    c.height, c.width = -1, -3
    with pytest.raises(MessageDecodeError, match="negative sizes"):
        pointcloud2_to_array(c)


def test_a_cloud_with_a_non_finite_surfel_does_not_claim_to_be_dense():
    s = make_surfels(5)
    s.valid[:] = True
    assert surfels_to_pointcloud2(s, 0, "map").is_dense
    s.means[2, 1] = float("nan")
    s.scales[3, 0] = float("inf")
    msg = surfels_to_pointcloud2(s, 0, "map")
    assert not msg.is_dense and np.isnan(pointcloud2_to_array(msg)["y"][2])


def test_empty_cloud():
    msg = surfels_to_pointcloud2(Surfels.empty(), 0, "map")
    assert msg.width == 0 and len(pointcloud2_to_surfels(msg)) == 0


def test_a_cloud_too_large_for_its_32_bit_row_step_is_refused(monkeypatch):
    import msg_adapters.pointcloud as pointcloud

    assert pointcloud.MAX_SPLAT_POINTS * 72 <= 2**32 - 1 < (pointcloud.MAX_SPLAT_POINTS + 1) * 72
    monkeypatch.setattr(pointcloud, "MAX_SPLAT_POINTS", 10)  # 60 M splats would need 4 GB here
    assert pointcloud.surfels_to_pointcloud2(make_surfels(10).only_valid(), 0, "map").width == 8
    with pytest.raises(ValueError, match="row_step is 32-bit"):
        pointcloud.surfels_to_pointcloud2(make_surfels(20).only_valid(), 0, "map")
