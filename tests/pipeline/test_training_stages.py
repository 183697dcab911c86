"""Training stages against the real models on a tiny simulated dataset: prior -> residual (frozen prior) -> ddpm."""

from __future__ import annotations

import shutil

import pytest
import torch

from clothsim.template import grid_template
from dataset.generate import generate
from dataset.loader import WindowDataset
from dataset.split import split
from models.graph import MeshGraph
from models.mesh_prior import MeshPriorGNN
from models.residual_dit import ResidualDiT
from pipeline.checkpoint import load_file
from pipeline.config import load_config, make_template
from pipeline.fingerprint import file_digest, split_key
from pipeline.training_stages import (
    PriorCachedWindows,
    checkpoint_path,
    is_trained,
    load_trained,
    prior_rollout,
    splits_dir,
    train_stage,
)

# 5 x 4 cloth, 12-frame episodes, loose validity bounds: the real simulator in a second or two.
TINY = ["template.nx=5", "template.ny=4", "template.spacing=0.02", "sim.episode_frames=12", "sim.substeps=4",
        "sim.max_strain=1e6", "sim.max_speed=1e6", "sim.max_penetration=1e6",
        "train_prior.steps=6", "train_prior.batch_size=4", "train_prior.val_every=3", "train_prior.ckpt_every=3",
        "train_residual.steps=4", "train_residual.batch_size=4", "train_residual.val_every=2",
        "train_ddpm.steps=3", "train_ddpm.batch_size=4", "train_ddpm.val_every=3"]


@pytest.fixture(scope="module")
def data_run(tmp_path_factory):
    """A run directory with data only (generated and split once per module; tests copy it before changing it)."""
    run_dir = tmp_path_factory.mktemp("run")
    cfg = load_config("smoke", TINY)
    generate(run_dir / "data" / "raw", 9, seed=0, batch=9, shard_size=9, sim_config=cfg.sim,
             template=make_template(cfg.template), progress=False)
    split(run_dir / "data" / "raw", splits_dir(run_dir), fractions=(0.34, 0.33, 0.33), stride=2, seed=0,
          progress=False)
    return cfg, run_dir


@pytest.fixture
def run(data_run, tmp_path):
    """This test's own copy of the data-only run."""
    cfg, source = data_run
    shutil.copytree(source, tmp_path / "run")
    return cfg, tmp_path / "run"


@pytest.fixture(scope="module")
def prior_run(data_run, tmp_path_factory):
    """A copy of the run with the prior trained (shared: tests that train more copy it first)."""
    cfg, source = data_run
    run_dir = tmp_path_factory.mktemp("prior") / "run"
    shutil.copytree(source, run_dir)
    train_stage(cfg, run_dir, "prior", progress=False)
    return cfg, run_dir


def _copy(run_dir, tmp_path):
    shutil.copytree(run_dir, tmp_path / "copy")
    return tmp_path / "copy"


def test_prior_stage_trains_and_loads(run):
    cfg, run_dir = run
    ckpt = train_stage(cfg, run_dir, "prior", progress=False)
    assert ckpt == checkpoint_path(run_dir, "prior") and is_trained(run_dir, "prior")
    state = load_file(ckpt)
    assert state["kind"] == "prior" and state["step"] == 6 and state["config"]["name"] == "smoke"
    assert set(state["normalizers"]) >= {"velocity", "action", "target"}
    assert state["inputs"] == {"split": split_key(splits_dir(run_dir))}
    prior = load_trained(run_dir, "prior")
    assert isinstance(prior, MeshPriorGNN) and not prior.training
    assert prior.template_hash == state["template_hash"]
    # the fitted statistics came from the split, not the defaults
    assert not torch.allclose(prior.target_normalizer.std, torch.ones(3))


def test_an_existing_run_is_replaced_only_with_force(prior_run, tmp_path):
    cfg, run_dir = prior_run
    run_dir = _copy(run_dir, tmp_path)
    with pytest.raises(ValueError, match="already holds a prior run .*--resume to continue it or --force"):
        train_stage(cfg, run_dir, "prior", progress=False)
    with pytest.raises(ValueError, match="pass one of them"):
        train_stage(cfg, run_dir, "prior", resume=True, force=True, progress=False)
    # both refusals left the trained checkpoint as it was
    assert checkpoint_path(run_dir, "prior").read_bytes() == checkpoint_path(prior_run[1], "prior").read_bytes()
    train_stage(load_config("smoke", [*TINY, "train_prior.steps=2"]), run_dir, "prior", force=True, progress=False)
    assert load_file(checkpoint_path(run_dir, "prior"))["step"] == 2


def test_prior_stage_resumes_to_more_steps(prior_run, tmp_path):
    cfg, run_dir = prior_run
    run_copy = _copy(run_dir, tmp_path)
    longer = load_config("smoke", [*TINY, "train_prior.steps=8"])
    train_stage(longer, run_copy, "prior", resume=True, progress=False)
    assert load_file(checkpoint_path(run_copy, "prior"))["step"] == 8
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        train_stage(cfg, run_copy, "ddpm", resume=True, progress=False)


def test_residual_stage_uses_the_frozen_prior(prior_run, tmp_path):
    cfg, run_dir = prior_run
    run_dir = _copy(run_dir, tmp_path)
    with pytest.raises(ValueError, match="only applies to the residual"):
        train_stage(cfg, run_dir, "prior", cache_prior=True, progress=False)
    ckpt = train_stage(cfg, run_dir, "residual", cache_prior=True, progress=False)
    dit = load_trained(run_dir, "residual")
    assert isinstance(dit, ResidualDiT) and bool(dit.scale_fitted) and (dit.residual_scale > 0).all()
    assert load_file(ckpt)["step"] == 4
    assert load_file(ckpt)["inputs"]["prior"] == file_digest(checkpoint_path(run_dir, "prior"))
    # the cache holds exactly what the on-the-fly rollout computes
    prior = load_trained(run_dir, "prior")
    data = WindowDataset(splits_dir(run_dir) / "train.zarr")
    cached = PriorCachedWindows(data, prior, batch_size=2)
    idx = torch.tensor([0, len(data) - 1])
    torch.testing.assert_close(cached.get_batch(idx)["prior_disp"], prior_rollout(prior, data.get_batch(idx)))
    # on the fly trains as well
    train_stage(load_config("smoke", [*TINY, "train_residual.steps=2"]), run_dir, "residual", force=True,
                progress=False)
    assert load_file(ckpt)["step"] == 2


def test_a_residual_of_another_prior_is_refused(prior_run, tmp_path):
    cfg, run_dir = prior_run
    run_dir = _copy(run_dir, tmp_path)
    train_stage(cfg, run_dir, "residual", progress=False)
    train_stage(load_config("smoke", [*TINY, "train_prior.steps=2"]), run_dir, "prior", force=True, progress=False)
    with pytest.raises(ValueError, match="was trained on another prior .*mpd train residual --force"):
        load_trained(run_dir, "residual")
    with pytest.raises(ValueError, match="was trained on another prior"):
        train_stage(cfg, run_dir, "residual", resume=True, progress=False)


def test_a_config_that_does_not_match_the_checkpoint_or_data_is_refused(prior_run, tmp_path):
    cfg, run_dir = prior_run
    with pytest.raises(ValueError, match=r"prior.hidden: 16 in the config, 32 in .*last.pt"):
        load_trained(run_dir, "prior", config=load_config("smoke", [*TINY, "prior.hidden=16"]))
    assert load_trained(run_dir, "prior", config=load_config("smoke", [*TINY, "train_prior.log_every=1"]))
    with pytest.raises(ValueError, match=r"the config's template \(6 x 4 grid, 24 vertices\) is not the one"):
        train_stage(load_config("smoke", [*TINY, "template.nx=6"]), _copy(run_dir, tmp_path), "ddpm", progress=False)


def test_ddpm_stage(run):
    cfg, run_dir = run
    train_stage(cfg, run_dir, "ddpm", progress=False)
    model = load_trained(run_dir, "ddpm", ema=False)
    assert load_file(checkpoint_path(run_dir, "ddpm"))["kind"] == "ddpm" and not model.training


def test_wrong_template_or_kind_is_refused(prior_run, tmp_path):
    cfg, run_dir = prior_run
    other = MeshGraph.from_template(grid_template(6, 4, 0.02), "cpu")
    with pytest.raises(ValueError, match="trained on template"):
        load_trained(run_dir, "prior", graph=other)
    wrong = tmp_path / "run"
    shutil.copytree(splits_dir(run_dir), splits_dir(wrong))
    checkpoint_path(wrong, "ddpm").parent.mkdir(parents=True)
    shutil.copy(checkpoint_path(run_dir, "prior"), checkpoint_path(wrong, "ddpm"))
    with pytest.raises(ValueError, match="holds a 'prior' model, expected 'ddpm'"):
        load_trained(wrong, "ddpm")


def test_missing_data_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="mpd generate"):
        train_stage(load_config("smoke"), tmp_path, "prior", progress=False)
    with pytest.raises(ValueError, match="unknown model kind"):
        train_stage(load_config("smoke"), tmp_path, "gnn", progress=False)


def test_warm_start_and_rollout_probe(run, tmp_path):
    """--init-from starts from another run's (EMA) weights with a fresh schedule; the rollout probe logs the
    model's and Hold-still's rollout error on validation episodes at every validation."""
    import json

    cfg, run_dir = run
    source = tmp_path / "source"
    shutil.copytree(splits_dir(run_dir), splits_dir(source))
    train_stage(cfg, source, "prior", progress=False)
    warm = tmp_path / "warm"
    shutil.copytree(splits_dir(run_dir), splits_dir(warm))
    still = load_config("smoke", [*TINY, "train_prior.lr=1e-12", "train_prior.steps=3", "train_prior.val_every=3",
                                  "train_prior.probe_episodes=2", "train_prior.probe_horizon=5"])
    train_stage(still, warm, "prior", progress=False, init_from=checkpoint_path(source, "prior"))
    before, after = load_file(checkpoint_path(source, "prior")), load_file(checkpoint_path(warm, "prior"))
    assert after["init_from"] == str(checkpoint_path(source, "prior"))
    weights = [k for k in before["ema"] if "normalizer" not in k]  # (the edge statistics keep accumulating)
    assert len(weights) > 10
    for k in weights:  # lr ~ 0: the warm-started weights are the source's
        torch.testing.assert_close(after["ema"][k].float(), before["ema"][k].float(), atol=1e-6, rtol=0)
    records = [json.loads(line) for line in (checkpoint_path(warm, "prior").parent / "metrics.jsonl").open()]
    probes = [r for r in records if "probe_rollout5_mse" in r]
    assert [r["step"] for r in probes] == [3]
    assert probes[0]["probe_rollout5_mse"] > 0 and probes[0]["probe_hold_rollout5_mse"] > 0
    assert "val_hold_step_rmse_m_ema" in probes[0] and "val_cv_step_rmse_m" in probes[0]
    with pytest.raises(ValueError, match="pick one"):
        train_stage(still, warm, "prior", resume=True, init_from=checkpoint_path(source, "prior"), progress=False)
    narrow = load_config("smoke", [*TINY, "prior.hidden=16"])
    trained = checkpoint_path(warm, "prior").read_bytes()
    with pytest.raises(ValueError, match="does not fit"):
        train_stage(narrow, tmp_path / "warm", "prior", init_from=checkpoint_path(source, "prior"), progress=False,
                    force=True)
    assert checkpoint_path(warm, "prior").read_bytes() == trained  # --force let nothing go before the new run began
    with pytest.raises(FileNotFoundError, match="--init-from"):
        train_stage(cfg, warm, "prior", init_from=tmp_path / "none.pt", progress=False)


def _warm_config(origin, *extra):
    """TINY with train_prior.init_from = `origin`, a learning rate of ~0 (the weights stay the origin's) and 3 steps
    each logged (a stop after the first one is possible)."""
    return load_config("smoke", [*TINY, "train_prior.lr=1e-12", "train_prior.steps=3", "train_prior.log_every=1",
                                 f'train_prior.init_from="{origin}"', *extra])


def _data_only(source, tmp_path, name):
    shutil.copytree(splits_dir(source), splits_dir(tmp_path / name))
    return tmp_path / name


def test_the_configs_init_from_warm_starts_and_records_its_origin(prior_run, tmp_path):
    """train_<kind>.init_from warm-starts like --init-from (which wins over it) and the checkpoint records the
    origin: its file, steps, training seconds and logged curve, summed over a chain of warm starts."""
    import json

    from pipeline.training_stages import seconds_left

    _, source = prior_run
    origin = checkpoint_path(source, "prior")
    cfg = _warm_config(origin)
    warm = _data_only(source, tmp_path, "warm")
    train_stage(cfg, warm, "prior", progress=False, stop_after_s=1e-6)  # stops after its first logged step
    assert load_file(checkpoint_path(warm, "prior"))["step"] == 1
    train_stage(cfg, warm, "prior", progress=False, resume=True)  # a resumed warm start keeps its origin
    before, after = load_file(origin), load_file(checkpoint_path(warm, "prior"))
    assert after["step"] == 3 and after["finished"] and after["init_from"] == str(origin)
    for k in (k for k in before["ema"] if "normalizer" not in k):
        torch.testing.assert_close(after["ema"][k].float(), before["ema"][k].float(), atol=1e-6, rtol=0)
    o = after["origin"]
    assert o["path"] == str(origin) and o["sha256"] == file_digest(origin) and o["other_data"] == []
    assert o["step"] == o["total_steps"] == 6 and o["total_train_seconds"] == before["train_seconds"] > 0
    assert max(r["step"] for r in o["curve"]) == 6 and o["origin"] is None
    # its loss starts where the origin's ended
    first = next(json.loads(line) for line in (warm / "checkpoints" / "prior" / "metrics.jsonl").open()
                 if "val_loss_ema" in line)
    assert first["val_loss_ema"] == pytest.approx(o["curve"][-1]["val_loss_ema"], rel=0.05)
    again = _data_only(source, tmp_path, "again")
    train_stage(cfg, again, "prior", progress=False, init_from=checkpoint_path(warm, "prior"))  # the flag wins
    chained = load_file(checkpoint_path(again, "prior"))["origin"]
    assert chained["path"] == str(checkpoint_path(warm, "prior")) and chained["origin"]["path"] == str(origin)
    assert chained["total_steps"] == 3 + 6 and "curve" not in chained["origin"]
    assert chained["total_train_seconds"] == pytest.approx(after["train_seconds"] + before["train_seconds"])
    assert seconds_left(0.0, 0.0) == 0.0 and seconds_left(5.0, 0.0) == 1e-3  # a limit used up still stops


def test_a_warm_start_must_be_found_and_be_this_model_and_other_data_is_recorded(data_run, prior_run, tmp_path):
    _, source = prior_run
    origin = checkpoint_path(source, "prior")
    warm = _data_only(source, tmp_path, "warm")
    with pytest.raises(FileNotFoundError, match="train_prior.init_from checkpoint not found: nowhere.pt"):
        train_stage(_warm_config("nowhere.pt"), warm, "prior", progress=False)
    checkpoint_path(warm, "prior").parent.mkdir(parents=True)
    own = shutil.copy(origin, checkpoint_path(warm, "prior").with_name("origin.pt"))
    with pytest.raises(ValueError, match="lies in the folder a new prior run replaces"):
        train_stage(_warm_config(own), warm, "prior", progress=False)
    with pytest.raises(ValueError, match=r"does not fit this prior model: prior.noise_std: 0.0005 in the config"):
        train_stage(_warm_config(origin, "prior.noise_std=5e-4"), warm, "prior", progress=False)  # same shapes
    assert not checkpoint_path(warm, "prior").exists()  # refused before anything was written
    # weights trained on another split of the data: used, and said so
    _, data = data_run
    other = tmp_path / "other"
    split(data / "data" / "raw", splits_dir(other), fractions=(0.34, 0.33, 0.33), stride=2, seed=1, progress=False)
    train_stage(_warm_config(origin), other, "prior", progress=False)
    assert load_file(checkpoint_path(other, "prior"))["origin"]["other_data"] == [str(origin)]


def test_checkpoint_weights_prefer_the_ema_and_name_the_file_when_missing():
    from pipeline.training_stages import checkpoint_weights

    ema, model = {"w": 1}, {"w": 2}
    assert checkpoint_weights({"ema": ema, "model": model}, "a.pt") is ema
    assert checkpoint_weights({"ema": ema, "model": model}, "a.pt", ema=False) is model
    assert checkpoint_weights({"ema": None, "model": model}, "a.pt") is model
    with pytest.raises(ValueError, match="a.pt keeps only EMA weights"):
        checkpoint_weights({"ema": ema, "model": None}, "a.pt", ema=False)
    with pytest.raises(ValueError, match="checkpoint b.pt holds no weights"):
        checkpoint_weights({"ema": None}, "b.pt")


def test_a_failed_force_run_leaves_the_previous_checkpoints(prior_run, tmp_path):
    # A real process whose checkpoint writes fail (the file-size limit: write() fails with EFBIG part-way): one
    # error line naming the file, and the run it was replacing is left exactly as it was.
    import os
    import resource
    import subprocess
    import sys
    from pathlib import Path

    _, source = prior_run
    run_dir = _copy(source, tmp_path)
    folder = checkpoint_path(run_dir, "prior").parent
    before = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}
    limit = len(before["last.pt"]) // 2

    def small_files():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))

    argv = [sys.executable, "-c", "from cli import app; app()", "train", "prior", "--force", "--run-dir",
            str(run_dir), *[a for item in TINY for a in ("--set", item)]]
    result = subprocess.run(argv, capture_output=True, text=True, timeout=300, preexec_fn=small_files,
                            cwd=Path(__file__).resolve().parents[2],
                            env={**os.environ, "CUDA_VISIBLE_DEVICES": "", "PYTHONDONTWRITEBYTECODE": "1"})
    assert result.returncode == 1, result.stderr
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in result.stderr, result.stderr
    # the replacement trains beside the old run, so its write is the one that failed
    assert errors[0] == (f"error: file too large writing {folder.parent / '.prior.replacement' / 'resume.pt'} "
                         f"(the file-size limit, `ulimit -f`)")
    assert {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()} == before
    # Without the limit the replacement ends and takes the old run's place; nothing of it is left beside.
    train_stage(load_config("smoke", [*TINY, "train_prior.steps=2"]), run_dir, "prior", force=True, progress=False)
    assert load_file(checkpoint_path(run_dir, "prior"))["step"] == 2
    assert load_file(folder / "resume.pt")["step"] == 2
    assert sorted(p.name for p in folder.parent.iterdir()) == ["prior"]


def test_resuming_another_kinds_state_is_refused_in_one_line(prior_run, tmp_path):
    from typer.testing import CliRunner

    from cli import app

    cfg, source = prior_run
    run_dir = _copy(source, tmp_path)
    ddpm = checkpoint_path(run_dir, "ddpm").parent
    ddpm.mkdir(parents=True)
    shutil.copy(checkpoint_path(run_dir, "prior").parent / "resume.pt", ddpm / "resume.pt")
    with pytest.raises(ValueError, match=r"resume.pt holds the resume state of a 'prior' run, expected 'ddpm'"):
        train_stage(cfg, run_dir, "ddpm", resume=True, progress=False)
    result = CliRunner().invoke(app, ["train", "ddpm", "--resume", "--run-dir", str(run_dir),
                                      *[a for item in TINY for a in ("--set", item)]])
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.exit_code == 2 and len(lines) == 1 and "expected 'ddpm'; --force replaces it" in lines[0]


def test_a_batch_larger_than_the_train_split_is_refused(run):
    cfg, run_dir = run
    windows = len(WindowDataset(splits_dir(run_dir) / "train.zarr"))
    big = load_config("smoke", [*TINY, f"train_prior.batch_size={windows + 1}"])
    with pytest.raises(ValueError, match=f"batch_size {windows + 1:,} is larger than the {windows:,} windows of "
                                         f".*train.zarr: a batch of at most {windows:,} fits"):
        train_stage(big, run_dir, "prior", progress=False)
    assert not checkpoint_path(run_dir, "prior").parent.exists()


def test_a_checkpoint_trained_on_another_split_is_refused(prior_run, tmp_path):
    cfg, source = prior_run
    run_dir = _copy(source, tmp_path)
    load_trained(run_dir, "prior")  # its own split: fine
    shutil.rmtree(splits_dir(run_dir))
    split(run_dir / "data" / "raw", splits_dir(run_dir), fractions=(0.34, 0.33, 0.33), stride=2, seed=1,
          progress=False)
    with pytest.raises(ValueError, match="last.pt was trained on another split of the data than this run's"):
        load_trained(run_dir, "prior")
    with pytest.raises(ValueError, match="trained on another split"):
        train_stage(cfg, run_dir, "prior", resume=True, progress=False)


@pytest.mark.parametrize("kind", ["prior", "ddpm"])
def test_a_stage_stopped_and_resumed_ends_bit_identical_to_one_run_straight_through(run, tmp_path, kind):
    cfg, run_dir = run
    cfg = load_config("smoke", [*TINY, f"train_{kind}.log_every=1", f"train_{kind}.steps=5"])
    straight = _copy(run_dir, tmp_path)
    train_stage(cfg, straight, kind, progress=False)
    train_stage(cfg, run_dir, kind, progress=False, stop_after_s=1e-9)  # stops at its first check, step 1
    assert load_file(checkpoint_path(run_dir, kind))["step"] < 5
    train_stage(cfg, run_dir, kind, resume=True, progress=False)
    a, b = load_file(checkpoint_path(straight, kind)), load_file(checkpoint_path(run_dir, kind))
    assert a["step"] == b["step"] == 5
    for key in ("model", "ema"):
        assert a[key].keys() == b[key].keys()
        assert all(torch.equal(a[key][k], b[key][k]) for k in a[key]), key
    ra = load_file(checkpoint_path(straight, kind).parent / "resume.pt")
    rb = load_file(checkpoint_path(run_dir, kind).parent / "resume.pt")
    assert all(torch.equal(ra["rng"][0][k], rb["rng"][0][k]) for k in ra["rng"][0])


def test_training_off_a_terminal_prints_progress_lines(run):
    import os
    import subprocess
    import sys
    from pathlib import Path

    _, run_dir = run
    argv = [sys.executable, "-c", "from cli import app; app()", "train", "prior", "--run-dir", str(run_dir),
            *[a for item in TINY for a in ("--set", item)], "--set", "train_prior.log_every=2"]
    result = subprocess.run(argv, capture_output=True, text=True, timeout=300, cwd=Path(__file__).resolve().parents[2],
                            env={**os.environ, "CUDA_VISIBLE_DEVICES": "", "MPD_PROGRESS_EVERY_S": "3600"})
    assert result.returncode == 0, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.startswith("train prior: ")]
    assert len(lines) == 1 and lines[0].startswith("train prior: 6/6 steps (100 %), "), result.stderr
    last = [r for r in map(__import__("json").loads, (checkpoint_path(run_dir, "prior").parent / "metrics.jsonl")
                           .read_text().splitlines()) if "loss" in r][-1]
    assert lines[0].endswith(f"loss {last['loss']:.4g}")


def test_training_whose_checkpoints_cannot_fit_is_refused_before_the_first_step(run, monkeypatch):
    import collections

    import clothsim.fileio as fileio
    from pipeline.training_stages import build_model, checkpoint_bytes

    cfg, run_dir = run
    graph = MeshGraph.from_template(grid_template(5, 4, 0.02), "cpu")
    need = checkpoint_bytes(build_model("prior", cfg, graph))
    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(fileio.shutil, "disk_usage", lambda path: usage(need, need - 1000, 1000))
    with pytest.raises(ValueError, match=r"training prior \(its checkpoints\) needs about .* under "
                                         r".*checkpoints/prior but .* has 1,000 bytes free"):
        train_stage(cfg, run_dir, "prior", progress=False)
    assert not checkpoint_path(run_dir, "prior").parent.exists()
    monkeypatch.setattr(fileio.shutil, "disk_usage", lambda path: usage(need, 0, need))
    train_stage(cfg, run_dir, "prior", progress=False)  # exactly enough
    total = sum(p.stat().st_size for p in checkpoint_path(run_dir, "prior").parent.iterdir())
    assert total < need  # the estimate bounds what is written
