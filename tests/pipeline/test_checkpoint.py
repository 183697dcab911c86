"""Checkpoints: atomic writes, weights_only loading, refusal of the wrong model kind or template."""

from __future__ import annotations

import errno
from pathlib import Path

import pytest
import torch

from pipeline.checkpoint import load_file, load_model_checkpoint, save_atomic


def _ckpt(kind="prior", template_hash="a" * 64):
    return {"kind": kind, "template_hash": template_hash, "model": {"w": torch.ones(2)}, "config": {"seed": 0},
            "step": 3}


def test_round_trip_and_checks(tmp_path):
    path = save_atomic(_ckpt(), tmp_path / "sub" / "last.pt")
    assert list(path.parent.iterdir()) == [path]  # no temp file left
    ckpt = load_model_checkpoint(path, "prior", "a" * 64)
    assert torch.equal(ckpt["model"]["w"], torch.ones(2)) and ckpt["step"] == 3
    with pytest.raises(ValueError, match="holds a 'prior' model, expected 'residual'"):
        load_model_checkpoint(path, "residual", "a" * 64)
    with pytest.raises(ValueError, match="trained on template aaaaaaaaaaaa"):
        load_model_checkpoint(path, "prior", "b" * 64)
    with pytest.raises(ValueError, match="unknown model kind"):
        load_model_checkpoint(path, "gnn", None)


def test_missing_truncated_and_pickled_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        load_file(tmp_path / "nope.pt")
    path = save_atomic(_ckpt(), tmp_path / "last.pt")
    path.write_bytes(path.read_bytes()[:40])
    with pytest.raises(ValueError, match="unreadable"):
        load_file(path)

    class Evil:
        def __reduce__(self):
            return (print, ("code ran",))

    torch.save({"model": Evil()}, tmp_path / "evil.pt")
    with pytest.raises(ValueError, match="refusing to unpickle"):
        load_file(tmp_path / "evil.pt")  # weights_only=True refuses arbitrary objects


def test_failed_write_keeps_the_old_file(tmp_path, monkeypatch):
    path = save_atomic(_ckpt(), tmp_path / "last.pt")

    def boom(obj, f):
        f.write(b"partial")
        raise OSError(errno.ENOSPC, "No space left on device")  # a write() error names no file

    monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(OSError) as info:
        save_atomic(_ckpt(kind="ddpm"), path)
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(path)  # the file it was writing
    assert load_file(path)["kind"] == "prior" and list(tmp_path.iterdir()) == [path]


def test_a_write_failure_inside_torch_save_is_the_os_error_behind_it(tmp_path):
    # torch's zip writer reports a failed write() as "unexpected pos ..."; save_atomic surfaces the OSError behind
    # it. A real one: the file-size limit (RLIMIT_FSIZE) makes write() fail with EFBIG part-way through the file.
    import subprocess
    import sys

    code = (
        "import resource, sys, torch\n"
        "from pipeline.checkpoint import save_atomic\n"
        "resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))\n"
        "try:\n"
        "    save_atomic({'w': torch.zeros(100_000)}, sys.argv[1])\n"
        "except OSError as exc:\n"
        "    print(exc.errno, exc.filename)\n"
    )
    target = tmp_path / "last.pt"
    out = subprocess.run([sys.executable, "-c", code, str(target)], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).resolve().parents[2])
    assert out.stdout.split() == [str(errno.EFBIG), str(target)], out.stderr
    assert list(tmp_path.iterdir()) == []  # no partial file, no temporary left


def test_bf16_export_keeps_buffers_exact():
    from pipeline.checkpoint import state_dict_to

    model = torch.nn.Linear(3, 2)
    model.register_buffer("norm_mean", torch.tensor([1.0 + 1e-6], dtype=torch.float32))
    model.register_buffer("norm_sum", torch.tensor([123456.789], dtype=torch.float64))
    params = {name for name, _ in model.named_parameters()}
    out = state_dict_to(model.state_dict(), torch.bfloat16, params)
    assert out["weight"].dtype == torch.bfloat16 and out["bias"].dtype == torch.bfloat16
    assert torch.equal(out["norm_mean"], model.norm_mean) and torch.equal(out["norm_sum"], model.norm_sum)


@pytest.mark.parametrize("content, message", [
    (b"", r"is empty \(0 bytes\): not a checkpoint"),
    (bytes(range(256)) * 16, r"is not a checkpoint \(not a torch.save archive; 4,096 bytes\)"),
    (b"PK\x03\x04" + b"\0" * 60, r"is unreadable: truncated or damaged \(64 bytes\)"),
])
def test_files_that_are_not_checkpoints_say_so(tmp_path, content, message):
    path = tmp_path / "last.pt"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=message) as info:
        load_file(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_is_trained_reads_through_the_same_checks(tmp_path):
    # `mpd run` asks whether a stage is trained before loading anything: an empty last.pt is a clear error there too.
    from pipeline.training_stages import checkpoint_path, is_trained

    ckpt = checkpoint_path(tmp_path, "prior")
    ckpt.parent.mkdir(parents=True)
    ckpt.write_bytes(b"")
    with pytest.raises(ValueError, match="is empty"):
        is_trained(tmp_path, "prior")
    save_atomic({**_ckpt(), "finished": True}, ckpt)
    assert is_trained(tmp_path, "prior")
