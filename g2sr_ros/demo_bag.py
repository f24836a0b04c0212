"""The demo bag: a synthetic posed RGB-D sequence written as the four topics every G2SR tool reads.

``python -m g2sr_ros.demo_bag OUT [--frames 40] [--width 512] [--height 384] [--seed 0] [--raw] [--overwrite]``

Deterministic (the generator is seeded; stamps come from the frames). Size: the procedural textures
do not compress, so raw rgb8 costs 0.56 MB a frame (22 MB for 40 frames at 512x384); the demo
therefore stores colour as JPEG (quality 90) sensor_msgs/CompressedImage on /camera/color/image_raw,
0.09 MB a frame with depth (3.6 MB for 40 frames). Depth stays raw 16UC1 millimetres (34 KB a frame
thanks to zstd MCAP chunks). Feed it to the node with ``image_transport:=compressed``, or write
raw rgb8 with ``--raw``. ``write_frames_to_bag`` is the one writer shared with ``g2sr-make-bag``.
"""
from __future__ import annotations

import argparse
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional, Sequence

import numpy as np

from g2sr_ros.bagio import BagWriter
from g2sr_ros.cli_args import at_least, image_side
from msg_adapters.camera_info import camera_info_msg
from msg_adapters.image import color_to_compressed_msg, color_to_image_msg, depth_to_image_msg
from msg_adapters.pose import matrix_to_pose_stamped

COLOR_TOPIC = "/camera/color/image_raw"
CAMERA_INFO_TOPIC = "/camera/color/camera_info"
POSE_TOPIC = "/camera/pose"
DEPTH_TOPIC = "/camera/depth/image_raw"
CAMERA_FRAME = "camera_color_optical_frame"
WORLD_FRAME = "map"
DEMO_FPS = 10.0
DEMO_JPEG_QUALITY = 90


@dataclass
class BagFrame:
    """One posed RGB-D frame; the writer duck-types (g2sr_core.synthetic.SyntheticFrame fits too)."""

    rgb: np.ndarray  # [H, W, 3] uint8
    depth: Optional[np.ndarray]  # [H, W] float32 metres, NaN = none; None = no depth image
    K: np.ndarray  # [3, 3]
    T_world_cam: np.ndarray  # [4, 4] camera-to-world of the optical frame
    stamp_ns: int


def write_frames_to_bag(
    frames: Iterable[BagFrame],
    out: str | Path,
    compressed: bool = False,
    overwrite: bool = False,
    image_topic: str = COLOR_TOPIC,
    jpeg_quality: int = 90,
) -> Counter:
    """Write colour (rgb8, or JPEG CompressedImage), camera_info, PoseStamped in ``map`` and 16UC1 depth per frame.

    Log time = header stamp = ``frame.stamp_ns``. Returns messages written per topic. The bag reaches
    ``out`` only once it holds a frame (BagWriter): a run that fails or writes none leaves ``out`` as it was.
    """
    with BagWriter(out, overwrite=overwrite) as bag:
        for f in frames:
            t = int(f.stamp_ns)
            rgb = np.asarray(f.rgb)
            h, w = rgb.shape[:2]
            color = (color_to_compressed_msg(rgb, t, CAMERA_FRAME, "jpeg", jpeg_quality) if compressed
                     else color_to_image_msg(rgb, t, CAMERA_FRAME))
            bag.write(image_topic, color, t)
            bag.write(CAMERA_INFO_TOPIC, camera_info_msg(np.asarray(f.K, dtype=np.float64), w, h, t, CAMERA_FRAME), t)
            bag.write(POSE_TOPIC, matrix_to_pose_stamped(np.asarray(f.T_world_cam, dtype=np.float64), t, WORLD_FRAME), t)
            if f.depth is not None:
                bag.write(DEPTH_TOPIC, depth_to_image_msg(np.asarray(f.depth, dtype=np.float32), t, CAMERA_FRAME, "16UC1"), t)
        if not bag.counts.get(image_topic):
            bag.discard()
        return Counter(bag.counts)


def _tensor_free(frame) -> BagFrame:
    # The synthetic generator may hand out torch tensors; the writer wants numpy.
    conv = lambda x: None if x is None else (x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x))  # noqa: E731
    return BagFrame(conv(frame.rgb), conv(frame.depth), conv(frame.K), conv(frame.T_world_cam), int(frame.stamp_ns))


def write_demo_bag(
    out: str | Path, frames: int = 40, width: int = 512, height: int = 384, seed: int = 0, overwrite: bool = False,
    compressed: bool = True,
) -> Path:
    """Generate the synthetic sequence and write it to ``out`` (JPEG colour unless ``compressed=False``). Returns the bag path."""
    if frames < 1 or width < 8 or height < 8:
        raise ValueError(f"demo bag needs frames >= 1 and an image of at least 8x8, got {frames} frames {width}x{height}")
    from g2sr_core.synthetic import make_sequence  # heavy (scene rendering): only when a demo bag is made

    seq = make_sequence(num_frames=frames, width=width, height=height, fps=DEMO_FPS, seed=seed)
    write_frames_to_bag((_tensor_free(f) for f in seq), out, compressed=compressed, overwrite=overwrite,
                        jpeg_quality=DEMO_JPEG_QUALITY)
    return Path(out)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m g2sr_ros.demo_bag", description=__doc__.splitlines()[0])
    p.add_argument("out", type=Path, help="output rosbag2 directory")
    p.add_argument("--frames", type=at_least(1), default=40)
    p.add_argument("--width", type=image_side(8), default=512)
    p.add_argument("--height", type=image_side(8), default=384)
    p.add_argument("--seed", type=at_least(0), default=0)
    p.add_argument("--raw", action="store_true", help="colour as raw rgb8 sensor_msgs/Image (about 6x larger)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing bag at OUT")
    a = p.parse_args(argv)
    try:
        BagWriter.check_target(a.out, a.overwrite, "--overwrite")  # before the rendering, naming this command's flag
        path = write_demo_bag(a.out, a.frames, a.width, a.height, a.seed, a.overwrite, compressed=not a.raw)
    except (FileExistsError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    size = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
    print(f"wrote {path} ({a.frames} frames, {size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
