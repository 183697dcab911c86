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
