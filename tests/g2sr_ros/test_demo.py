"""g2sr_ros/demo.py and demo_bag.py: the demo's bag is made where nothing else is, and their command lines."""
import pytest

from g2sr_ros import demo, demo_bag


def test_something_else_at_the_demo_bag_path_is_kept_and_named(tmp_path):
    path = tmp_path / "demo"
    path.mkdir()
    (path / "notes.md").write_text("mine")
    with pytest.raises(FileExistsError, match="is not the demo bag .*move it away"):
        demo.ensure_demo_bag(path)
    assert (path / "notes.md").read_text() == "mine"


def test_the_demo_takes_no_arguments(capsys):
    with pytest.raises(SystemExit) as exit_info:  # it ran the whole replay for --help before
        demo.main(["--help"])
    assert exit_info.value.code == 0 and "make demo" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exit_info:
        demo.main(["--frames", "3"])
    assert exit_info.value.code == 2


def test_demo_bag_names_its_own_flag_and_bounds(tmp_path, capsys):
    out = tmp_path / "bag"
    assert demo_bag.main([str(out), "--frames", "2", "--width", "64", "--height", "48"]) == 0
    assert demo_bag.main([str(out), "--frames", "2", "--width", "64", "--height", "48"]) == 2
    assert "pass --overwrite to replace it" in capsys.readouterr().err
    for args, match in ((["--seed", "-1"], "--seed: expected an integer >= 0"),
                        (["--width", "100000"], "--width: expected an integer in 8..16384")):
        with pytest.raises(SystemExit) as exit_info:
            demo_bag.main([str(tmp_path / "other"), *args])
        assert exit_info.value.code == 2 and match in capsys.readouterr().err
