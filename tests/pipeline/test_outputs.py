"""Output paths are checked before any work, each problem one `error:` line naming the flag."""

from __future__ import annotations

import os

import pytest
from typer.testing import CliRunner

from cli import app
from pipeline.outputs import check_output_dir, check_output_file

runner = CliRunner()


def test_directories_and_files_in_the_way(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    assert check_output_dir(tmp_path / "new" / "deeper", "--out") == tmp_path / "new" / "deeper"
    assert not (tmp_path / "new").exists()  # checking creates nothing
    with pytest.raises(ValueError, match=f"--out {blocker} is a file, not a directory"):
        check_output_dir(blocker, "--out")
    with pytest.raises(ValueError, match=f"--out {blocker / 'sub' / 'deeper'}: {blocker} is a file, not a directory"):
        check_output_dir(blocker / "sub" / "deeper", "--out")
    with pytest.raises(ValueError, match="is a directory; name a file"):
        check_output_file(tmp_path, "--out", (".gif",))
    with pytest.raises(ValueError, match=r"must end in \.gif"):
        check_output_file(tmp_path / "x.png", "--out", (".gif",))
    with pytest.raises(ValueError, match="is a file, not a directory"):
        check_output_file(blocker / "x.gif", "--out", (".gif",))


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write anywhere")
def test_a_read_only_directory_is_refused(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o555)
    with pytest.raises(ValueError, match="is not writable"):
        check_output_dir(locked / "out", "--out")


def _one_error(result) -> str:
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error: "), result.output
    return lines[0]


def test_commands_check_their_outputs_before_working(tmp_path, monkeypatch):
    import dataset.generate
    import dataset.split

    monkeypatch.setattr(dataset.generate, "generate", lambda **k: pytest.fail("simulated before the check"))
    monkeypatch.setattr(dataset.split, "split", lambda **k: pytest.fail("split before the check"))
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    line = _one_error(runner.invoke(app, ["generate", "--episodes", "3", "--out", str(blocker / "sub")]))
    assert f"--out {blocker / 'sub'}: {blocker} is a file" in line
    line = _one_error(runner.invoke(app, ["split", str(tmp_path), "--out", str(blocker)]))
    assert f"--out {blocker} is a file" in line
    line = _one_error(runner.invoke(app, ["sim", "demo", "--out", str(tmp_path)]))
    assert "is a directory; name a file" in line
    line = _one_error(runner.invoke(app, ["run", "--run-dir", str(blocker / "run")]))
    assert f"--run-dir {blocker / 'run'}" in line
    line = _one_error(runner.invoke(app, ["train", "prior", "--run-dir", str(blocker)]))
    assert f"--run-dir {blocker} is a file" in line


def test_rollout_checks_gif_and_export_before_rolling_out(tmp_path, monkeypatch):
    import pipeline.evaluation_stages

    monkeypatch.setattr(pipeline.evaluation_stages, "open_run",
                        lambda *a, **k: pytest.fail("rolled out before the check"))
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    gif = tmp_path / "r.gif"
    line = _one_error(runner.invoke(app, ["rollout", "--model", "gnn", "--out", str(gif), "--export", str(blocker)]))
    assert f"--export {blocker} is a file" in line and not gif.exists()
    line = _one_error(runner.invoke(app, ["rollout", "--model", "gnn", "--out", str(blocker / "r.gif")]))
    assert f"--out {blocker / 'r.gif'}: {blocker} is a file" in line
