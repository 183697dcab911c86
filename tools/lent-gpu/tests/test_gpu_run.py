"""tools/lent-gpu/run.py and tools/lent-gpu/collect.py: what one GPU call packs comes back whole and lands where the next call
and the repository expect it; optimizer states of finished stages stay behind."""

import argparse
import json
import shutil
import subprocess
import time
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[3]


def _fake_run(tmp_path):
    run_dir = tmp_path / "run"
    config = tmp_path / "tiny.toml"
    config.write_text(f'name = "tiny"\nrun_dir = "{run_dir}"\n[generate]\nepisodes = 31034\n')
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


def test_pack_then_collect_round_trip(tmp_path, lent_gpu_script, monkeypatch):
    gpu_run, gpu_collect = lent_gpu_script("run"), lent_gpu_script("collect")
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


def test_a_stage_made_under_other_settings_is_set_aside_and_trained_afresh(tmp_path, lent_gpu_script, monkeypatch):
    """What travelled from a call of another config (or was left on the machine) never finishes this one."""
    from pipeline.config import config_to_dict, load_config
    from pipeline.fingerprint import split_key

    gpu_run = lent_gpu_script("run")
    calls = []
    monkeypatch.setattr(gpu_run, "mpd", lambda *args, **kw: calls.append(args) or 0)
    call, run_dir = _call(gpu_run, tmp_path)
    splits, config = run_dir / "data" / "splits", tmp_path / "tiny.toml"

    def save_prior(cfg) -> Path:
        d = run_dir / "checkpoints" / "prior"
        d.mkdir(parents=True, exist_ok=True)
        torch.save({"kind": "prior", "step": 7, "finished": True, "inputs": {"split": split_key(splits)},
                    "config": config_to_dict(cfg)}, d / "last.pt")
        return d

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


def test_a_new_session_restores_the_published_weights(tmp_path, lent_gpu_script):
    """No .gpu/state (a new checkout): finished stages come back from results/<name>/checkpoints with their
    curves; a stage already started on this machine is left alone."""
    gpu_run = lent_gpu_script("run")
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


def _call(gpu_run, tmp_path, extra=""):
    """A Call on a fake run whose data are a split.json only (enough for the stale checks of fake checkpoints)."""
    run_dir = tmp_path / "run"
    splits = run_dir / "data" / "splits"
    splits.mkdir(parents=True)
    (splits / "split.json").write_text(json.dumps({"params": {"seed": 0}, "template_hash": "t"}))
    config = tmp_path / "tiny.toml"
    config.write_text(f'name = "tiny"\nrun_dir = "{run_dir}"\n[generate]\nepisodes = 31034\n{extra}')
    call = gpu_run.Call(argparse.Namespace(deadline=10_000.0, config=str(config), device="cpu",
                                           state=str(tmp_path / "in")))
    return call, run_dir


def _save_fake(call, run_dir, kind, finished, step=7):
    from pipeline.config import config_to_dict
    from pipeline.fingerprint import split_key

    d = run_dir / "checkpoints" / kind
    d.mkdir(parents=True, exist_ok=True)
    torch.save({"kind": kind, "step": step, "finished": finished, "train_seconds": 1.0,
                "inputs": {"split": split_key(run_dir / "data" / "splits")}, "config": config_to_dict(call.cfg)},
               d / "last.pt")
    (d / "metrics.jsonl").write_text(json.dumps({"step": step, "loss": 1.0, "train_s": 1.0}) + "\n")
    return d


def test_an_unfinished_stage_without_its_optimizer_state_warm_starts_from_its_own_folder(tmp_path, lent_gpu_script,
                                                                                          monkeypatch):
    """Its last weights and their log move to <kind>-warm-start/ (the log beside the weights gives the warm start
    the origin's curve); `mpd train --init-from ... --force` starts from them."""
    gpu_run = lent_gpu_script("run")
    call, run_dir = _call(gpu_run, tmp_path)
    _save_fake(call, run_dir, "prior", finished=False)
    calls = []
    monkeypatch.setattr(gpu_run, "mpd", lambda *args, **kw: calls.append(args) or 0)
    assert call.train("prior") is False  # the fake `mpd train` leaves no checkpoint
    warm = run_dir / "checkpoints" / "prior-warm-start"
    assert sorted(p.name for p in warm.iterdir()) == ["last.pt", "metrics.jsonl"]
    assert calls[0][calls[0].index("--init-from") + 1] == str(warm / "last.pt") and "--force" in calls[0]


def test_a_missing_init_from_is_one_recorded_error(tmp_path, lent_gpu_script, monkeypatch):
    """A config's init_from that is missing, or lies in the run's checkpoints (which setting stale stages aside
    moves), is one recorded error, and no `mpd train` starts."""
    from dataclasses import replace

    gpu_run = lent_gpu_script("run")
    call, run_dir = _call(gpu_run, tmp_path, extra='[train_prior]\ninit_from = "results/tiny/checkpoints/none.pt"\n')
    monkeypatch.setattr(gpu_run, "mpd", lambda *args, **kw: pytest.fail("started without its init_from"))
    assert call.train("prior") is False
    assert call.record["stages"][-1]["error"].startswith("train_prior.init_from results/tiny/checkpoints/none.pt not")
    inside = _save_fake(call, run_dir, "prior-stale", finished=True) / "last.pt"
    call.cfg = replace(call.cfg, train_prior=replace(call.cfg.train_prior, init_from=str(inside)))
    assert call.train("prior") is False and "which this script rearranges" in call.record["stages"][-1]["error"]


def test_a_stage_killed_after_its_finished_checkpoint_counts_as_finished(tmp_path, lent_gpu_script, monkeypatch):
    """rc 124 from the timeout while the process exits: the checkpoint says finished, and the call goes on with it.
    A stage whose budget and start extra do not fit what is left does not start."""
    gpu_run = lent_gpu_script("run")
    call, run_dir = _call(gpu_run, tmp_path, extra="[train_residual]\ntime_budget_s = 330\n")

    def killed_on_exit(*args, **kw):
        _save_fake(call, run_dir, "prior", finished=True, step=9)
        return 124

    monkeypatch.setattr(gpu_run, "mpd", killed_on_exit)
    assert call.train("prior") is True
    assert call.record["stages"][-1] | {"seconds": 0} == {
        "stage": "train prior", "how": "start", "rc": 124, "seconds": 0, "from_step": 0, "to_step": 9,
        "scheduled_steps": None, "finished": True, "train_seconds": 1.0}
    call.deadline = time.monotonic() - call.t0 + 500  # 500 s left
    assert call.train("residual") is False
    assert call.record["stages"][-1]["skipped"].endswith(f"{330 + gpu_run.START_EXTRA_SECONDS['residual']} s needed")


TINY = ["template.nx=5", "template.ny=4", "template.spacing=0.02", "sim.episode_frames=12", "sim.substeps=4",
        "sim.max_strain=1e6", "sim.max_speed=1e6", "sim.max_penetration=1e6",
        "train_prior.steps=6", "train_prior.batch_size=4", "train_prior.val_every=3", "train_prior.ckpt_every=3",
        "train_ddpm.steps=3", "train_ddpm.batch_size=4", "train_ddpm.val_every=3"]


def test_a_config_init_from_continues_the_published_prior(tmp_path, lent_gpu_script, monkeypatch):
    """The published prior, made without init_from, is stale once the config continues it: restore copies it in,
    the stale check sets the copy aside, `mpd train prior` warm-starts from the published file (left untouched) and
    the continuation then matches; the published DiT-DDPM, which does not read the prior, is kept."""
    from dataclasses import replace

    from dataset.generate import generate
    from dataset.split import split
    from pipeline.checkpoint import load_file
    from pipeline.config import load_config, make_template
    from pipeline.fingerprint import file_digest
    from pipeline.training_stages import train_stage

    gpu_run = lent_gpu_script("run")
    first = load_config("smoke", TINY)
    origin_run, run_dir, published = tmp_path / "first", tmp_path / "run", tmp_path / "results"
    generate(origin_run / "data" / "raw", 9, seed=0, batch=9, shard_size=9, sim_config=first.sim,
             template=make_template(first.template), progress=False)
    split(origin_run / "data" / "raw", origin_run / "data" / "splits", fractions=(0.34, 0.33, 0.33), stride=2,
          seed=0, progress=False)
    (published / "checkpoints").mkdir(parents=True)
    (published / "metrics").mkdir()
    for kind in ("prior", "ddpm"):  # what gpu_collect publishes
        train_stage(first, origin_run, kind, progress=False)
        shutil.copy(origin_run / "checkpoints" / kind / "last.pt", published / "checkpoints" / f"{kind}.pt")
        shutil.copy(origin_run / "checkpoints" / kind / "metrics.jsonl", published / "metrics" / f"{kind}.jsonl")
    shutil.copytree(origin_run / "data" / "splits", run_dir / "data" / "splits")  # the data, regenerated
    source = published / "checkpoints" / "prior.pt"
    source_bytes = source.read_bytes()

    config = tmp_path / "tiny.toml"
    config.write_text(f'name = "tiny"\nrun_dir = "{run_dir}"\n[generate]\nepisodes = 31034\n')
    call = gpu_run.Call(argparse.Namespace(deadline=10_000.0, config=str(config), device="cpu",
                                           state=str(tmp_path / "no-state")))
    call.cfg = replace(first, run_dir=str(run_dir),
                       train_prior=replace(first.train_prior, init_from=str(source), lr=1e-12, steps=3))
    call.results_dir = published
    trained = []

    def mpd(*args, timeout=None):  # `mpd train <kind> --config ... --stop-after S`, in this process
        assert "--init-from" not in args  # the config's init_from, not a flag
        trained.append(args[1])
        train_stage(call.cfg, run_dir, args[1], progress=False,
                    stop_after_s=float(args[args.index("--stop-after") + 1]))
        return 0

    monkeypatch.setattr(gpu_run, "mpd", mpd)
    call.restore()
    reasons = call.stale("train prior")
    assert f'train_prior.init_from: {source} in the config, "" in' in reasons[0]
    assert call.stale("train ddpm") == []
    assert call.train("prior") is True and call.train("ddpm") is True and trained == ["prior"]
    assert source.read_bytes() == source_bytes  # read, never moved or overwritten
    assert load_file(run_dir / "checkpoints" / "prior-stale" / "last.pt")["step"] == 6  # the restored copy
    continued = load_file(run_dir / "checkpoints" / "prior" / "last.pt")
    assert continued["origin"]["path"] == str(source) and continued["origin"]["sha256"] == file_digest(source)
    assert max(r["step"] for r in continued["origin"]["curve"]) == 6  # from results/<name>/metrics/prior.jsonl
    assert call.stale("train prior") == [] and call.train("prior") is True and trained == ["prior"]
    record = next(s for s in call.record["stages"] if s.get("how"))
    assert record["how"] == f"init-from {source} (config)" and record["origin_steps"] == 6
