"""write_atomically: the one atomic file writer every layer uses."""

import pytest

from clothsim.fileio import write_atomically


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
