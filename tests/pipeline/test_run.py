"""`run_all`: stage skipping, downstream re-runs, loud failure on a missing artifact, and a tiny end-to-end run."""

import json
import time

import pytest

import pipeline.run as run_module
from pipeline.run import Stage, run_all

TINY = [
    "template.nx=5", "template.ny=5", "sim.max_strain=5.0", "sim.episode_frames=18",
    "generate.episodes=9", "generate.batch=9", "generate.shard_size=9",
    *[f"train_{k}.{f}" for k in ("prior", "residual", "ddpm")
      for f in ("steps=2", "batch_size=4", "warmup_steps=0", "val_every=0", "ckpt_every=0", "log_every=1")],
    "train_residual.scale_fit_batches=1",
    "eval.max_episodes=3", "eval.sweep_max_episodes=3", "eval.batch_size=3", "eval.horizons=[5, 10]",
    "eval.sweep_horizon=5", "eval.gammas=[0.0, 1.0]", "eval.lambdas=[0.0, 0.5]", "eval.residual_steps=2",
    "eval.ddpm_steps=2", "eval.snapshots=2",
]


def fake_stages(tmp_path, calls, broken=None):
    def make(name):
        artifact = tmp_path / f"{name}.done"

        def run():
            calls.append(name)
            if name != broken:
                artifact.write_text(name)

        return Stage(name, artifact.is_file, run, artifact)

    return [make(n) for n in ("generate", "split", "train prior", "sweep", "evaluate", "report")]


def test_stages_skip_when_done_and_rerun_downstream(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(run_module, "pipeline_stages", lambda ctx: fake_stages(tmp_path, calls))
    run_all("smoke", [], tmp_path / "run", None)
    assert calls == ["generate", "split", "train prior", "sweep", "evaluate", "report"]
    calls.clear()
    run_all("smoke", [], tmp_path / "run", None)
    assert calls == []
    (tmp_path / "train prior.done").unlink()
    run_all("smoke", [], tmp_path / "run", None)
    assert calls == ["train prior", "sweep", "evaluate", "report"]  # later artifacts are stale once it re-ran


def test_a_stage_without_its_artifact_fails_loudly(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(run_module, "pipeline_stages", lambda ctx: fake_stages(tmp_path, calls, broken="sweep"))
    with pytest.raises(RuntimeError, match="stage 'sweep' finished without its artifact"):
        run_all("smoke", [], tmp_path / "run", None)
    assert calls == ["generate", "split", "train prior", "sweep"]


@pytest.mark.slow
def test_run_all_end_to_end_on_a_tiny_config(tmp_path):
    run_dir = tmp_path / "run"
    report = run_all("smoke", TINY, run_dir, "cpu")
    assert report == run_dir / "results" / "report.md" and report.is_file()
    results = json.loads((run_dir / "results" / "evaluation_test.json").read_text())
    assert set(results["methods"]) == {"DiT-DDPM", "GNN-Only", "MeshPriorDiT-Balanced", "MeshPriorDiT-MinMSE"}
    assert results["seed"] == 0 and results["config"]["template"]["nx"] == 5
    sweep = json.loads((run_dir / "results" / "sweep.json").read_text())
    assert sweep["split"] == "val" and len(sweep["global_mse"]) == 2
    # Evaluation uses the sweep's operating points.
    assert results["operating_points"]["balanced"]["gamma"] == sweep["selected"]["balanced"]["gamma"]
    for name in ("fig2_rollouts.png", "fig3_per_step_mse.png", "fig5_sweep_heatmaps.png"):
        assert (run_dir / "results" / "figures" / name).is_file()
    # A second run finds every artifact and does nothing.
    stamp = report.stat().st_mtime_ns
    t0 = time.perf_counter()
    run_all("smoke", TINY, run_dir, "cpu")
    assert report.stat().st_mtime_ns == stamp and time.perf_counter() - t0 < 20
