"""Launch the g2sr mapping node with config/g2sr.yaml (full ROS 2 install: ros2 launch g2sr_ros g2sr.launch.py).

Arguments: image, camera_info, pose (the topics the node's inputs are remapped to), params_file,
use_sim_time. Other parameters: edit a copy of the YAML and pass it as params_file.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    default_params = os.path.join(get_package_share_directory("g2sr_ros"), "config", "g2sr.yaml")
    args = [
        DeclareLaunchArgument("image", default_value="/camera/color/image_raw", description="colour image topic"),
        DeclareLaunchArgument("camera_info", default_value="/camera/color/camera_info", description="camera_info topic"),
        DeclareLaunchArgument("pose", default_value="/camera/pose", description="PoseStamped or Odometry topic (see pose_type)"),
        DeclareLaunchArgument("params_file", default_value=default_params, description="g2sr parameters (YAML)"),
        DeclareLaunchArgument("use_sim_time", default_value="false", description="use /clock (bag replay)"),
    ]
    node = Node(
        package="g2sr_ros",
        executable="g2sr-node",
        name="g2sr",
        output="screen",
        parameters=[LaunchConfiguration("params_file"), {"use_sim_time": LaunchConfiguration("use_sim_time")}],
        remappings=[
            ("image", LaunchConfiguration("image")),
            ("camera_info", LaunchConfiguration("camera_info")),
            ("pose", LaunchConfiguration("pose")),
        ],
    )
    return LaunchDescription([*args, node])
