"""How `mpd` fails, as a user's process sees it: one `error:` line naming the file and the cause, the exit code, no
traceback (MPD_DEBUG=1 shows it), and nothing half-written or lost. Disk full on a small filesystem made for the
test, permissions as an unprivileged user, Ctrl-C as SIGINT."""

from __future__ import annotations

import errno
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cli import app
from pipeline.failures import EXIT_FAILED, EXIT_INPUT, EXIT_INTERRUPTED, failure_line

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()
MPD = [sys.executable, "-c", "from cli import app; app()"]


def _env(**extra) -> dict:
    return {**os.environ, "CUDA_VISIBLE_DEVICES": "", "PYTHONDONTWRITEBYTECODE": "1", **extra}


def _error_lines(stderr: str) -> list[str]:
    """stderr without Warp's start-up notes and progress bars: what the user reads as the command's message."""
    noise = ("Warp ", "   ", "Module ", "generate ", "simulate ")
    return [line for line in stderr.splitlines() if line.strip() and not line.startswith(noise)]


def _can_mount_tmpfs() -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt"],
                           capture_output=True)
    return probe.returncode == 0


def _on_a_full_disk(tmp_path: Path, args: list[str], size_kb: int, fill_kb: int) -> subprocess.CompletedProcess:
    """Run `mpd args` in a private mount namespace where `disk` (the first {disk} in args) is a tmpfs of `size_kb`
    KiB with `fill_kb` KiB already used."""
    disk = tmp_path / "disk"
    disk.mkdir()
    argv = " ".join(f"'{a}'" for a in [*MPD, *[a.format(disk=disk) for a in args]])
    script = (f"mount -t tmpfs -o size={size_kb}k tmpfs '{disk}' && head -c {fill_kb * 1024} /dev/zero > "
              f"'{disk}/fill' && exec {argv}")
    return subprocess.run(["unshare", "-rm", "sh", "-c", script], capture_output=True, text=True, cwd=REPO,
                          env=_env(), timeout=300)


needs_tmpfs = pytest.mark.skipif(not _can_mount_tmpfs(), reason="cannot mount a small tmpfs (unshare -rm)")


@needs_tmpfs
def test_disk_full_writing_a_gif_is_one_line_naming_it(tmp_path):
    result = _on_a_full_disk(tmp_path, ["sim", "demo", "--out", "{disk}/demo.gif"], size_kb=256, fill_kb=200)
    assert result.returncode == EXIT_FAILED, result.stderr
    lines = _error_lines(result.stderr)
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith(f"error: no space left on device writing {tmp_path / 'disk' / 'demo.gif'} (")
    assert lines[0].endswith(f" free on {tmp_path / 'disk'})")


@needs_tmpfs
def test_generate_on_a_nearly_full_disk_is_refused_before_it_starts(tmp_path):
    result = _on_a_full_disk(tmp_path, ["generate", "-c", "smoke", "--episodes", "24", "--out", "{disk}/raw"],
                             size_kb=400, fill_kb=300)
    assert result.returncode == EXIT_INPUT, result.stderr
    lines = _error_lines(result.stderr)
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    assert lines[0].startswith("error: a data set of 24 episodes of 38 frames x 100 vertices needs about 1.0 MiB "
                               f"under {tmp_path / 'disk' / 'raw'} but {tmp_path / 'disk'} has ")
    assert lines[0].endswith("KiB free: about 2 episodes fit")


def test_a_shard_write_that_runs_out_of_space_names_the_shard_and_leaves_nothing(tmp_path, monkeypatch):
    # The fault at the write itself (zarr's chunk writes name no file): the error names the shard being written.
    import dataset.shards as shards
    from clothsim.episodes import Episodes

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(shards, "write_rows", full)
    episodes = Episodes.allocate(1, 8, 4)
    target = tmp_path / "shard-00000.zarr"
    with pytest.raises(OSError) as info:
        shards.write_episode_group(target, episodes, {})
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(target)
    assert list(tmp_path.iterdir()) == []
    assert failure_line(info.value)[1].startswith(f"no space left on device writing {target} (")


def test_an_absurd_size_is_refused_before_any_work_saying_what_fits(tmp_path):
    out = tmp_path / "raw"
    result = runner.invoke(app, ["generate", "--episodes", "1000000000000", "--out", str(out)])
    assert result.exit_code == EXIT_INPUT
    lines = _error_lines(result.stderr)
    assert len(lines) == 1
    assert lines[0].startswith("error: a data set of 1,000,000,000,000 episodes of 38 frames x 1600 vertices needs about")
    fits = int(lines[0].rsplit("about ", 1)[1].split()[0].replace(",", ""))
    free = shutil.disk_usage(tmp_path).free
    assert abs(fits - free // (38 * 1600 * 12)) <= max(10, fits // 100)  # what fits, from the free space
    assert not out.exists()  # no manifest left behind


def test_a_failed_generate_leaves_no_manifest(tmp_path):
    out = tmp_path / "raw"
    result = runner.invoke(app, ["generate", "--episodes", "3", "--device", "cuda", "--out", str(out)],
                           env={"CUDA_VISIBLE_DEVICES": ""})
    assert result.exit_code != 0 and "cuda" in result.stderr
    assert not out.exists()


def test_a_config_that_cannot_be_read_is_named(tmp_path, monkeypatch):
    # The fault at the read (root reads anything, so chmod cannot make it here; the next test does where it can).
    config = tmp_path / "mine.toml"
    config.write_text("base = 'smoke'\n")
    real = Path.read_bytes

    def denied(self):
        if self == config:
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        return real(self)

    monkeypatch.setattr(Path, "read_bytes", denied)
    result = runner.invoke(app, ["evaluate", "-c", str(config), "--run-dir", str(tmp_path / "run")])
    assert result.exit_code == EXIT_FAILED
    assert _error_lines(result.stderr) == [f"error: permission denied: {config}"]


@pytest.mark.skipif(os.geteuid() == 0, reason="root may read anything")
def test_a_config_without_read_permission_is_named(tmp_path):
    config = tmp_path / "mine.toml"
    config.write_text("base = 'smoke'\n")
    config.chmod(0o000)
    result = subprocess.run([*MPD, "evaluate", "-c", str(config), "--run-dir", str(tmp_path / "run")],
                            capture_output=True, text=True, cwd=REPO, env=_env(), timeout=120)
    assert result.returncode == EXIT_FAILED, result.stderr
    assert _error_lines(result.stderr) == [f"error: permission denied: {config}"]


def test_ctrl_c_exits_130_saying_how_to_continue(tmp_path):
    out = tmp_path / "raw"
    proc = subprocess.Popen([*MPD, "generate", "-c", "smoke", "--episodes", "5000", "--batch", "8",
                             "--shard-size", "8", "--out", str(out)], cwd=REPO, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (out / "generate.jsonl").is_file() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.2)
    time.sleep(1.0)  # inside the simulation loop
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == EXIT_INTERRUPTED, stderr
    lines = _error_lines(stderr)
    assert lines[-1].startswith("error: interrupted: run the same command again to continue"), stderr
    assert "--resume" in lines[-1] and "Traceback" not in stderr


def test_a_bad_option_is_one_error_line_not_a_panel():
    result = runner.invoke(app, ["generate", "--episodez", "3"])
    assert result.exit_code == EXIT_INPUT
    lines = _error_lines(result.stderr)
    assert len(lines) == 1 and lines[0].startswith("error: No such option: --episodez")
    assert "`mpd generate --help`" in lines[0] and "╭" not in result.stderr


def test_mpd_debug_shows_the_traceback(tmp_path):
    missing = str(tmp_path / "nothing")
    plain = subprocess.run([*MPD, "data", "info", missing], capture_output=True, text=True, cwd=REPO, env=_env(),
                           timeout=120)
    debug = subprocess.run([*MPD, "data", "info", missing], capture_output=True, text=True, cwd=REPO,
                           env=_env(MPD_DEBUG="1"), timeout=120)
    assert plain.returncode == EXIT_INPUT and "Traceback" not in plain.stderr
    assert _error_lines(plain.stderr)[0].startswith("error: ") and missing in plain.stderr
    assert debug.returncode != 0 and "Traceback (most recent call last)" in debug.stderr


@pytest.mark.parametrize("exc, code, line", [
    (OSError(errno.ENOSPC, "No space left on device", "/d/x.pt"), EXIT_FAILED, "no space left on device writing "
                                                                                "/d/x.pt"),
    (PermissionError(errno.EACCES, "Permission denied", "/d/split"), EXIT_FAILED, "permission denied: /d/split"),
    (OSError(errno.EFBIG, "File too large", "/d/x.pt"), EXIT_FAILED, "file too large writing /d/x.pt (the "
                                                                       "file-size limit, `ulimit -f`)"),
    (OSError(errno.ENOSPC, "No space left on device"), EXIT_FAILED, "no space left on device"),
    (ValueError("first\nsecond"), EXIT_INPUT, "first"),
    (FileNotFoundError("our message"), EXIT_INPUT, "our message"),
    (KeyError("x"), EXIT_FAILED, "KeyError: 'x' (MPD_DEBUG=1 shows the traceback)"),
])
def test_failure_lines(exc, code, line):
    got_code, got_line = failure_line(exc)
    assert got_code == code and got_line.startswith(line)


def test_progress_is_printed_as_lines_when_output_is_not_a_terminal(tmp_path):
    result = subprocess.run([*MPD, "generate", "-c", "smoke", "--episodes", "6", "--batch", "3", "--shard-size", "3",
                             "--out", str(tmp_path / "raw")], capture_output=True, text=True, cwd=REPO,
                            env=_env(MPD_PROGRESS_EVERY_S="0"), timeout=300)
    assert result.returncode == 0, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.startswith("generate raw: ")]
    assert [line.split()[2] for line in lines] == ["3/6", "6/6"], result.stderr
    assert lines[-1].startswith("generate raw: 6/6 ep (100 %), ") and "ep/s" in lines[-1]
    assert "\x1b[" not in result.stderr  # no terminal control codes in a log


@pytest.fixture(scope="module")
def smoke_raw(tmp_path_factory):
    """The smoke config's 24 raw episodes (generated once for this module)."""
    out = tmp_path_factory.mktemp("smoke") / "raw"
    result = runner.invoke(app, ["generate", "-c", "smoke", "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out


@needs_tmpfs
def test_a_split_that_cannot_fit_is_refused_before_it_starts(smoke_raw, tmp_path):
    result = _on_a_full_disk(tmp_path, ["split", str(smoke_raw), "--out", "{disk}/splits"], size_kb=600, fill_kb=0)
    assert result.returncode == EXIT_INPUT, result.stderr
    lines = _error_lines(result.stderr)
    from clothsim.fileio import format_bytes
    from dataset.shards import store_bytes

    need = format_bytes(sum(store_bytes(p) for p in (smoke_raw / "shards").iterdir()))
    assert len(lines) == 1 and lines[0].startswith(f"error: the split of {smoke_raw} needs about {need} under ")
    assert lines[0].endswith(" free")


def test_a_split_write_that_runs_out_of_space_names_the_split_and_leaves_nothing(smoke_raw, tmp_path, monkeypatch):
    import dataset.split as split_module

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(split_module, "_write_splits", full)
    out = tmp_path / "splits"
    result = runner.invoke(app, ["split", str(smoke_raw), "--out", str(out)])
    assert result.exit_code == EXIT_FAILED
    assert _error_lines(result.stderr)[0].startswith(f"error: no space left on device writing {out} (")
    assert list(tmp_path.iterdir()) == []  # no split, no temporary
