"""The report from evaluation and sweep JSON: files exist, links resolve, the table parses back to the numbers."""

import dataclasses
import re

import numpy as np
import pytest
import torch

from clothsim.fileio import write_json_atomic
from clothsim.render import boundary_edges
from pipeline.config import ExperimentConfig
from pipeline.context import RunContext
from pipeline.evaluate import improvements, write_results
from pipeline.report import build_report
from pipeline.sweep import BALANCED_RULE, select_operating_points

TASKS = ["corner-to-side-fold", "diagonal-fold", "vertical-lift"]


def fake_metrics(scale, rng):
    per_step = scale * (1 + np.arange(15)) * (1 + 0.1 * rng.random(15))
    node = lambda n: {"episodes": n, "global_mse": {str(h): float(per_step[:h].mean()) for h in (5, 15)},  # noqa: E731
                      "edge_mse": {str(h): float(10 * per_step[:h].mean()) for h in (5, 15)},
                      "per_step_mse": per_step.tolist(), "per_step_edge_mse": (10 * per_step).tolist()}
    return {"overall": node(6), "per_task": {t: node(2) for t in TASKS}}


@pytest.fixture()
def run(tmp_path):
    rng = np.random.default_rng(0)
    methods = {label: {"model": model, "gamma": g, "lambda": lam, "metrics": fake_metrics(s, rng)}
               for label, model, g, lam, s in (("DiT-DDPM", "ddpm", None, None, 4e-5),
                                               ("GNN-Only", "gnn", 0.0, 0.0, 2e-5),
                                               ("MeshPriorDiT-Balanced", "meshpriordit", 0.5, 0.8, 1.2e-5),
                                               ("MeshPriorDiT-MinMSE", "meshpriordit", 1.0, 0.8, 1e-5))}
    gammas, lambdas = [0.0, 0.5, 1.0], [0.0, 0.5]
    g, e = rng.random((3, 2)) * 1e-5, rng.random((3, 2)) * 1e-3
    selected = select_operating_points(g, e, gammas, lambdas)
    cfg = ExperimentConfig(name="unit")
    ctx = RunContext(cfg, tmp_path, torch.device("cpu"))
    results = {"split": "test", "horizons": [5, 15], "episodes": 6, "episode_ids": list(range(6)), "start_frame": 0,
               "residual_steps": 4, "ddpm_steps": 10, "task_names": TASKS,
               "definitions": {"global_mse": "GLOBAL-DEF", "edge_mse": "EDGE-DEF"},
               "operating_points": {"source": "sweep.json", "balanced": {"gamma": 0.5, "lambda": 0.8},
                                    "minmse": {"gamma": 1.0, "lambda": 0.8}},
               "methods": methods, "relative_improvements": improvements(methods, [5, 15]), **ctx.provenance()}
    write_results(ctx.results_dir, results)
    write_json_atomic(ctx.results_dir / "sweep.json", {
        "split": "val", "horizon": 15, "gammas": gammas, "lambdas": lambdas, "global_mse": g.tolist(),
        "edge_mse": e.tolist(), "selected": selected, "balanced_rule": BALANCED_RULE.format(w=0.5, split="val", h=15)})
    return ctx, methods


def parse_first_table(text: str) -> dict[str, list[float]]:
    block = text[text.index("| Method |"):]
    rows = {}
    for line in block.splitlines()[2:]:
        if not line.startswith("| "):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows[cells[0]] = [float(c.strip("*_")) for c in cells[1:]]
    return rows


def test_report_files_exist_and_table_parses(run):
    ctx, methods = run
    path = build_report(ctx, with_rollouts=False)
    text = path.read_text()
    assert path == ctx.results_dir / "report.md"
    for link in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text):
        assert (ctx.results_dir / link).is_file(), link
    assert (ctx.results_dir / "figures" / "fig3_per_step_mse.png").is_file()
    assert (ctx.results_dir / "figures" / "fig5_sweep_heatmaps.png").is_file()
    table = parse_first_table(text)
    assert list(table) == ["DiT-DDPM", "GNN-Only", "MeshPriorDiT-Balanced", "MeshPriorDiT-MinMSE"]
    for label, values in table.items():
        m = methods[label]["metrics"]["overall"]
        assert values[0] == pytest.approx(m["global_mse"]["5"] / 1e-5, abs=5e-4)
        assert values[1] == pytest.approx(m["global_mse"]["15"] / 1e-5, abs=5e-4)
        assert values[2] == pytest.approx(m["edge_mse"]["15"] / 1e-3, abs=5e-4)
    assert "GLOBAL-DEF" in text and "Balanced = argmin" in text and "seed 0" in text
    for task in TASKS:
        assert f"### {task} (2 episodes)" in text


def test_report_without_evaluation_is_a_clear_error(tmp_path):
    ctx = RunContext(ExperimentConfig(), tmp_path, torch.device("cpu"))
    with pytest.raises(FileNotFoundError, match="mpd evaluate"):
        build_report(ctx)


def test_report_never_falls_back_to_another_split(run):
    ctx, _ = run  # only evaluation_test.json exists
    val_ctx = RunContext(ExperimentConfig(name="unit", eval=dataclasses.replace(ctx.cfg.eval, split="val")),
                         ctx.run_dir, torch.device("cpu"))
    with pytest.raises(FileNotFoundError, match=r"for the val split .* found only test"):
        build_report(val_ctx, with_rollouts=False)
    assert not (ctx.results_dir / "report.md").exists()


def test_boundary_edges_of_a_square():
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    assert boundary_edges(faces).tolist() == [[0, 1], [0, 3], [1, 2], [2, 3]]


def test_ranking_marks_ties_honestly():
    from pipeline.evaluate import _ranked

    # three rows tied for the best: all bold, and the next value is not "second best"
    assert _ranked([1.0, 1.0, 1.0, 2.0], 3) == ["**1.000**", "**1.000**", "**1.000**", "2.000"]
    # one best, two tied seconds
    assert _ranked([3.0, 2.0, 1.0, 2.0], 3) == ["3.000", "_2.000_", "**1.000**", "_2.000_"]
    assert _ranked([1.0, 1.0], 3) == ["1.000", "1.000"]  # nothing to rank


def _records(val_losses, minutes):
    records = []
    for i, (v, m) in enumerate(zip(val_losses, minutes, strict=True)):
        step = 100 * (i + 1)
        records.append({"step": step, "loss": v * 1.1, "grad_norm": 1.0, "lr": 1e-3, "samples_per_s": 10.0,
                        "train_s": 60 * m})
        records.append({"step": step, "train_s": 60 * m, "val_loss": v, "val_loss_ema": v,
                        "val_step_rmse_m_ema": 1e-3 * v, "val_hold_step_rmse_m_ema": 8e-3, "val_cv_step_rmse_m_ema": 4e-3,
                        "probe_rollout15_mse": 2e-5 * v, "probe_hold_rollout15_mse": 3e-4})
    return records


def _learning_files(ctx, kind, val_losses, minutes, origin=None):
    """A metrics.jsonl and last.pt as the trainer writes them (train records, validations with the probe)."""
    import json

    d = ctx.run_dir / "checkpoints" / kind
    d.mkdir(parents=True)
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in _records(val_losses, minutes)))
    torch.save({"kind": kind, "step": 100 * len(val_losses), "scheduled_steps": 100 * len(val_losses),
                "finished": True, "train_seconds": 60 * minutes[-1], "train_config": {"batch_size": 64},
                "init_from": None if origin is None else origin["path"], "origin": origin}, d / "last.pt")


def test_report_states_targets_learning_and_unselected_residual(run):
    ctx, methods = run
    rng = np.random.default_rng(1)
    evaluation = __import__("json").loads((ctx.results_dir / "evaluation_test.json").read_text())
    evaluation["methods"]["Hold-still"] = {"model": "hold", "gamma": None, "lambda": None,
                                           "metrics": fake_metrics(3e-5, rng)}
    evaluation["methods"]["Constant-velocity"] = {"model": "cv", "gamma": None, "lambda": None,
                                                  "metrics": fake_metrics(5e-5, rng)}
    evaluation["operating_points"]["balanced"] = {"gamma": 0.0, "lambda": 0.0}
    write_json_atomic(ctx.results_dir / "evaluation_test.json", evaluation)
    _learning_files(ctx, "prior", [3.0, 1.0, 0.5, 0.45, 0.44], [1, 2, 3, 4, 5])   # flat at the end
    _learning_files(ctx, "residual", [1.0, 0.8, 0.6, 0.4, 0.2], [1, 2, 3, 4, 5])  # still falling
    text = build_report(ctx, with_rollouts=False).read_text()
    table = parse_first_table(text)
    assert list(table)[-2:] == ["Hold-still", "Constant-velocity"]
    assert "**The sweep did not select the residual for Balanced** (gamma = 0)" in text
    # GNN-Only (2e-5 per step) is below Hold-still (3e-5) but not 0.3 x it; the plateau rows say which is flat.
    assert "| GNN-Only below Hold-still at every horizon on every task | met |" in text
    assert "| GNN-Only <= 0.3 x Hold-still at 15 steps | **not met** |" in text
    assert "| GNN-Only (mesh prior): validation loss flat over the last fifth | met |" in text
    assert "| Residual DiT: validation loss flat over the last fifth | **not met** | -50.0 % from step 400" in text
    assert "still falling" in text and "## Learning" in text and "0.44 mm, against 8.00 mm for Hold-still" in text
    assert (ctx.results_dir / "figures" / "learning_curves.png").is_file()
    assert (ctx.results_dir / "figures" / "prior_step_error.png").is_file()
    assert '"balanced_gamma": 0.0' in text  # the config dump shows the operating point used, not the fallback
    for link in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text):
        assert (ctx.results_dir / link).is_file(), link


def test_a_warm_started_model_counts_its_origins_training_and_says_so(run):
    """The prior continued from published weights (5 validations, 3 minutes, itself a continuation of 200 steps and
    2 minutes): its minutes add up, the note says where it started, the plateau reads the continuation's curve."""
    from pipeline.learning import read_curves, summary, with_origin

    ctx, _ = run
    origin = {"path": "results/unit/checkpoints/prior.pt", "sha256": "ab" * 32, "step": 500, "train_seconds": 180.0,
              "total_steps": 700, "total_train_seconds": 300.0, "other_data": [],
              "curve": _records([3.0, 2.0, 1.5, 1.2, 1.0], [1, 1.5, 2, 2.5, 3]),
              "origin": {"path": "runs/unit/checkpoints/prior-warm-start/last.pt", "step": 200,
                         "train_seconds": 120.0, "total_steps": 200, "total_train_seconds": 120.0, "origin": None}}
    _learning_files(ctx, "prior", [0.9, 0.8, 0.7, 0.6, 0.5], [1, 2, 3, 4, 5], origin=origin)
    curves = read_curves(ctx.run_dir, "prior")
    s = summary(curves)
    assert s["train_minutes"] == pytest.approx(5 + 5) and s["own_train_minutes"] == pytest.approx(5)
    assert s["warm_start"]["steps"] == 700 and s["plateau"]["to_step"] == 500  # its own steps
    joined = with_origin(curves)
    assert [r["step"] for r in joined.val] == [300, 400, 500, 600, 700, 800, 900, 1000, 1100, 1200]
    assert joined.val[5]["train_s"] == pytest.approx(300 + 60) and joined.val[4]["val_loss"] == 1.0
    text = build_report(ctx, with_rollouts=False).read_text()
    assert "| GNN-Only (mesh prior) | 700 + 500 (500) | 64 | 10.0 |" in text
    assert ("warm-started from `results/unit/checkpoints/prior.pt` (itself warm-started from "
            "`runs/unit/checkpoints/prior-warm-start/last.pt`) (sha256 abababababab..., 700 steps, 5.0 training "
            "minutes), then 500 steps, "
            "5.0 minutes (10.0 training minutes in all)") in text
    assert "measured on the continuation's own curve (its steps 400 to 500)" in text
    assert "from step 400 to 500 of the continuation after its warm start" in text
    assert (ctx.results_dir / "figures" / "learning_curves.png").is_file()
