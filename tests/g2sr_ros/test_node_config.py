from pathlib import Path

import numpy as np
import pytest
import yaml

from g2sr_ros.node_config import NodeConfig


def test_defaults_are_valid_and_round_trip_through_parameters():
    c = NodeConfig()
    assert c.errors() == []
    params = c.as_parameters()
    assert params["T_pose_camera"] == [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    assert NodeConfig.from_mapping(params) == c


def test_from_mapping_coerces_ints_for_doubles_but_not_strings():
    c = NodeConfig.from_mapping({"keyframe_min_translation_m": 1, "window_size": 3, "T_pose_camera": [1, 2, 3, 0, 0, 0, 1]})
    assert c.keyframe_min_translation_m == 1.0 and isinstance(c.keyframe_min_translation_m, float)
    assert c.window_size == 3 and c.T_pose_camera == (1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0)
    import array

    from rclpy.parameter import Parameter

    # a double array set at run time (ros2 param set) reaches the node as array.array
    runtime = Parameter.from_parameter_msg(Parameter("T_pose_camera", value=[0.1, 0.0, 0.2, 0.0, 0.0, 0.0, 1.0]).to_parameter_msg())
    assert isinstance(runtime.value, array.array)
    assert NodeConfig.from_mapping({"T_pose_camera": runtime.value}).T_pose_camera == (0.1, 0.0, 0.2, 0.0, 0.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="window_size.*integer"):
        NodeConfig.from_mapping({"window_size": 2.5})
    with pytest.raises(ValueError, match="sync_slop_s.*double"):
        NodeConfig.from_mapping({"sync_slop_s": "fast"})
    with pytest.raises(ValueError, match="publish_depth.*bool"):
        NodeConfig.from_mapping({"publish_depth": 1})
    with pytest.raises(ValueError, match="unknown parameter 'nope'"):
        NodeConfig.from_mapping({"nope": 1})


@pytest.mark.parametrize(
    "changes,match",
    [
        ({"window_size": 4}, "window_size must be 2 or 3"),
        ({"image_transport": "theora"}, "image_transport must be one of"),
        ({"pose_type": "tf"}, "pose_type must be one of"),
        ({"sync_slop_s": -0.1}, "sync_slop_s must be >= 0"),
        ({"keyframe_min_translation_m": 0.0, "keyframe_min_rotation_deg": 0.0}, "cannot both be 0"),
        ({"keyframe_min_translation_m": 0.0, "keyframe_min_rotation_deg": 720.0}, r"keyframe_min_rotation_deg must be <= 180"),
        ({"max_map_splats": 0}, "max_map_splats must be >= 1"),
        ({"camera_frame": "/cam"}, "camera_frame must not start with '/'"),
        ({"tsdf_sdf_trunc_m": 0.01}, "tsdf_sdf_trunc_m"),
        ({"T_pose_camera": [0, 0, 0, 0, 0, 0, 2]}, "unit norm"),
        ({"T_pose_camera": [0, 0, 0, 1]}, "7 finite numbers"),
        ({"device": "tpu"}, "device must be"),
        ({"sync_timeout_s": float("nan")}, "sync_timeout_s must be > 0"),
        ({"border_margin_px": -1.0}, "border_margin_px must be >= 0"),
        ({"flow_finest_scale": -2}, "flow_finest_scale must be -1"),
        ({"block_size": 100000}, "block_size must be <= 64"),
        ({"splats_per_block": 10000}, "splats_per_block must be <= block_size² = 64"),
        ({"input_qos_depth": 2**31}, "input_qos_depth must be <= 10000"),
        ({"mesh_block_size_m": 1e-9}, "mesh_block_size_m must be >= 0.0191 m"),
        ({"mesh_block_size_m": 0.03, "tsdf_voxel_size_m": 0.05}, "mesh_block_size_m .* must be >= tsdf_voxel_size_m"),
        ({"pose_history_s": 1e300}, "pose_history_s must be <= "),
        ({"output_dir": "~no_such_user_g2sr/maps"}, "output_dir"),
        ({"world_frame": "/map"}, "world_frame must not start with '/'"),
        ({"max_map_splats": 60_000_000}, "max_map_splats must be <= 59652323"),  # tf2 could place no output
    ],
)
def test_bad_values_are_refused_with_a_reason(changes, match):
    with pytest.raises(ValueError, match=match):
        NodeConfig.from_mapping(changes)


def test_T_pose_camera_matrix():
    s = np.sqrt(0.5)
    c = NodeConfig.from_mapping({"T_pose_camera": [0.1, 0.2, 0.3, 0.0, 0.0, s, s]})  # 90 deg about z
    T = c.T_pose_camera_matrix()
    np.testing.assert_allclose(T[:3, 3], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(T[:3, :3] @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)


def test_maps_onto_core_configs():
    c = NodeConfig.from_mapping({"detector": "grid", "block_size": 16, "weights_path": "", "tsdf_clear_radius_m": 0.0,
                                 "border_margin_px": 4.0, "detector_bf16": False})
    rc = c.reconstructor_config()
    assert (rc.detector, rc.block_size, rc.weights_path, rc.fb_threshold_px, rc.border_margin_px) == ("grid", 16, None, 3.0, 4.0)
    assert rc.detector_bf16 is False and NodeConfig().reconstructor_config().detector_bf16 is True
    assert rc.flow_finest_scale is None  # -1: the preset's
    assert NodeConfig.from_mapping({"flow_finest_scale": 0}).reconstructor_config().flow_finest_scale == 0
    rc.validate()
    tc = c.tsdf_config()
    assert tc.clear_radius_m is None and tc.voxel_size == c.tsdf_voxel_size_m


REPO = Path(__file__).resolve().parents[2]


def test_yaml_documents_every_parameter_with_its_default():
    text = (REPO / "config" / "g2sr.yaml").read_text()
    params = yaml.safe_load(text)["g2sr"]["ros__parameters"]
    assert set(params) == set(NodeConfig().as_parameters())
    assert NodeConfig.from_mapping(params) == NodeConfig()
    for name in params:  # every parameter line carries a comment
        line = next(ln for ln in text.splitlines() if ln.strip().startswith(f"{name}:"))
        assert "#" in line or "#" in text.splitlines()[text.splitlines().index(line) - 1], name


def test_launch_file_is_valid_python_naming_the_executable():
    src = (REPO / "launch" / "g2sr.launch.py").read_text()
    compile(src, "g2sr.launch.py", "exec")
    assert 'executable="g2sr-node"' in src and "generate_launch_description" in src
