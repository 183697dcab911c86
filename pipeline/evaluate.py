"""Evaluation: batched autoregressive rollouts of every trained model, scored overall and per task (Table 1).

Writes `<run>/results/evaluation_<split>.json` (unrounded metrics, per-step curves, operating points, config, seed)
and `<run>/results/table1_<split>.md` at the config's longest horizon, `..._<split>_h<H>.*` at any other (so an
evaluation at another horizon never replaces the one the report reads). MeshPriorDiT is evaluated at the Balanced and MinMSE operating points chosen by
the validation sweep (`results/sweep.json`) when one exists, else at the config's defaults (recorded as such).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from clothsim.fileio import read_json, write_json_atomic, write_text_atomic
from dataset.progress import episode_progress
from pipeline.evaluation_config import EvalConfig
from pipeline.metrics import EDGE_UNIT, GLOBAL_UNIT, MetricAccumulator, relative_improvement
from pipeline.rollout import Predictor, episode_chunks, rollout_episodes

METRIC_DEFINITIONS = {
    "global_mse": "h-step Global MSE = mean over rollout steps 1..h of the per-step MSE, the per-step MSE being the "
                  "mean over all vertices and coordinates of the squared position error (m^2), then averaged over "
                  "episodes; reported in units of 1e-5.",
    "edge_mse": "h-step Edge-strain MSE = mean over material edges and steps 1..h of the squared difference between "
                "predicted and ground-truth strain (|q_i - q_j| - |u_i - u_j|) / |u_i - u_j|, then averaged over "
                "episodes; reported in units of 1e-3.",
}
# Table 1 order; keys of `methods` in the results JSON.
METHOD_ORDER = ("DiT-DDPM", "GNN-Only", "MeshPriorDiT-Balanced", "MeshPriorDiT-MinMSE", "Hold-still",
                "Constant-velocity", "Oracle")
# Rows that need no trained model: the floors every learned row is read against (pipeline.predictors).
BASELINE_SPECS = (("Hold-still", "hold"), ("Constant-velocity", "cv"))


@dataclass(frozen=True)
class MethodSpec:
    """One row of the table: a CLI model name and, for meshpriordit, its operating point."""

    label: str
    model: str
    gamma: float | None = None
    lam: float | None = None


# ------------------------------------------------------------------------------------------------
#                                      Scoring rollouts
# ------------------------------------------------------------------------------------------------

def score_predictor(predictor: Predictor, episodes: dict[str, torch.Tensor], edges: torch.Tensor,
                    rest_lengths: torch.Tensor, horizon: int, horizons: Sequence[int], task_names: Sequence[str],
                    batch_size: int, start_frame: int = 0, seed: int = 0, progress: bool = False,
                    description: str = "rollout") -> dict:
    """Roll every episode out `horizon` steps in batches and summarise the errors (metrics.summarize layout)."""
    acc = MetricAccumulator(edges, rest_lengths)
    num = episodes["positions"].shape[0]
    with episode_progress(description, total=num, enabled=progress) as advance:
        for i, rows in enumerate(episode_chunks(num, batch_size)):
            # Sampling noise depends on (seed, chunk) only: every method and grid point sees the same draws.
            torch.manual_seed(seed * 1_000_003 + i)
            pred, target = rollout_episodes(predictor, episodes, horizon, start_frame, rows)
            acc.add(pred, target, episodes["task"][rows])
            advance(rows.stop - rows.start)
    return acc.summary(horizons, task_names)


def evaluate_methods(predictors: dict[str, Predictor], episodes: dict[str, torch.Tensor], graph,
                     horizons: Sequence[int], task_names: Sequence[str], batch_size: int, start_frame: int = 0,
                     seed: int = 0, progress: bool = True, log_path: Path | None = None) -> dict[str, dict]:
    """Score every predictor on the same episodes at the longest horizon; returns label -> summary.

    `graph` is the template's MeshGraph: its material edges and rest lengths |u_i - u_j| define edge strain."""
    device = episodes["positions"].device
    edges, rest = graph.mesh_edges.to(device), graph.rest_lengths.to(device)
    out = {}
    for label, predictor in predictors.items():
        t0 = time.perf_counter()
        out[label] = score_predictor(predictor, episodes, edges, rest, max(horizons), horizons, task_names,
                                     batch_size, start_frame, seed, progress, label)
        if log_path is not None:
            append_jsonl(log_path, {"method": label, "seconds": time.perf_counter() - t0,
                                    "episodes": out[label]["overall"]["episodes"],
                                    "global_mse": out[label]["overall"]["global_mse"],
                                    "edge_mse": out[label]["overall"]["edge_mse"]})
    return out


def append_jsonl(path: Path, record: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as fh:
        fh.write(json.dumps({"time": time.time(), **record}) + "\n")


# ------------------------------------------------------------------------------------------------
#                                      Operating points and improvements
# ------------------------------------------------------------------------------------------------

def operating_points(results_dir: Path, eval_cfg: EvalConfig) -> dict:
    """Balanced / MinMSE (gamma, lambda): from the validation sweep if it exists, else the config's defaults."""
    sweep_path = Path(results_dir) / "sweep.json"
    if sweep_path.is_file():
        sweep = read_json(sweep_path, "gamma-lambda sweep")
        sel = sweep["selected"]
        return {"source": str(sweep_path.name), "sweep_split": sweep.get("split"),
                "balanced": {"gamma": sel["balanced"]["gamma"], "lambda": sel["balanced"]["lambda"]},
                "minmse": {"gamma": sel["minmse"]["gamma"], "lambda": sel["minmse"]["lambda"]}}
    return {"source": "config defaults (no sweep run)", "sweep_split": None,
            "balanced": {"gamma": eval_cfg.balanced_gamma, "lambda": eval_cfg.balanced_lambda},
            "minmse": {"gamma": eval_cfg.minmse_gamma, "lambda": eval_cfg.minmse_lambda}}


def method_specs(kinds: set[str], points: dict) -> list[MethodSpec]:
    """The table rows the trained checkpoints allow, in Table 1 order, then the Hold-still and Constant-velocity
    baselines (always; at least one trained model is required)."""
    specs = []
    if "ddpm" in kinds:
        specs.append(MethodSpec("DiT-DDPM", "ddpm"))
    if "prior" in kinds:
        specs.append(MethodSpec("GNN-Only", "gnn", 0.0, 0.0))
        if "residual" in kinds:
            for label, key in (("MeshPriorDiT-Balanced", "balanced"), ("MeshPriorDiT-MinMSE", "minmse")):
                specs.append(MethodSpec(label, "meshpriordit", points[key]["gamma"], points[key]["lambda"]))
    if not specs:
        raise FileNotFoundError("no trained model found (checkpoints/{prior,residual,ddpm}/last.pt); "
                                "run `mpd train prior` first")
    return specs + [MethodSpec(label, model) for label, model in BASELINE_SPECS]


def improvements(methods: dict[str, dict], horizons: Sequence[int]) -> dict:
    """Percent Global/Edge reductions of each MeshPriorDiT row over each baseline, overall and per task."""
    out = {}
    for ours in ("MeshPriorDiT-Balanced", "MeshPriorDiT-MinMSE"):
        for base in ("GNN-Only", "DiT-DDPM"):
            if ours not in methods or base not in methods:
                continue
            a, b = methods[ours]["metrics"], methods[base]["metrics"]
            groups = {"overall": (a["overall"], b["overall"])}
            groups.update({t: (a["per_task"][t], b["per_task"][t]) for t in a["per_task"] if t in b["per_task"]})
            out[f"{ours} vs {base}"] = {
                g: {m: {str(h): relative_improvement(x[m][str(h)], y[m][str(h)]) for h in horizons}
                    for m in ("global_mse", "edge_mse")}
                for g, (x, y) in groups.items()
            }
    return out


# ------------------------------------------------------------------------------------------------
#                                      Tables
# ------------------------------------------------------------------------------------------------

def _ranked(values: list[float], decimals: int) -> list[str]:
    """Format a column: the best value in bold, the second best in italics, compared as printed. Tied values share
    their mark, and a tie for the best leaves no second best (the next value is third, not second)."""
    texts = [f"{v:.{decimals}f}" if math.isfinite(v) else "nan" for v in values]
    rounded = [round(v, decimals) if math.isfinite(v) else None for v in values]
    distinct = sorted({r for r in rounded if r is not None})
    if len(distinct) < 2:
        return texts
    best_count = rounded.count(distinct[0])
    for i, r in enumerate(rounded):
        if r == distinct[0]:
            texts[i] = f"**{texts[i]}**"
        elif r == distinct[1] and best_count == 1 and len(values) > 2:
            texts[i] = f"_{texts[i]}_"
    return texts


RANK_LEGEND = ("best in bold, second best in italics, compared as printed; tied values share the mark and a tie for "
               "the best leaves no second best")


def format_table(methods: dict[str, dict], horizons: Sequence[int], group: str = "overall", decimals: int = 3) -> str:
    """Table 1: h-step Global MSE (1e-5) for each horizon and the longest-horizon Edge-strain MSE (1e-3)."""
    labels = [m for m in METHOD_ORDER if m in methods and m != "Oracle"]
    labels = [m for m in labels if group == "overall" or group in methods[m]["metrics"]["per_task"]]
    h_max = max(horizons)
    header = [f"{h}-step Global" for h in horizons] + [f"{h_max}-step Edge"]
    columns = []
    for h in horizons:
        columns.append([_metric(methods[m], group, "global_mse", h) / GLOBAL_UNIT for m in labels])
    columns.append([_metric(methods[m], group, "edge_mse", h_max) / EDGE_UNIT for m in labels])
    cells = [_ranked(col, decimals) for col in columns]
    lines = ["| Method | " + " | ".join(header) + " |", "|---|" + "---:|" * len(header)]
    for i, label in enumerate(labels):
        lines.append(f"| {label} | " + " | ".join(col[i] for col in cells) + " |")
    return "\n".join(lines) + "\n"


def _metric(method: dict, group: str, name: str, h: int) -> float:
    metrics = method["metrics"]
    node = metrics["overall"] if group == "overall" else metrics["per_task"][group]
    return float(node[name][str(h)])


def format_improvements(improv: dict, horizons: Sequence[int]) -> str:
    if not improv:
        return "_No MeshPriorDiT/baseline pair was evaluated._\n"
    header = [f"{h}-step Global" for h in horizons] + [f"{max(horizons)}-step Edge"]
    lines = ["| Comparison | " + " | ".join(header) + " |", "|---|" + "---:|" * len(header)]
    for name, groups in improv.items():
        ov = groups["overall"]
        vals = [ov["global_mse"][str(h)] for h in horizons] + [ov["edge_mse"][str(max(horizons))]]
        lines.append(f"| {name} | " + " | ".join(f"{v:.2f}%" for v in vals) + " |")
    return "\n".join(lines) + "\n"


def table_markdown(results: dict) -> str:
    horizons = results["horizons"]
    parts = [f"# Table 1 ({results['split']} split, {results['episodes']} episodes)\n",
             f"Global MSE in units of 1e-5, Edge-strain MSE in units of 1e-3; lower is better; {RANK_LEGEND}.\n",
             format_table(results["methods"], horizons)]
    for task in results["task_names"]:
        if any(task in m["metrics"]["per_task"] for m in results["methods"].values()):
            parts += [f"\n## {task}\n", format_table(results["methods"], horizons, group=task)]
    parts += ["\n## Relative reduction (from unrounded values; positive = lower error)\n",
              format_improvements(results["relative_improvements"], horizons)]
    return "\n".join(parts)


def result_paths(results_dir: Path, split: str, horizon: int, default_horizon: int | None = None) -> tuple[Path, Path]:
    """(JSON, markdown) of an evaluation of `split` up to `horizon`: named by split alone at `default_horizon` (the
    config's longest, what `mpd run` and the report use), by split and horizon otherwise."""
    tag = split if default_horizon is None or horizon == default_horizon else f"{split}_h{horizon}"
    return Path(results_dir) / f"evaluation_{tag}.json", Path(results_dir) / f"table1_{tag}.md"


def write_results(results_dir: Path, results: dict, default_horizon: int | None = None) -> tuple[Path, Path]:
    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    json_path, md_path = result_paths(results_dir, results["split"], max(results["horizons"]), default_horizon)
    write_json_atomic(json_path, results)
    write_text_atomic(md_path, table_markdown(results))
    return json_path, md_path
