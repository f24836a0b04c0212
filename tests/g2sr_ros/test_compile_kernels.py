"""g2sr-compile-kernels: the node's kernels compiled from its parameters file."""
from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch

import g2sr_core.compiled as CK
from g2sr_ros.compile_kernels import load_node_parameters, main

REPO = Path(__file__).resolve().parents[2]
KERNELS = {
    "g2sr_core.detect._encode_images", "g2sr_core.detect._decode_tokens", "g2sr_core.detect.decode_block_splats",
    "g2sr_core.triangulate.setup_problem", "g2sr_core.lm_kernels.normal_equations",
    "g2sr_core.lm_kernels.lm_iteration", "g2sr_core.triangulate.finish_problem", "g2sr_core.render._footprints",
    "g2sr_core.render._blend", "g2sr_core.render._finish",
}


def test_compiles_every_kernel_of_the_nodes_reconstructor(recording_compile, capsys):
    assert main(["--params-file", str(REPO / "config" / "g2sr.yaml"), "--views", "2", "3"]) == 0
    out = capsys.readouterr().out
    assert "2-view windows: kernels ready" in out and "3-view windows: kernels ready" in out
    assert set(CK.Kernels._compiled) == KERNELS and recording_compile
    assert "kernel store: " in out


def test_reads_the_nodes_section_or_the_wildcard(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text("/**:\n  ros__parameters:\n    window_size: 3\n")
    assert load_node_parameters(f) == {"window_size": 3}
    # both: merged as the node loads them, its own section over the wildcard's
    f.write_text("/**:\n  ros__parameters:\n    device: cuda\n    window_size: 2\n"
                 "g2sr:\n  ros__parameters:\n    window_size: 3\n")
    assert load_node_parameters(f) == {"device": "cuda", "window_size": 3}
    f.write_text("g2sr:\n  ros__parameters:\n    qos_overrides:\n      /tf:\n        depth: 5\n")
    assert load_node_parameters(f) == {"qos_overrides./tf.depth": 5}  # nested names flattened, as rcl does
    f.write_text("other:\n  ros__parameters: {}\n")
    with pytest.raises(ValueError, match="no 'g2sr: ros__parameters:' section"):
        load_node_parameters(f)


@pytest.mark.parametrize("text, message", [
    ("g2sr:\n  ros__parameters:\n    window_size: 4\n", "window_size"),
    pytest.param("g2sr:\n  ros__parameters:\n    device: cuda\n", "CUDA",
                 marks=pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")),
    ("g2sr: [unclosed\n", "p.yaml: not valid YAML"),
])
def test_bad_parameters_exit_2_naming_the_problem(recording_compile, tmp_path, capsys, text, message):
    f = tmp_path / "p.yaml"
    f.write_text(text)
    assert main(["--params-file", str(f)]) == 2
    err = capsys.readouterr().err
    assert re.search(message, err), err
    assert CK.Kernels._compiled == {}


def test_names_the_node_does_not_have_are_ignored_with_a_warning_as_the_node_does(recording_compile, tmp_path, capsys):
    """The node declares only its own parameters, so a file it starts with (rclpy's use_sim_time, a
    misspelt name) must not stop the compile; the misspelt name is named, rclpy's own are not."""
    f = tmp_path / "p.yaml"
    f.write_text("/**:\n  ros__parameters:\n    use_sim_time: true\n"
                 "g2sr:\n  ros__parameters:\n    window_sise: 3\n    window_size: 3\n"
                 "    qos_overrides:\n      /tf:\n        subscription:\n          depth: 5\n")
    assert main(["--params-file", str(f)]) == 0
    out, err = capsys.readouterr()
    assert "3-view windows: kernels ready" in out  # window_size was read
    assert "ignoring parameters that g2sr-node does not have (misspelt?): window_sise\n" in err, err
    assert "use_sim_time" not in err and "qos_overrides" not in err


def test_a_missing_file_exits_2(tmp_path, capsys):
    assert main(["--params-file", str(tmp_path / "none.yaml")]) == 2
    assert "none.yaml" in capsys.readouterr().err


def test_a_kernel_that_fails_to_compile_exits_1_naming_it(failing_compile, capsys):
    failing_compile("g2sr_core.render._blend", "no triton for this operator")
    with pytest.warns(RuntimeWarning, match="_blend failed"):
        assert main(["--views", "2"]) == 1
    err = capsys.readouterr().err
    assert "compiling g2sr_core.render._blend failed (RuntimeError: no triton for this operator)" in err
    assert set(CK.Kernels._compiled) == KERNELS - {"g2sr_core.render._blend"}  # the others still compiled
