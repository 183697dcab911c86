"""write_atomically: the one atomic file writer every layer uses; text and JSON through it, JSON read back."""

import pytest

from clothsim.fileio import read_json, write_atomically, write_json_atomic, write_text_atomic


def test_replaces_the_file_and_keeps_its_suffix_for_the_writer(tmp_path):
    target = tmp_path / "sub" / "out.png"
    seen = []
    write_atomically(target, lambda tmp: (seen.append(tmp.suffix), tmp.write_text("new")))
    assert target.read_text() == "new" and seen == [".png"]
    assert sorted(p.name for p in target.parent.iterdir()) == ["out.png"]


def test_a_failing_writer_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "out.json"
    target.write_text("old")

    def broken(tmp):
        tmp.write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        write_atomically(target, broken)
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


@pytest.mark.parametrize("umask", [0o022, 0o002, 0o077])
def test_the_written_file_has_the_mode_an_ordinary_write_gives(tmp_path, umask):
    # A temp file renamed into place must not stay private (mkstemp's 0600): others read outputs as they would
    # read a file written with open().
    import os

    old = os.umask(umask)
    try:
        plain = tmp_path / "plain.txt"
        plain.write_text("x")
        atomic = write_atomically(tmp_path / "atomic.txt", lambda tmp: tmp.write_text("x"))
        replaced = write_atomically(atomic, lambda tmp: tmp.write_text("y"))
    finally:
        os.umask(old)
    expected = 0o666 & ~umask
    assert plain.stat().st_mode & 0o777 == expected
    assert atomic.stat().st_mode & 0o777 == expected and replaced.stat().st_mode & 0o777 == expected


def test_json_round_trip_and_one_line_errors_for_a_missing_or_damaged_file(tmp_path):
    path = write_json_atomic(tmp_path / "a" / "stats.json", {"b": [1, 2.5], "a": "x"})
    assert path.read_text() == '{\n  "a": "x",\n  "b": [\n    1,\n    2.5\n  ]\n}\n'  # sorted, indented
    assert read_json(path, "statistics") == {"a": "x", "b": [1, 2.5]}
    with pytest.raises(FileNotFoundError, match=r"missing.json does not exist \(statistics\)"):
        read_json(tmp_path / "missing.json", "statistics")
    write_text_atomic(path, '{"a": ')
    with pytest.raises(ValueError, match=r"stats.json is corrupted \(statistics\): Expecting value at line 1"):
        read_json(path, "statistics")
    write_text_atomic(path, "[1, 2]")
    with pytest.raises(ValueError, match=r"stats.json is not a JSON object \(statistics\)"):
        read_json(path, "statistics")
