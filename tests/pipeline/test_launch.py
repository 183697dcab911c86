"""`mpd train --gpus N --nnodes M`: the torchrun invocation, and the child environment."""

from __future__ import annotations

import subprocess
import sys

import pytest

from pipeline import launch
from pipeline.launch import torchrun_argv, train_command


def _opt(argv: list[str], name: str) -> str:
    return argv[argv.index(name) + 1]


def test_sixteen_gpus_on_two_nodes():
    argv = torchrun_argv("residual", "paper", ["train_residual.steps=10"], "/runs/paper", gpus=16, nnodes=2,
                         node_rank=1, master_addr="node0", master_port=29400, cache_prior=True, python="py")
    assert argv[:3] == ["py", "-m", "torch.distributed.run"]
    assert (_opt(argv, "--nproc_per_node"), _opt(argv, "--nnodes"), _opt(argv, "--node_rank")) == ("8", "2", "1")
    assert (_opt(argv, "--master_addr"), _opt(argv, "--master_port")) == ("node0", "29400")
    child = argv[argv.index("-m", 3):]  # the rank entry point and its arguments
    assert child[:3] == ["-m", "pipeline.launch", "residual"]
    assert _opt(child, "--config") == "paper" and _opt(child, "--run-dir") == "/runs/paper"
    sets = [child[i + 1] for i, a in enumerate(child) if a == "--set"]
    assert sets == ["train_residual.steps=10", 'device="cuda"']
    assert "--cache-prior" in child and "--resume" not in child


def test_bad_gpu_layouts_are_rejected():
    with pytest.raises(ValueError, match="not divisible"):
        torchrun_argv("prior", "smoke", [], "r", gpus=12, nnodes=5)
    with pytest.raises(ValueError, match="node_rank"):
        torchrun_argv("prior", "smoke", [], "r", gpus=16, nnodes=2, node_rank=2)
    with pytest.raises(ValueError, match="unknown model kind"):
        torchrun_argv("gnn", "smoke", [], "r", gpus=2)
    with pytest.raises(ValueError, match="total"):
        torchrun_argv("prior", "smoke", [], "r", gpus=0, nnodes=2)


@pytest.fixture
def gpus_visible(monkeypatch):
    """Pretend this machine has `n` GPUs (the launcher only counts them before starting torchrun)."""
    import torch

    def set_count(n: int) -> None:
        monkeypatch.setattr(torch.cuda, "is_available", lambda: n > 0)
        monkeypatch.setattr(torch.cuda, "device_count", lambda: n)

    return set_count


@pytest.mark.parametrize("visible, gpus, nnodes, message", [
    (0, 2, 1, "--gpus 2 needs 2 GPUs on this machine, but CUDA is not available here"),
    (1, 2, 1, "--gpus 2 needs 2 GPUs on this machine, but only 1 GPU visible here"),
    (4, 16, 2, r"--gpus 16 needs 8 GPUs on each of the 2 nodes \(--gpus is the total\), but only 4 GPUs visible"),
    (0, 1, 1, "--gpus 1 needs 1 GPU on this machine, but CUDA is not available here"),
])
def test_too_few_gpus_is_refused_before_torchrun(monkeypatch, tmp_path, gpus_visible, visible, gpus, nnodes, message):
    gpus_visible(visible)
    monkeypatch.setattr(launch.subprocess, "run", lambda *a, **k: pytest.fail("torchrun started without the GPUs"))
    with pytest.raises(ValueError, match=message):
        train_command("prior", "smoke", [], tmp_path, gpus=gpus, nnodes=nnodes)


def test_train_command_relaunches_through_torchrun(monkeypatch, tmp_path, gpus_visible):
    gpus_visible(8)
    calls = []

    def fake_run(argv, env):
        calls.append((argv, env))
        return subprocess.CompletedProcess(argv, 0)

    monkeypatch.setattr(launch.subprocess, "run", fake_run)
    monkeypatch.setenv("NCCL_NVLS_ENABLE", "1")
    (tmp_path / "checkpoints" / "residual").mkdir(parents=True)
    (tmp_path / "checkpoints" / "residual" / "resume.pt").write_bytes(b"the run --resume continues")
    out = train_command("residual", "smoke", [], tmp_path, gpus=16, nnodes=2, node_rank=0, master_addr="node0",
                        master_port=29500, resume=True, extra={"cache_prior": False})
    (argv, env), = calls
    assert argv[0] == sys.executable and _opt(argv, "--nproc_per_node") == "8" and "--resume" in argv
    assert env["NCCL_NVLS_ENABLE"] == "0"  # multicast stays off whatever the caller's environment says
    assert out is None  # no checkpoint was written by the fake ranks


def test_train_command_checks_config_before_launching(monkeypatch, tmp_path):
    monkeypatch.setattr(launch.subprocess, "run", lambda *a, **k: pytest.fail("launched despite a bad config"))
    with pytest.raises(ValueError, match="unknown config key 'train_prior.stepz'"):
        train_command("prior", "smoke", ["train_prior.stepz=3"], tmp_path, gpus=2)
    with pytest.raises(ValueError, match="unknown training options"):
        train_command("prior", "smoke", [], tmp_path, gpus=2, extra={"bogus": 1})


def test_failed_ranks_propagate_the_exit_code(monkeypatch, tmp_path, gpus_visible):
    gpus_visible(4)
    monkeypatch.setattr(launch.subprocess, "run", lambda argv, env: subprocess.CompletedProcess(argv, 3))
    with pytest.raises(SystemExit) as info:
        train_command("prior", "smoke", [], tmp_path, gpus=4)
    assert info.value.code == 3


def test_an_existing_run_is_refused_before_torchrun_starts(monkeypatch, tmp_path, gpus_visible):
    gpus_visible(2)
    folder = tmp_path / "checkpoints" / "prior"
    folder.mkdir(parents=True)
    (folder / "last.pt").write_bytes(b"trained")
    monkeypatch.setattr(launch.subprocess, "run", lambda *a, **k: pytest.fail("torchrun started over a trained run"))
    with pytest.raises(ValueError, match="already holds a prior run"):
        train_command("prior", "smoke", [], tmp_path, gpus=2)
    assert (folder / "last.pt").read_bytes() == b"trained"
    started = []
    monkeypatch.setattr(launch.subprocess, "run",
                        lambda argv, env: started.append(argv) or subprocess.CompletedProcess(argv, 3))
    with pytest.raises(SystemExit):
        train_command("prior", "smoke", [], tmp_path, gpus=2, force=True)
    # --force goes to the ranks, which train beside the old run and replace it only once they have ended: a failed
    # launch leaves it in place.
    assert "--force" in started[0]
    assert (folder / "last.pt").read_bytes() == b"trained"


@pytest.mark.parametrize("rank, lines", [("0", 1), ("1", 0)])
def test_a_rank_reports_a_user_error_once(monkeypatch, tmp_path, capsys, rank, lines):
    monkeypatch.setenv("RANK", rank)
    assert launch.main(["prior", "--config", "smoke", "--run-dir", str(tmp_path)]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == lines and all(line.startswith("error: ") and "mpd generate" in line for line in err)


def test_a_rank_whose_disk_fills_reports_it_in_one_line(monkeypatch, tmp_path, capsys):
    import errno

    import pipeline.training_stages as stages

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "resume.pt"))

    monkeypatch.setenv("RANK", "0")
    monkeypatch.setattr(stages, "train_stage", full)
    assert launch.main(["prior", "--config", "smoke", "--run-dir", str(tmp_path)]) == 1
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith(f"error: no space left on device writing {tmp_path / 'resume.pt'} (")
