"""G2SR ROS 2 layer: the rclpy mapping node, bag I/O, replay and the bag tools."""
