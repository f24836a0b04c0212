"""ROS message <-> numpy / g2sr_core conversions.

Duck-typed: every decoder accepts rclpy message objects and rosbags-deserialized messages alike.
Decoders raise ``MessageDecodeError`` (a ValueError) naming the bad field; builders return rclpy messages.
"""
from msg_adapters.camera_info import camera_info_msg, intrinsics_from_camera_info
from msg_adapters.errors import MessageDecodeError
from msg_adapters.image import color_to_compressed_msg, color_to_image_msg, decode_color, decode_depth, depth_to_image_msg
from msg_adapters.markers import MeshBlockDiff, block_marker_id, block_marker_key, mesh_blocks_to_marker_array, serialize_mesh_blocks
from msg_adapters.pointcloud import SPLAT_FIELDS, pointcloud2_to_array, pointcloud2_to_surfels, surfels_to_pointcloud2
from msg_adapters.pose import matrix_to_odometry, matrix_to_pose_stamped, pose_to_matrix
from msg_adapters.time import make_header, ns_to_stamp, stamp_to_ns

__all__ = [
    "MessageDecodeError", "stamp_to_ns", "ns_to_stamp", "make_header",
    "decode_color", "decode_depth", "color_to_image_msg", "color_to_compressed_msg", "depth_to_image_msg",
    "intrinsics_from_camera_info", "camera_info_msg",
    "pose_to_matrix", "matrix_to_pose_stamped", "matrix_to_odometry",
    "SPLAT_FIELDS", "surfels_to_pointcloud2", "pointcloud2_to_array", "pointcloud2_to_surfels",
    "mesh_blocks_to_marker_array", "serialize_mesh_blocks", "MeshBlockDiff", "block_marker_id", "block_marker_key",
]
