"""Evaluation tables and JSON: every method scored on the same episodes, per-task tables, improvements."""

import json

import numpy as np
import pytest
import torch

from clothsim.template import grid_template
from dataset.windows import K_HIST
from models.graph import MeshGraph
from pipeline.evaluate import (
    MethodSpec,
    evaluate_methods,
    format_table,
    improvements,
    method_rows,
    method_specs,
    operating_points,
    rollout_errors,
    table_markdown,
    write_results,
)
from pipeline.evaluate import sampling_seeds as seeds_for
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


class SampledOracle(NoisyOracle):
    """Ground truth plus noise drawn from torch's generator: a generative row, whose error depends on the seed."""

    def predict(self, batch):
        out = self.oracle.predict(batch)
        free = (~batch["grasp_mask"])[:, None, :, None]
        return torch.where(free, out + self.offset * torch.randn_like(out), out)


def _rows(graph, episodes, sampling_seeds):
    specs = [MethodSpec("DiT-DDPM", "ddpm"), MethodSpec("GNN-Only", "gnn", 0.0, 0.0),
             MethodSpec("MeshPriorDiT-Balanced", "meshpriordit", 0.5, 0.8),
             MethodSpec("MeshPriorDiT-MinMSE", "meshpriordit", 1.0, 0.8)]
    preds = {"DiT-DDPM": SampledOracle(episodes, 0.004), "GNN-Only": NoisyOracle(episodes, 0.002),
             "MeshPriorDiT-Balanced": SampledOracle(episodes, 0.001),
             "MeshPriorDiT-MinMSE": NoisyOracle(episodes, 0.001)}
    seeds = seeds_for(specs, sampling_seeds)
    errors = rollout_errors(preds, episodes, graph, (5, 10), TASKS, 4, seeds, progress=False)
    return preds, method_rows(specs, errors, seeds, (5, 10), TASKS, bootstrap_seed=0)


def test_per_episode_errors_average_to_the_reported_values_exactly():
    graph, episodes = make_run(E=12, T=K_HIST + 10)
    episodes["task"] = torch.arange(12) % 3
    preds, rows = _rows(graph, episodes, [0])
    # One sampling seed: the rows are the single-seed evaluation's, bit for bit.
    plain = evaluate_methods(preds, episodes, graph, (5, 10), TASKS, batch_size=4, seed=0, progress=False)
    tasks = np.array(rows["episode_tasks"])
    assert list(tasks) == [TASKS[t] for t in episodes["task"].tolist()]
    for label, row in rows["methods"].items():
        assert row["metrics"] == plain[label]
        for m in ("global_mse", "edge_mse"):
            for h in ("5", "10"):
                values = np.array(row["per_episode"][m][h])
                assert np.mean(values) == row["metrics"]["overall"][m][h]
                lo, hi = row["intervals"]["overall"][m][h]
                assert lo <= row["metrics"]["overall"][m][h] <= hi
                for task in TASKS:
                    assert np.mean(values[tasks == task]) == row["metrics"]["per_task"][task][m][h]
    assert rows["methods"]["DiT-DDPM"]["sampling_seeds"] == [0] and "sampling_seeds" not in rows["methods"]["GNN-Only"]
    # Balanced 10x below GNN-Only in MSE on every episode: the reduction's interval excludes zero; Balanced and
    # MinMSE (the same expected error, one of them random) are within noise.
    lo, hi = rows["relative_improvement_intervals"]["MeshPriorDiT-Balanced vs GNN-Only"]["overall"]["global_mse"]["10"]
    assert 0 < lo <= rows["relative_improvements"]["MeshPriorDiT-Balanced vs GNN-Only"]["overall"]["global_mse"]["10"] <= hi
    diff = rows["operating_point_difference"]
    assert diff["first"] == "MeshPriorDiT-Balanced" and diff["overall"]["global_mse"]["10"]["within_noise"]


def test_two_sampling_seeds_report_their_mean_and_spread():
    graph, episodes = make_run(E=12, T=K_HIST + 10)
    episodes["task"] = torch.arange(12) % 3
    _, one = _rows(graph, episodes, [0])
    _, two = _rows(graph, episodes, [0, 1])
    ddpm, gnn = two["methods"]["DiT-DDPM"], two["methods"]["GNN-Only"]
    assert ddpm["sampling_seeds"] == [0, 1] and "per_seed" not in gnn
    assert gnn["metrics"] == one["methods"]["GNN-Only"]["metrics"]  # deterministic rows: rolled out once, unchanged
    assert ddpm["per_seed"]["0"]["overall"] == {k: one["methods"]["DiT-DDPM"]["metrics"]["overall"][k]
                                                for k in ("global_mse", "edge_mse")}
    a, b = (ddpm["per_seed"][s]["overall"]["global_mse"]["10"] for s in ("0", "1"))
    assert a != b
    assert ddpm["metrics"]["overall"]["global_mse"]["10"] == pytest.approx((a + b) / 2, rel=1e-12)
    assert ddpm["seed_spread"]["overall"]["global_mse"]["10"] == pytest.approx(abs(a - b))
    assert np.mean(ddpm["per_episode"]["global_mse"]["10"]) == ddpm["metrics"]["overall"]["global_mse"]["10"]
    results = {"split": "test", "horizons": [5, 10], "episodes": 12, "task_names": list(TASKS), **two}
    text = table_markdown(results)
    assert "## Sampling seeds" in text and "| DiT-DDPM (0, 1) |" in text
    assert "## Within noise" in text and "MeshPriorDiT-Balanced vs GNN-Only, diagonal-fold" in text
    row = next(line for line in text.splitlines() if line.startswith("| GNN-Only |"))
    lo, hi = gnn["intervals"]["overall"]["global_mse"]["5"]
    assert f"[{lo / 1e-5:.3f}, {hi / 1e-5:.3f}]" in row  # "value [lo, hi]"
