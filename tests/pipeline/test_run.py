"""`run_all`: stage skipping, downstream re-runs, loud failure on a missing artifact, and a tiny end-to-end run."""

import json

import pytest

import pipeline.evaluation_stages as evaluation_stages
import pipeline.run as mpd_run
from pipeline.run import Stage, run_all

TINY = [
    "template.nx=5", "template.ny=5", "sim.max_strain=5.0", "sim.episode_frames=18",
    "generate.episodes=9", "generate.batch=9", "generate.shard_size=9",
    *[f"train_{k}.{f}" for k in ("prior", "residual", "ddpm")
      for f in ("steps=2", "batch_size=4", "warmup_steps=0", "val_every=0", "ckpt_every=0", "log_every=1")],
    "train_residual.scale_fit_batches=1",
    "eval.max_episodes=3", "eval.sweep_max_episodes=3", "eval.batch_size=3", "eval.horizons=[5, 10]",
    "eval.sweep_horizon=5", "eval.gammas=[0.0, 1.0]", "eval.lambdas=[0.0, 0.5]", "eval.residual_steps=2",
    "eval.ddpm_steps=2", "eval.snapshots=2", "eval.nfe_max_episodes=3", "eval.nfe_grid=[2]",
]


NAMES = ("generate", "split", "train prior", "sweep", "evaluate", "report")
PRECIOUS = {"generate", "split", "train prior"}


def fake_stages(tmp_path, calls, settings, broken=None):
    """Stages whose artifact records their settings and the content of the artifact before them (their input), as
    the real ones record a fingerprint; each run writes a new content (a run counter), so downstream goes stale."""

    def make(i, name):
        artifact = tmp_path / f"{name}.done"
        upstream = tmp_path / f"{NAMES[i - 1]}.done" if i else None

        def expected():
            return {"settings": settings.get(name), "input": upstream.read_text() if upstream else None}

        def stale():
            recorded = json.loads(artifact.read_text())["made_from"]
            return [] if recorded == expected() else [f"{name} changed"]

        def run(fresh):
            calls.append((name, fresh))
            if name != broken:
                artifact.write_text(json.dumps({"made_from": expected(), "run": len(calls)}))

        return Stage(name, artifact, artifact.is_file, artifact.is_file, stale, run, precious=name in PRECIOUS)

    return [make(i, n) for i, n in enumerate(NAMES)]


def _use_fakes(monkeypatch, tmp_path, calls, settings, broken=None):
    monkeypatch.setattr(mpd_run, "pipeline_stages", lambda ctx: fake_stages(tmp_path, calls, settings, broken))


def test_stages_skip_when_they_match_and_redo_results_that_do_not(tmp_path, monkeypatch):
    calls, settings = [], {}
    _use_fakes(monkeypatch, tmp_path, calls, settings)
    run_all("smoke", [], tmp_path / "run", None)
    assert calls == [(n, False) for n in NAMES]
    calls.clear()
    run_all("smoke", [], tmp_path / "run", None)
    assert calls == []
    settings["sweep"] = "new grid"  # a results stage: redone without asking, and what is made from it
    run_all("smoke", [], tmp_path / "run", None)
    assert calls == [("sweep", True), ("evaluate", True), ("report", True)]


def test_a_precious_stage_that_does_not_match_is_refused_without_force(tmp_path, monkeypatch):
    calls, settings = [], {}
    _use_fakes(monkeypatch, tmp_path, calls, settings)
    run_all("smoke", [], tmp_path / "run", None)
    calls.clear()
    settings["train prior"] = "hidden 16"
    with pytest.raises(ValueError, match="stage 'train prior': .* does not match this run: train prior changed; "
                                         "pass --force"):
        run_all("smoke", [], tmp_path / "run", None)
    assert calls == []  # refused before anything ran
    run_all("smoke", [], tmp_path / "run", None, force=True)
    assert calls == [("train prior", True), ("sweep", True), ("evaluate", True), ("report", True)]


def test_a_missing_artifact_is_made_and_what_follows_is_checked(tmp_path, monkeypatch):
    calls, settings = [], {}
    _use_fakes(monkeypatch, tmp_path, calls, settings)
    run_all("smoke", [], tmp_path / "run", None)
    calls.clear()
    (tmp_path / "sweep.done").unlink()
    run_all("smoke", [], tmp_path / "run", None)
    assert calls == [("sweep", False), ("evaluate", True), ("report", True)]  # made from the new sweep: redone


def test_until_stops_after_the_named_stage(tmp_path, monkeypatch):
    calls = []
    _use_fakes(monkeypatch, tmp_path, calls, {})
    assert run_all("smoke", [], tmp_path / "run", None, until="train prior") == tmp_path / "train prior.done"
    assert [n for n, _ in calls] == ["generate", "split", "train prior"]
    run_all("smoke", [], tmp_path / "run", None)
    assert [n for n, _ in calls] == list(NAMES)  # the rest, later
    with pytest.raises(ValueError, match="unknown stage 'train'"):
        run_all("smoke", [], tmp_path / "run", None, until="train")


def test_a_stage_without_its_artifact_fails_loudly(tmp_path, monkeypatch):
    calls = []
    _use_fakes(monkeypatch, tmp_path, calls, {}, broken="sweep")
    with pytest.raises(RuntimeError, match="stage 'sweep' finished without its artifact"):
        run_all("smoke", [], tmp_path / "run", None)
    assert [n for n, _ in calls] == ["generate", "split", "train prior", "sweep"]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("tiny") / "run"
    return run_dir, run_all("smoke", TINY, run_dir, "cpu")


@pytest.mark.slow
def test_run_all_end_to_end_on_a_tiny_config(tiny_run):
    run_dir, report = tiny_run
    assert report == run_dir / "results" / "report.md" and report.is_file()
    results = json.loads((run_dir / "results" / "evaluation_test.json").read_text())
    assert set(results["methods"]) == {"DiT-DDPM", "GNN-Only", "MeshPriorDiT-Balanced", "MeshPriorDiT-MinMSE",
                                       "Hold-still", "Constant-velocity"}
    assert results["seed"] == 0 and results["config"]["template"]["nx"] == 5
    # The NFE study: the prior-only row is GNN-Only on the same episodes, to the last bit; Heun and Euler at NFE 2.
    nfe = json.loads((run_dir / "results" / "nfe_test.json").read_text())
    assert [(r["solver"], r["nfe"]) for r in nfe["rows"]] == [("none", 0), ("heun", 2), ("euler", 2)]
    assert nfe["episode_ids"] == results["episode_ids"] and nfe["horizons"] == [10]
    assert nfe["rows"][0]["global_mse"]["10"] == results["methods"]["GNN-Only"]["metrics"]["overall"]["global_mse"]["10"]
    assert all(r["seconds"] > 0 for r in nfe["rows"])
    sweep = json.loads((run_dir / "results" / "sweep.json").read_text())
    assert sweep["split"] == "val" and len(sweep["global_mse"]) == 2
    # Evaluation uses the sweep's operating points.
    assert results["operating_points"]["balanced"]["gamma"] == sweep["selected"]["balanced"]["gamma"]
    for name in ("fig2_rollouts.png", "fig3_per_step_mse.png", "fig5_sweep_heatmaps.png"):
        assert (run_dir / "results" / "figures" / name).is_file()
    # A second run finds every artifact and does nothing: no file of the run is rewritten.
    stamps = {p: p.stat().st_mtime_ns for p in run_dir.rglob("*") if p.is_file()}
    run_all("smoke", TINY, run_dir, "cpu")
    assert {p: p.stat().st_mtime_ns for p in run_dir.rglob("*") if p.is_file()} == stamps


def test_export_meshes_round_trip(tmp_path):
    import numpy as np
    import trimesh

    from clothsim.template import grid_template
    from pipeline.evaluation_stages import export_meshes

    template = grid_template(3, 3)
    frames = template.rest_positions[None] + np.arange(2, dtype=np.float32)[:, None, None] * 0.01
    paths = export_meshes(frames, template.faces, tmp_path / "meshes", "ply")
    assert [p.name for p in paths] == ["frame_000.ply", "frame_001.ply"]
    mesh = trimesh.load(paths[1], process=False)
    np.testing.assert_allclose(mesh.vertices, frames[1], atol=1e-6)
    np.testing.assert_array_equal(mesh.faces, template.faces)


@pytest.mark.slow
def test_rollout_command_renders_and_exports(tiny_run, tmp_path, monkeypatch):
    render = pytest.importorskip("clothsim.render")
    from PIL import Image

    from dataset.loader import EpisodeDataset

    titles = []
    original = render.render_gif
    monkeypatch.setattr(render, "render_gif", lambda panels, *a, **k: (titles.extend(t for t, _ in panels),
                                                                        original(panels, *a, **k))[1])
    run_dir, _ = tiny_run
    out = evaluation_stages.rollout_command(model="gnn", episode=0, out=tmp_path / "r.gif", config="smoke",
                                            overrides=TINY, run_dir=run_dir, split="test", horizon=10, gamma=None,
                                            lam=None, export=tmp_path / "meshes", device="cpu")
    assert out.is_file() and out.stat().st_size > 0
    episode_id = int(EpisodeDataset(run_dir / "data" / "splits" / "test.zarr").episode_ids[0])
    assert titles == [f"gnn, test episode {episode_id}", f"ground truth, test episode {episode_id}"]
    comment = json.loads(Image.open(out).info["comment"])
    assert comment["episode_id"] == episode_id and comment["seed"] == 0 and comment["config"]["template"]["nx"] == 5
    assert len(list((tmp_path / "meshes").glob("frame_*.obj"))) == 3 + 10
    with pytest.raises(ValueError, match="out of range"):
        evaluation_stages.rollout_command(model="oracle", episode=99, out=tmp_path / "o.gif", config="smoke",
                                          overrides=TINY, run_dir=run_dir, split="test", horizon=10, gamma=None,
                                          lam=None, export=None, device="cpu")


def test_missing_checkpoint_is_named(tmp_path):
    from pipeline.context import require_checkpoints

    with pytest.raises(FileNotFoundError, match="residual checkpoint .*mpd train residual"):
        (tmp_path / "checkpoints" / "prior").mkdir(parents=True)
        (tmp_path / "checkpoints" / "prior" / "last.pt").write_bytes(b"")
        require_checkpoints(tmp_path, "meshpriordit")


@pytest.mark.slow
def test_checkpoint_from_another_template_is_refused(tiny_run):
    from clothsim.template import grid_template
    from dataset.loader import load_split_template
    from models.graph import MeshGraph
    from pipeline.context import ModelCache

    run_dir, _ = tiny_run
    other = MeshGraph.from_template(grid_template(4, 4))
    with pytest.raises(ValueError, match="template"):
        ModelCache(run_dir, "cpu", other).get("prior")
    own = MeshGraph.from_template(load_split_template(run_dir / "data" / "splits"))
    assert ModelCache(run_dir, "cpu", own).get("prior").template_hash == own.template_hash


def _copy_run(tiny_run, tmp_path):
    import shutil

    run_dir, _ = tiny_run
    shutil.copytree(run_dir, tmp_path / "run")
    return tmp_path / "run"


@pytest.mark.slow
def test_mpd_run_refuses_other_training_settings_and_redoes_other_results(tiny_run, tmp_path):
    run_dir = _copy_run(tiny_run, tmp_path)
    prior = run_dir / "checkpoints" / "prior" / "last.pt"
    trained = prior.read_bytes()
    with pytest.raises(ValueError, match=r"stage 'train prior': .*prior.hidden: 16 in the config, 32 in .*--force"):
        run_all("smoke", [*TINY, "prior.hidden=16", "train_prior.steps=3"], run_dir, "cpu")
    assert prior.read_bytes() == trained
    report = run_dir / "results" / "report.md"
    stamp = report.stat().st_mtime_ns
    run_all("smoke", [*TINY, "eval.sweep_max_episodes=2"], run_dir, "cpu")  # results only: redone, saying why
    assert json.loads((run_dir / "results" / "sweep.json").read_text())["episodes"] == 2
    assert prior.read_bytes() == trained and report.stat().st_mtime_ns != stamp


@pytest.mark.slow
def test_a_checkpoint_of_the_wrong_kind_is_refused_even_at_gamma_0(tiny_run, tmp_path):
    import shutil

    from pipeline.context import open_run

    run_dir = _copy_run(tiny_run, tmp_path)
    shutil.copy(run_dir / "checkpoints" / "prior" / "last.pt", run_dir / "checkpoints" / "residual" / "last.pt")
    ctx = open_run("smoke", TINY, run_dir, "cpu")
    with pytest.raises(ValueError, match="holds a 'prior' model, expected 'residual'"):
        ctx.predictor("meshpriordit", 0.0, 0.0)


@pytest.mark.slow
def test_evaluate_refuses_a_template_other_than_the_data(tiny_run):
    run_dir, _ = tiny_run
    with pytest.raises(ValueError, match=r"the config's template \(8 x 5 grid, 40 vertices\) is not the one the data"):
        evaluation_stages.evaluate_command(horizon=10, split="test", config="smoke",
                                           overrides=[*TINY, "template.nx=8"], run_dir=run_dir, device="cpu")


@pytest.mark.slow
def test_an_evaluation_at_another_horizon_is_named_by_it(tiny_run, tmp_path):
    run_dir = _copy_run(tiny_run, tmp_path)
    default = run_dir / "results" / "evaluation_test.json"
    before = default.read_bytes()
    md = evaluation_stages.evaluate_command(horizon=5, split="test", config="smoke", overrides=TINY,
                                            run_dir=run_dir, device="cpu")
    assert md == run_dir / "results" / "table1_test_h5.md" and md.is_file()
    assert json.loads((run_dir / "results" / "evaluation_test_h5.json").read_text())["horizons"] == [5]
    assert default.read_bytes() == before  # the configured-horizon evaluation (the report's) is untouched


def _damage(run_dir, how):
    """Break a finished run the ways a user finds it broken; returns the artifact and the line its refusal names."""
    import shutil

    prior, ddpm = run_dir / "checkpoints" / "prior" / "last.pt", run_dir / "checkpoints" / "ddpm" / "last.pt"
    if how == "foreign checkpoint":  # the DiT-DDPM's in the prior's place
        shutil.copy(ddpm, prior)
        return prior, "holds a 'ddpm' model, expected 'prior'"
    if how == "truncated checkpoint":
        prior.write_bytes(prior.read_bytes()[: prior.stat().st_size // 2])
        return prior, "truncated or damaged"
    if how == "corrupted split.json":
        split_json = run_dir / "data" / "splits" / "split.json"
        split_json.write_text(split_json.read_text()[:40])
        return split_json, "split.json is corrupted"
    if how == "random bytes for the split's template":
        (run_dir / "data" / "splits" / "template.npz").write_bytes(bytes(range(256)))
        return run_dir / "data" / "splits" / "split.json", "template.npz is not an .npz archive"
    if how == "damaged split chunk":
        store = run_dir / "data" / "splits" / "test.zarr"
        _flip_a_byte(sorted(p for p in (store / "positions" / "c").rglob("*") if p.is_file())[0])
        return run_dir / "data" / "splits" / "split.json", "test.zarr is damaged: a chunk fails its checksum"
    raise AssertionError(how)


def _flip_a_byte(chunk):
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))


@pytest.mark.slow
@pytest.mark.parametrize("how", ["foreign checkpoint", "truncated checkpoint", "corrupted split.json",
                                 "damaged split chunk", "random bytes for the split's template"])
def test_mpd_run_refuses_a_damaged_or_foreign_artifact_and_force_redoes_it(tiny_run, tmp_path, capsys, how):
    from pipeline.checkpoint import load_file
    from pipeline.fingerprint import split_key

    run_dir = _copy_run(tiny_run, tmp_path)
    key = split_key(run_dir / "data" / "splits")
    artifact, reason = _damage(run_dir, how)
    stage = "split" if artifact.name == "split.json" else "train prior"
    with pytest.raises(ValueError, match=f"stage '{stage}': .*{reason}.*pass --force to redo it"):
        run_all("smoke", TINY, run_dir, "cpu")
    capsys.readouterr()
    run_all("smoke", TINY, run_dir, "cpu", force=True)
    assert f"redo {stage}: " in capsys.readouterr().err
    assert split_key(run_dir / "data" / "splits") == key  # the same split again
    assert load_file(run_dir / "checkpoints" / "prior" / "last.pt")["kind"] == "prior"
    # and the run is whole again: a plain rerun skips every stage
    run_all("smoke", TINY, run_dir, "cpu")
    assert "redo" not in capsys.readouterr().err


@pytest.mark.slow
def test_mpd_run_simulates_a_damaged_raw_shard_again_and_keeps_the_rest(tiny_run, tmp_path, capsys):
    # The raw data is regenerated bit for bit, so a damaged shard needs no --force; nothing after it changes.
    from dataset.inspect import raw_fingerprint
    from dataset.raw import RawDataset

    run_dir = _copy_run(tiny_run, tmp_path)
    raw = RawDataset(run_dir / "data" / "raw")
    intact = raw_fingerprint(raw)
    prior = (run_dir / "checkpoints" / "prior" / "last.pt").read_bytes()
    _flip_a_byte(sorted(p for p in (raw.shard_path(0) / "positions" / "c").rglob("*") if p.is_file())[0])
    run_all("smoke", TINY, run_dir, "cpu")
    assert raw_fingerprint(RawDataset(run_dir / "data" / "raw")) == intact
    assert (run_dir / "checkpoints" / "prior" / "last.pt").read_bytes() == prior
    err = capsys.readouterr().err
    assert "skip split" in err and "skip train prior" in err


@pytest.mark.slow
def test_weights_trained_on_another_split_are_evaluated_out_of_sample_only_when_asked(tiny_run, tmp_path):
    import shutil

    from dataset.split import split
    from pipeline.config import load_config
    from pipeline.fingerprint import split_key
    from pipeline.training_stages import checkpoint_problems

    run_dir = _copy_run(tiny_run, tmp_path)
    splits = run_dir / "data" / "splits"
    trained_on = split_key(splits)
    shutil.rmtree(splits)  # the same weights, another split of the data (another seed)
    split(run_dir / "data" / "raw", splits, fractions=(0.5, 0.25, 0.25), stride=4, seed=1, progress=False)
    evaluate = dict(horizon=10, split="test", config="smoke", run_dir=run_dir, device="cpu")
    with pytest.raises(ValueError, match="trained on another split of the data"):
        evaluation_stages.evaluate_command(overrides=TINY, **evaluate)
    with pytest.raises(ValueError, match="prior.hidden: 16 in the config"):  # another model: refused all the same
        evaluation_stages.evaluate_command(overrides=[*TINY, "prior.hidden=16"], out_of_sample=True, **evaluate)
    md = evaluation_stages.evaluate_command(overrides=TINY, out_of_sample=True, **evaluate)
    results = json.loads((run_dir / "results" / "evaluation_test.json").read_text())
    assert results["out_of_sample"] is True
    data = results["data"]
    assert data["evaluated_on"]["split"] == split_key(splits) != trained_on and data["evaluated_on"]["split_seed"] == 1
    assert {kind: t["split"] for kind, t in data["trained_on"].items()} == dict.fromkeys(("ddpm", "prior", "residual"),
                                                                                        trained_on)
    assert "Out-of-sample evaluation" in md.read_text() and trained_on[:12] in md.read_text()
    row = results["methods"]["GNN-Only"]
    assert len(row["per_episode"]["global_mse"]["10"]) == results["episodes"] == len(results["episode_tasks"])
    report = evaluation_stages.report_command("smoke", TINY, run_dir, "cpu")  # its figures roll the same weights out
    assert "**Out-of-sample evaluation**" in report.read_text()
    # Training and `mpd run` still refuse the weights for this data.
    cfg = load_config("smoke", [*TINY, "split.seed=1"])
    assert any("trained on another split" in p for p in checkpoint_problems(run_dir, "prior", cfg))
    with pytest.raises(ValueError, match="stage 'train prior': .*trained on another split"):
        run_all("smoke", [*TINY, "split.seed=1"], run_dir, "cpu")
