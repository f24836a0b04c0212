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
