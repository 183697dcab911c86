"""bench/gpu_run.py and bench/gpu_collect.py: what one GPU call packs comes back whole and lands where the next call
and the repository expect it; optimizer states of finished stages stay behind."""

import argparse
import json
import shutil
import subprocess
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def _fake_run(tmp_path):
    run_dir = tmp_path / "run"
    config = tmp_path / "tiny.toml"
    config.write_text(f'name = "tiny"\nrun_dir = "{run_dir}"\n')
    for kind, finished in (("prior", True), ("residual", False)):
        d = run_dir / "checkpoints" / kind
        d.mkdir(parents=True)
        torch.save({"kind": kind, "step": 7, "finished": finished, "ema": {"w": torch.ones(3)}}, d / "last.pt")
        torch.save({"step": 7, "optimizer": torch.randn(1000)}, d / "resume.pt")
        (d / "metrics.jsonl").write_text(json.dumps({"step": 7, "loss": 1.0}) + "\n")
    (run_dir / "results" / "figures").mkdir(parents=True)
    (run_dir / "results" / "report.md").write_text("# report\n")
    (run_dir / "results" / "figures" / "f.png").write_bytes(b"png")
    return run_dir, config


def test_pack_then_collect_round_trip(tmp_path, bench_script, monkeypatch):
    gpu_run, gpu_collect = bench_script("gpu_run"), bench_script("gpu_collect")
    run_dir, config = _fake_run(tmp_path)
    monkeypatch.setattr(gpu_run, "PART_BYTES", 2048)  # several parts, as a large state would need
    args = argparse.Namespace(deadline=10.0, config=str(config), device="cpu", state=str(tmp_path / "in"))
    call = gpu_run.Call(args)
    call.record["data_fingerprint"] = "ab" * 16
    call.pack(tmp_path / "out")
    parts = sorted((tmp_path / "out").glob("state.tgz.*"))
    assert len(parts) > 1 and all(p.stat().st_size <= 2048 for p in parts)
    state, results = tmp_path / "state", tmp_path / "results"
    record = gpu_collect.collect(tmp_path / "out", "tiny", state, results, str(config))
    assert record["config"] == str(config) and (results / "calls.jsonl").read_text().count("\n") == 1
    # a finished stage travels without its optimizer state, an unfinished one with it (it is small here)
    assert not (state / "checkpoints" / "prior" / "resume.pt").exists()
    assert (state / "checkpoints" / "residual" / "resume.pt").is_file()
    assert (state / "results" / "report.md").read_text() == "# report\n"
    # the repository gets the report, the finished weights and every metrics log, and the first fingerprint
    assert (results / "report.md").is_file() and (results / "figures" / "f.png").is_file()
    assert (results / "checkpoints" / "prior.pt").is_file() and not (results / "checkpoints" / "residual.pt").exists()
    assert sorted(p.name for p in (results / "metrics").iterdir()) == ["prior.jsonl", "residual.jsonl"]
    assert json.loads((results / "data-fingerprint.json").read_text())["fingerprint"] == "ab" * 16
    gpu_collect.collect(tmp_path / "out", "tiny", state, results, str(config))  # a second call appends
    assert (results / "calls.jsonl").read_text().count("\n") == 2
    # the next call on a fresh machine restores what travelled, never over this machine's newer files
    fresh = gpu_run.Call(argparse.Namespace(deadline=10.0, config=str(config), device="cpu", state=str(state)))
    for d in (run_dir / "checkpoints").iterdir():
        for f in d.iterdir():
            f.unlink()
    (run_dir / "checkpoints" / "prior").rmdir()
    fresh.restore()
    assert (run_dir / "checkpoints" / "prior" / "last.pt").is_file()
    assert (run_dir / "checkpoints" / "residual" / "resume.pt").is_file()


def test_published_weights_are_committable_and_run_checkpoints_are_not():
    """gpu_collect puts finished stages' weights in results/<name>/checkpoints/: git must not ignore them (every
    other *.pt is ignored, run directories included)."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")

    def ignored(path: str) -> bool:
        return subprocess.run(["git", "check-ignore", "-q", path], cwd=ROOT).returncode == 0

    assert not ignored("results/h100/checkpoints/prior.pt") and not ignored("results/cpu/checkpoints/ddpm.pt")
    assert ignored("runs/h100/checkpoints/prior/last.pt") and ignored("results/h100/prior.pt")


def test_a_stage_made_under_other_settings_is_set_aside_and_trained_afresh(tmp_path, bench_script, monkeypatch):
    """What travelled from a call of another config (or was left on the machine) never finishes this one."""
    from pipeline.config import config_to_dict, load_config
    from pipeline.fingerprint import split_key

    gpu_run = bench_script("gpu_run")
    run_dir = tmp_path / "run"
    splits = run_dir / "data" / "splits"
    splits.mkdir(parents=True)
    (splits / "split.json").write_text(json.dumps({"params": {"seed": 0}, "template_hash": "t"}))
    config = tmp_path / "tiny.toml"
    config.write_text(f'name = "tiny"\nrun_dir = "{run_dir}"\n')

    def save_prior(cfg) -> Path:
        d = run_dir / "checkpoints" / "prior"
        d.mkdir(parents=True, exist_ok=True)
        torch.save({"kind": "prior", "step": 7, "finished": True, "inputs": {"split": split_key(splits)},
                    "config": config_to_dict(cfg)}, d / "last.pt")
        return d

    calls = []
    monkeypatch.setattr(gpu_run, "mpd", lambda *args, **kw: calls.append(args) or 0)
    call = gpu_run.Call(argparse.Namespace(deadline=10_000.0, config=str(config), device="cpu",
                                           state=str(tmp_path / "in")))
    save_prior(load_config(str(config)))
    assert call.stale("train prior") == [] and call.train("prior") is True and calls == []

    d = save_prior(load_config(str(config), ["train_prior.lr=0.123"]))
    reasons = call.stale("train prior")
    assert len(reasons) == 1 and reasons[0].startswith("train_prior.lr:")
    assert call.train("prior") is False                     # the fake `mpd train` leaves no checkpoint
    assert (run_dir / "checkpoints" / "prior-stale" / "last.pt").is_file() and not (d / "last.pt").exists()
    assert len(calls) == 1 and calls[0][:2] == ("train", "prior")
    assert "--resume" not in calls[0] and "--init-from" not in calls[0]
    assert call.record["stages"][0] == {"stage": "train prior", "stale": reasons}


def test_a_new_session_restores_the_published_weights(tmp_path, bench_script):
    """No .gpu/state (a new checkout): finished stages come back from results/<name>/checkpoints with their
    curves; a stage already started on this machine is left alone."""
    gpu_run = bench_script("gpu_run")
    run_dir, config = _fake_run(tmp_path)
    published = tmp_path / "published"
    (published / "checkpoints").mkdir(parents=True)
    (published / "metrics").mkdir()
    torch.save({"kind": "ddpm", "step": 9, "finished": True}, published / "checkpoints" / "ddpm.pt")
    (published / "metrics" / "ddpm.jsonl").write_text('{"step": 9}\n')
    torch.save({"kind": "prior", "step": 99, "finished": True}, published / "checkpoints" / "prior.pt")
    call = gpu_run.Call(argparse.Namespace(deadline=10.0, config=str(config), device="cpu",
                                           state=str(tmp_path / "no-state")))
    call.results_dir = published
    call.restore()
    ddpm = run_dir / "checkpoints" / "ddpm"
    assert torch.load(ddpm / "last.pt", weights_only=True)["step"] == 9
    assert (ddpm / "metrics.jsonl").read_text() == '{"step": 9}\n'
    assert torch.load(run_dir / "checkpoints" / "prior" / "last.pt", weights_only=True)["step"] == 7  # its own
    assert [s["kind"] for s in call.record["stages"]] == ["ddpm"]
