"""Evaluation tables and JSON: every method scored on the same episodes, per-task tables, improvements."""

import json

import numpy as np
import pytest
import torch

from clothsim.template import grid_template
from dataset.windows import K_HIST
from models.graph import MeshGraph
from pipeline.evaluate import (
    evaluate_methods,
    format_table,
    improvements,
    method_specs,
    operating_points,
    table_markdown,
    write_results,
)
from pipeline.evaluation_config import EvalConfig
from pipeline.predictors import OraclePredictor

TASKS = ("corner-to-side-fold", "diagonal-fold", "vertical-lift")


class NoisyOracle:
    """Ground truth plus a fixed offset on free vertices: a predictor with a known, exact error."""

    def __init__(self, episodes, offset):
        self.oracle, self.offset = OraclePredictor(episodes), offset

    def predict(self, batch):
        out = self.oracle.predict(batch)
        free = (~batch["grasp_mask"])[:, None, :, None]
        return torch.where(free, out + self.offset, out)


def make_run(E=6, T=K_HIST + 10):
    graph = MeshGraph.from_template(grid_template(4, 4, spacing=0.02))
    g = torch.Generator().manual_seed(0)
    positions = graph.rest_positions + 0.01 * torch.randn(E, T, 16, 3, generator=g)
    mask = torch.zeros(E, 16, dtype=torch.bool)
    mask[:, 3] = True
    episodes = {"positions": positions, "actions": positions[:, 1:, 3] - positions[:, :-1, 3], "grasp_mask": mask,
                "task": torch.tensor([0, 1, 2, 0, 1, 2]), "episode": torch.arange(E) + 100}
    return graph, episodes


def test_evaluate_methods_exact_errors_and_ranking():
    graph, episodes = make_run()
    preds = {"GNN-Only": NoisyOracle(episodes, 0.002), "MeshPriorDiT-Balanced": NoisyOracle(episodes, 0.001),
             "DiT-DDPM": NoisyOracle(episodes, 0.004), "Oracle": OraclePredictor(episodes)}
    scores = evaluate_methods(preds, episodes, graph, (5, 10), TASKS, batch_size=4, progress=False)
    # A uniform offset d on 15 of 16 vertices: per-step MSE = 15/16 * d^2 (all three coordinates shifted by d).
    assert scores["GNN-Only"]["overall"]["global_mse"]["10"] == pytest.approx(15 / 16 * 0.002 ** 2, rel=1e-9)
    assert scores["Oracle"]["overall"]["global_mse"]["10"] == 0.0
    methods = {k: {"model": k, "gamma": None, "lambda": None, "metrics": v} for k, v in scores.items()}
    table = format_table(methods, (5, 10))
    rows = [line for line in table.splitlines() if line.startswith("| ") and not line.startswith("| Method")]
    assert [r.split("|")[1].strip() for r in rows] == ["DiT-DDPM", "GNN-Only", "MeshPriorDiT-Balanced"]
    balanced = rows[2].split("|")
    assert balanced[2].strip().startswith("**")          # best 5-step Global in bold
    assert rows[1].split("|")[2].strip().startswith("_")  # second best in italics
    assert float(balanced[2].strip("* ")) == pytest.approx(15 / 16 * 0.001 ** 2 / 1e-5, abs=1e-3)


def test_improvements_use_unrounded_values():
    metrics = lambda g: {"overall": {"global_mse": {"5": g}, "edge_mse": {"5": 2 * g}}, "per_task": {}}  # noqa: E731
    methods = {"GNN-Only": {"metrics": metrics(3.0004e-5)}, "MeshPriorDiT-MinMSE": {"metrics": metrics(1.0001e-5)}}
    rel = improvements(methods, (5,))["MeshPriorDiT-MinMSE vs GNN-Only"]["overall"]
    assert rel["global_mse"]["5"] == pytest.approx(100 * (3.0004 - 1.0001) / 3.0004)
    assert rel["edge_mse"]["5"] == pytest.approx(100 * (3.0004 - 1.0001) / 3.0004)


def test_method_specs_follow_trained_checkpoints_and_operating_points(tmp_path):
    points = operating_points(tmp_path, EvalConfig())
    assert points["source"].startswith("config defaults")
    assert points["balanced"] == {"gamma": 0.5, "lambda": 0.8}
    (tmp_path / "sweep.json").write_text(json.dumps({"split": "val", "selected": {
        "balanced": {"gamma": 0.25, "lambda": 0.6}, "minmse": {"gamma": 1.0, "lambda": 0.4}}}))
    points = operating_points(tmp_path, EvalConfig())
    assert points["source"] == "sweep.json" and points["minmse"] == {"gamma": 1.0, "lambda": 0.4}
    labels = [s.label for s in method_specs({"prior", "residual", "ddpm"}, points)]
    assert labels == ["DiT-DDPM", "GNN-Only", "MeshPriorDiT-Balanced", "MeshPriorDiT-MinMSE", "Hold-still",
                      "Constant-velocity"]
    bal = method_specs({"prior", "residual"}, points)[1]
    assert (bal.model, bal.gamma, bal.lam) == ("meshpriordit", 0.25, 0.6)
    assert [s.label for s in method_specs({"prior"}, points)] == ["GNN-Only", "Hold-still", "Constant-velocity"]
    assert [s.model for s in method_specs({"prior"}, points)][1:] == ["hold", "cv"]
    with pytest.raises(FileNotFoundError, match="no trained model"):
        method_specs(set(), points)


def test_write_results_json_and_markdown(tmp_path):
    graph, episodes = make_run()
    scores = evaluate_methods({"GNN-Only": NoisyOracle(episodes, 0.002), "DiT-DDPM": NoisyOracle(episodes, 0.003)},
                              episodes, graph, (5, 10), TASKS, batch_size=6, progress=False)
    methods = {k: {"model": k, "gamma": None, "lambda": None, "metrics": v} for k, v in scores.items()}
    results = {"split": "test", "horizons": [5, 10], "episodes": 6, "task_names": list(TASKS), "methods": methods,
               "relative_improvements": improvements(methods, (5, 10)), "seed": 0, "config": {"name": "x"}}
    json_path, md_path = write_results(tmp_path, results)
    assert json.loads(json_path.read_text())["methods"]["GNN-Only"]["metrics"]["overall"]["episodes"] == 6
    text = md_path.read_text()
    assert text == table_markdown(results)
    for task in TASKS:
        assert f"## {task}" in text
    per_task = np.mean([scores["GNN-Only"]["per_task"][t]["global_mse"]["10"] for t in TASKS])
    assert per_task == pytest.approx(scores["GNN-Only"]["overall"]["global_mse"]["10"])  # 2 episodes per task
