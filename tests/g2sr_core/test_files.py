import os

import pytest

from g2sr_core.files import replace_atomically, write_text_atomically


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temp(tmp_path):
    path = write_text_atomically(tmp_path / "sub" / "metrics.json", "{}\n")
    assert path.read_text() == "{}\n"

    def half_then_fail(tmp):
        tmp.write_text("{\"windo")
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError, match="No space"):
        replace_atomically(path, half_then_fail)
    assert path.read_text() == "{}\n" and [p.name for p in path.parent.iterdir()] == ["metrics.json"]


def test_written_files_get_the_usual_permissions(tmp_path):
    mask = os.umask(0o022)
    try:
        path = write_text_atomically(tmp_path / "a.txt", "x")
    finally:
        os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o644  # not mkstemp's 0o600: other users may read a saved map


def test_writing_never_changes_the_process_umask(tmp_path, monkeypatch):
    """Another thread creating a file meanwhile (the node's kernel store) would get the mask written then."""
    seen = []
    real = os.umask
    monkeypatch.setattr(os, "umask", lambda m: seen.append(m) or real(m))
    write_text_atomically(tmp_path / "a.txt", "x")
    assert seen == []  # read from /proc/self/status (Linux)


def test_a_result_file_replaces_only_an_earlier_result(tmp_path):
    from g2sr_core.files import check_result_file

    (tmp_path / "r.json").write_text('{"rps": 1}')
    (tmp_path / "empty.json").write_text("")  # mktemp's
    (tmp_path / "notes.txt").write_text("mine")
    assert check_result_file(tmp_path / "r.json", "--json", json_file=True) == tmp_path / "r.json"
    assert check_result_file(tmp_path / "empty.json", "--json", json_file=True)
    with pytest.raises(ValueError, match="is not a JSON file"):
        check_result_file(tmp_path / "notes.txt", "--json", json_file=True)
    bag = tmp_path / "bag"
    bag.mkdir()
    for inside in (bag, bag / "metadata.yaml", bag / "sub" / "x.json"):
        (bag / "sub").mkdir(exist_ok=True)
        with pytest.raises(ValueError, match="would write over|is a folder"):
            check_result_file(inside, "--json", protect=[bag])


def test_json_text_is_strict_json():
    import json
    import math

    import numpy as np
    import torch

    from g2sr_core.files import json_text

    text = json_text({"a": math.nan, "b": [np.float32(1.5), -math.inf], "c": np.int64(3), "d": torch.tensor(2.0), "e": "x"})
    assert json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard {c}")) == {
        "a": None, "b": [1.5, None], "c": 3, "d": 2.0, "e": "x"}
