"""ament_python package that also installs with plain pip (``pip install -e .``)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "g2sr_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    description="G2SR: metric 3D Gaussian-splat surfaces from 2-3 posed RGB keyframes, as a ROS 2 node",
    license="Apache-2.0",
    python_requires=">=3.10",
    packages=find_packages(include=["g2sr_core", "g2sr_core.*", "msg_adapters", "msg_adapters.*", "g2sr_ros", "g2sr_ros.*"]),
    package_data={"g2sr_core": ["weights/*.pt", "weights/*.json"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
    ],
    install_requires=[
        # torch: the CPU build on disk here is 2.13.0; GPU users install a CUDA build first (README).
        "torch>=2.2,<2.15",
        "numpy>=1.26,<3",
        "opencv-python-headless>=4.8,<6",
        "open3d>=0.18,<0.21",
        "rosbags>=0.10,<0.12",
        "mcap>=1.3,<2",  # g2sr-recover-bag streams damaged recordings (rosbags needs the index); 1.3: record_size_limit
        "tqdm>=4.60,<5",
        "filelock>=3.12,<5",  # the kernel store's lock across processes (g2sr_core.compiled)
        "PyYAML>=6,<7",  # g2sr-compile-kernels reads the node's parameters file
    ],
    extras_require={
        # rclpy and messages from pip; a full ROS install provides them instead.
        "ros": ["ros-jazzy-rclpy[fastrtps]>=7,<8", "ros-jazzy-common-interfaces>=5,<6"],
        # g2sr-refine-poses: COLMAP structure-from-motion (CPU wheels on PyPI)
        "refine": ["pycolmap>=3.12,<5"],
        # mcap-ros2-support: an independent MCAP writer the bag tests read back through rosbags
        "test": ["pytest>=8,<10", "pycolmap>=3.12,<5", "mcap-ros2-support>=0.5,<1"],
    },
    entry_points={
        "console_scripts": [
            "g2sr-node = g2sr_ros.node:cli",
            "g2sr-replay = g2sr_ros.replay:main",
            "g2sr-make-bag = g2sr_ros.make_bag:main",
            "g2sr-play = g2sr_ros.play:main",
            "g2sr-recover-bag = g2sr_ros.recover_bag:main",
            "g2sr-bench = g2sr_ros.bench:main",
            "g2sr-bench-rounds = g2sr_ros.bench_rounds:main",
            "g2sr-compile-kernels = g2sr_ros.compile_kernels:main",
            "g2sr-check-poses = g2sr_ros.check_poses:main",
            "g2sr-refine-poses = g2sr_ros.refine_poses:main",
            "g2sr-train-detector = g2sr_core.train_detector:main",
        ],
    },
)
