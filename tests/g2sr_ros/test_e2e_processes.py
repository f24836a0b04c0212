"""Across processes: g2sr-node, g2sr-play of a bag, and this test receiving splats and depth."""
import os

import pytest

from g2sr_core.synthetic import make_sequence
from g2sr_ros.demo_bag import write_frames_to_bag
from g2sr_ros.e2e import run_e2e


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("e2e") / "bag"
    write_frames_to_bag(make_sequence(num_frames=16, width=192, height=144, fps=10.0, seed=5), path, compressed=True)
    return path


def test_node_and_player_in_other_processes_deliver_every_window(small_bag):
    # input_qos_depth 50: a reliable reader's KEEP_LAST queue overwrites what the node's executor has not taken yet
    # (counted as image_lost since session 21); at depth 10 a full clean-clone run lost 3 of the 16 images once
    # (session 13; not reproduced alone). In session 21 a full run got 15 of 16 at depth 50: g2sr-play then left
    # straight after its last message, dropping what was still in flight; it now waits for the acknowledgements
    domain_before = os.environ.get("ROS_DOMAIN_ID")
    r = run_e2e(small_bag, rate=1.0, domain_id=140 + os.getpid() % 90, at_start=True,
                params=["image_transport:=compressed", "input_qos:=reliable", "input_qos_depth:=50", "detector:=grid",
                        "keyframe_min_translation_m:=0.08",
                        "mesh_period_s:=0.5", "diagnostics_period_s:=0.5"])
    assert r.play_returncode == 0, r.play_output
    # the node's and player's domain is theirs: this process's later nodes (tests/g2sr_ros/test_node.py) stay
    # on their own, away from the DDS state the stopped processes leave behind
    assert os.environ.get("ROS_DOMAIN_ID") == domain_before
    # the drops say whether a missing image was lost on the way (image_lost) or never sent (play's output)
    assert int(r.diagnostics["images_received"]) == 16, (r.diagnostics, r.play_output)
    assert r.windows >= 3
    assert r.splats_msgs == r.windows and r.depth_msgs == r.windows
    assert sorted(set(r.splats_stamps)) == sorted(set(r.depth_stamps))  # one depth per window, same stamp
    assert float(r.diagnostics["latency_ms_p95"]) > 0
    assert r.node_returncode == 0
    # timed from the node's launch (here nothing compiles: tests/conftest.py)
    assert r.compiled_s is not None and 0 < r.compiled_s and r.splats_while_compiling == 0
    assert r.first_splats_s is not None and r.first_splats_s > r.compiled_s
