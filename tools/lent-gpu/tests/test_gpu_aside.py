"""tools/lent-gpu/aside.sh: figures and weights set aside for a GPU session and restored exactly, nothing lost."""

import shutil
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", *args], cwd=repo, check=True, capture_output=True, text=True).stdout


def _aside(repo: Path, verb: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", "tools/lent-gpu/aside.sh", verb], cwd=repo, capture_output=True, text=True, timeout=60)


def _repo(tmp_path: Path) -> Path:
    repo = tmp_path / "repo"
    (repo / "tools" / "lent-gpu").mkdir(parents=True)
    shutil.copy(ROOT / "tools" / "lent-gpu" / "aside.sh", repo / "tools" / "lent-gpu")
    (repo / "results" / "h100" / "checkpoints").mkdir(parents=True)
    (repo / "results" / "h100" / "checkpoints" / "prior.pt").write_bytes(bytes(range(256)) * 8)
    (repo / "results" / "h100" / "figures").mkdir()
    (repo / "results" / "h100" / "figures" / "curve.png").write_bytes(b"\x89PNG" + bytes(100))
    (repo / "results" / "bench-sim.md").write_text("kept in the tree\n")
    _git(repo, "init", "-q")
    _git(repo, "add", ".")
    _git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "init")
    return repo


def test_out_removes_exactly_the_figures_and_weights_and_back_restores_them(tmp_path):
    repo = _repo(tmp_path)
    result = _aside(repo, "out")
    assert result.returncode == 0, result.stderr
    assert "2 files" in result.stdout
    assert not (repo / "results" / "h100" / "checkpoints" / "prior.pt").exists()
    assert not (repo / "results" / "h100" / "figures" / "curve.png").exists()
    assert (repo / "results" / "bench-sim.md").exists()
    assert (repo / ".gpu" / "aside.tar").exists()
    assert "/.gpu/" in (repo / ".git" / "info" / "exclude").read_text()  # never carried, never committed
    assert _aside(repo, "out").returncode == 1  # a second `out` would overwrite the only copy
    result = _aside(repo, "back")
    assert result.returncode == 0, result.stderr
    assert _git(repo, "status", "--porcelain") == ""  # every file back, bit for bit
    assert not (repo / ".gpu" / "aside.tar").exists()


def test_back_keeps_weights_written_since(tmp_path):
    repo = _repo(tmp_path)
    assert _aside(repo, "out").returncode == 0
    new = repo / "results" / "h100" / "checkpoints" / "prior.pt"
    new.write_bytes(b"weights of this session's run")
    result = _aside(repo, "back")
    assert result.returncode == 0, result.stderr
    assert "1 written since and kept" in result.stdout
    assert new.read_bytes() == b"weights of this session's run"
    assert (repo / "results" / "h100" / "figures" / "curve.png").read_bytes().startswith(b"\x89PNG")


def test_out_refuses_uncommitted_changes_and_back_needs_an_out(tmp_path):
    repo = _repo(tmp_path)
    assert _aside(repo, "back").returncode == 1
    (repo / "results" / "h100" / "figures" / "curve.png").write_bytes(b"edited, not committed")
    result = _aside(repo, "out")
    assert result.returncode == 1 and "differ from the last commit" in result.stderr
    assert (repo / "results" / "h100" / "figures" / "curve.png").read_bytes() == b"edited, not committed"
    assert _aside(repo, "sideways").returncode == 2
