"""The ROS domain check: a domain Fast DDS cannot take is refused with a message, before rclpy starts."""
import os
import subprocess
import sys

import pytest

from g2sr_ros import play
from g2sr_ros.node import run_node
from g2sr_ros.ros_domain import MAX_DOMAIN_ID, domain_id_problem


def test_usable_domains_pass():
    assert domain_id_problem(env={}) is None
    assert domain_id_problem(env={"ROS_DOMAIN_ID": ""}) is None  # unset or empty: domain 0, as rcl reads it
    assert domain_id_problem(env={"ROS_DOMAIN_ID": " 42 "}) is None
    assert domain_id_problem(0, env={}) is None
    assert domain_id_problem(MAX_DOMAIN_ID, env={"ROS_DOMAIN_ID": "999"}) is None  # an explicit id wins


@pytest.mark.parametrize("text", ["233", "100000", "-3", "seven", "1.5"])
def test_unusable_environment_domains_are_named(text):
    problem = domain_id_problem(env={"ROS_DOMAIN_ID": text})
    assert problem is not None and problem.startswith("ROS_DOMAIN_ID must be") and f"0..{MAX_DOMAIN_ID}" in problem
    assert text in problem


def test_an_explicit_domain_above_the_ports_is_refused():
    problem = domain_id_problem(MAX_DOMAIN_ID + 1, env={})
    assert problem is not None and "65535" in problem


def test_fast_dds_really_exits_above_the_limit():
    """Why the check exists: the limit is Fast DDS's, which ends the process itself (status 1) in node creation."""
    code = "import rclpy; rclpy.init(); rclpy.create_node('domain_probe'); print('created')"
    runs = {d: subprocess.run([sys.executable, "-c", code], env=dict(os.environ, ROS_DOMAIN_ID=str(d)),
                              capture_output=True, text=True, timeout=60) for d in (MAX_DOMAIN_ID, MAX_DOMAIN_ID + 1)}
    ok, over = runs[MAX_DOMAIN_ID], runs[MAX_DOMAIN_ID + 1]
    assert ok.returncode == 0 and "created" in ok.stdout, ok.stderr
    assert over.returncode == 1 and "created" not in over.stdout and "port number is too high" in over.stdout + over.stderr


def test_node_and_player_refuse_the_domain_before_starting_ros(monkeypatch, capsys, tmp_path):
    monkeypatch.setenv("ROS_DOMAIN_ID", str(MAX_DOMAIN_ID + 1))
    status, executor = run_node([])
    assert (status, executor) == (2, None)
    assert f"0..{MAX_DOMAIN_ID}" in capsys.readouterr().err
    assert play.main([str(tmp_path / "no_bag")]) == 2  # refused before the bag is even looked at
    assert "ROS_DOMAIN_ID must be in" in capsys.readouterr().err
