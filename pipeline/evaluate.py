"""Evaluation: batched autoregressive rollouts of every trained model, scored overall and per task (Table 1).

Writes `<run>/results/evaluation_<split>.json` (unrounded metrics, per-step curves, operating points, config, seed)
and `<run>/results/table1_<split>.md` at the config's longest horizon, `..._<split>_h<H>.*` at any other (so an
evaluation at another horizon never replaces the one the report reads). MeshPriorDiT is evaluated at the Balanced and MinMSE operating points chosen by
the validation sweep (`results/sweep.json`) when one exists, else at the config's defaults (recorded as such).

Every row keeps its per-episode errors (aligned with `episode_ids` and `episode_tasks`) and the 95 % bootstrap
intervals over episodes of each value (pipeline.bootstrap); each relative reduction has a paired interval, and where
the interval of Balanced - MinMSE includes zero the table says the two are within noise. Generative rows are rolled
out once per `eval.sampling_seeds` seed and report the mean and the spread. The results also say which split each
checkpoint was trained on and which it is evaluated on (`out_of_sample` when they differ: `mpd evaluate
--out-of-sample`).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from clothsim.fileio import read_json, write_json_atomic, write_text_atomic
from dataset.progress import episode_progress
from pipeline.bootstrap import (
    LEVEL,
    METHOD,
    RESAMPLES,
    Resamples,
    difference_interval,
    mean_interval,
    reduction_interval,
    within_noise,
)
from pipeline.evaluation_config import EvalConfig
from pipeline.metrics import (
    EDGE_UNIT,
    GLOBAL_UNIT,
    MetricAccumulator,
    episode_errors,
    relative_improvement,
    summarize,
)
from pipeline.rollout import Predictor, episode_chunks, rollout_episodes

METRIC_DEFINITIONS = {
    "global_mse": "h-step Global MSE = mean over rollout steps 1..h of the per-step MSE, the per-step MSE being the "
                  "mean over all vertices and coordinates of the squared position error (m^2), then averaged over "
                  "episodes; reported in units of 1e-5.",
    "edge_mse": "h-step Edge-strain MSE = mean over material edges and steps 1..h of the squared difference between "
                "predicted and ground-truth strain (|q_i - q_j| - |u_i - u_j|) / |u_i - u_j|, then averaged over "
                "episodes; reported in units of 1e-3.",
    "per_episode": "methods.<row>.per_episode.<metric>.<h>: the row's h-step error of each evaluated episode, in the "
                   "order of episode_ids / episode_tasks (averaged over the row's sampling seeds); their mean (numpy) "
                   "over a group's episodes is the group's value.",
    "intervals": "methods.<row>.intervals and relative_improvement_intervals: 95 % percentile bootstrap intervals "
                 "[lo, hi] over episodes (see `bootstrap`); a reduction's interval is paired over the same episodes.",
    "seed_spread": "methods.<row>.seed_spread: max - min over the row's sampling seeds of each value (per_seed).",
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

def score_arrays(predictor: Predictor, episodes: dict[str, torch.Tensor], edges: torch.Tensor,
                 rest_lengths: torch.Tensor, horizon: int, batch_size: int, start_frame: int = 0, seed: int = 0,
                 progress: bool = False, description: str = "rollout") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Roll every episode out `horizon` steps in batches: (E, T) per-step MSE, (E, T) edge-strain MSE, (E,) tasks."""
    acc = MetricAccumulator(edges, rest_lengths)
    num = episodes["positions"].shape[0]
    with episode_progress(description, total=num, enabled=progress) as advance:
        for i, rows in enumerate(episode_chunks(num, batch_size)):
            # Sampling noise depends on (seed, chunk) only: every method and grid point sees the same draws.
            torch.manual_seed(seed * 1_000_003 + i)
            pred, target = rollout_episodes(predictor, episodes, horizon, start_frame, rows)
            acc.add(pred, target, episodes["task"][rows])
            advance(rows.stop - rows.start)
    return acc.arrays()


def score_predictor(predictor: Predictor, episodes: dict[str, torch.Tensor], edges: torch.Tensor,
                    rest_lengths: torch.Tensor, horizon: int, horizons: Sequence[int], task_names: Sequence[str],
                    batch_size: int, start_frame: int = 0, seed: int = 0, progress: bool = False,
                    description: str = "rollout") -> dict:
    """Roll every episode out `horizon` steps in batches and summarise the errors (metrics.summarize layout)."""
    arrays = score_arrays(predictor, episodes, edges, rest_lengths, horizon, batch_size, start_frame, seed, progress,
                          description)
    return summarize(*arrays, horizons=horizons, task_names=task_names)


def rollout_errors(predictors: dict[str, Predictor], episodes: dict[str, torch.Tensor], graph,
                   horizons: Sequence[int], task_names: Sequence[str], batch_size: int, seeds: dict[str, Sequence[int]],
                   start_frame: int = 0, progress: bool = True,
                   log_path: Path | None = None) -> dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """Every predictor rolled out on the same episodes to the longest horizon, once per sampling seed of
    `seeds[label]`: label -> one `score_arrays` triple per seed.

    `graph` is the template's MeshGraph: its material edges and rest lengths |u_i - u_j| define edge strain."""
    device = episodes["positions"].device
    edges, rest = graph.mesh_edges.to(device), graph.rest_lengths.to(device)
    out = {}
    for label, predictor in predictors.items():
        out[label] = []
        for seed in seeds[label]:
            t0 = time.perf_counter()
            arrays = score_arrays(predictor, episodes, edges, rest, max(horizons), batch_size, start_frame, seed,
                                  progress, label)
            out[label].append(arrays)
            if log_path is not None:
                overall = summarize(*arrays, horizons=horizons, task_names=task_names)["overall"]
                append_jsonl(log_path, {"method": label, "seed": seed, "seconds": time.perf_counter() - t0,
                                        "episodes": overall["episodes"], "global_mse": overall["global_mse"],
                                        "edge_mse": overall["edge_mse"]})
    return out


def evaluate_methods(predictors: dict[str, Predictor], episodes: dict[str, torch.Tensor], graph,
                     horizons: Sequence[int], task_names: Sequence[str], batch_size: int, start_frame: int = 0,
                     seed: int = 0, progress: bool = True, log_path: Path | None = None) -> dict[str, dict]:
    """Score every predictor on the same episodes at the longest horizon with one sampling seed; label -> summary."""
    errors = rollout_errors(predictors, episodes, graph, horizons, task_names, batch_size,
                            {label: [seed] for label in predictors}, start_frame, progress, log_path)
    return {label: summarize(*runs[0], horizons=horizons, task_names=task_names) for label, runs in errors.items()}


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
#                                      Rows, per-episode errors and intervals
# ------------------------------------------------------------------------------------------------

# Rows whose rollouts draw sampling noise: scored once per sampling seed, the others once.
GENERATIVE_MODELS = ("meshpriordit", "ddpm")
COMPARISONS = tuple((ours, base) for ours in ("MeshPriorDiT-Balanced", "MeshPriorDiT-MinMSE")
                    for base in ("GNN-Only", "DiT-DDPM"))
OPERATING_POINTS = ("MeshPriorDiT-Balanced", "MeshPriorDiT-MinMSE")
BOOTSTRAP_NOTE = ("95 % percentile bootstrap over test episodes ({resamples:,} resamples, seed {seed}, stratified "
                  "by task); a reduction's interval is paired (both rows' means over the same resampled episodes)")


def sampling_seeds(specs: Sequence[MethodSpec], seeds: Sequence[int]) -> dict[str, list[int]]:
    """label -> the sampling seeds its rollouts use: every seed for a generative row, the first for the rest."""
    return {s.label: list(seeds) if s.model in GENERATIVE_MODELS else [seeds[0]] for s in specs}


def method_rows(specs: Sequence[MethodSpec], errors: dict[str, list[tuple]], seeds: dict[str, list[int]],
                horizons: Sequence[int], task_names: Sequence[str], bootstrap_seed: int) -> dict:
    """The evaluation's rows and comparisons from each row's rollout errors (`rollout_errors`).

    A row's errors are its per-episode errors averaged over its sampling seeds (one seed: those of that seed,
    unchanged); its metrics, per-episode values and intervals are all of those. Returns the results' fields
    `episode_tasks`, `bootstrap`, `methods`, `relative_improvements`, `relative_improvement_intervals` and
    `operating_point_difference`."""
    tasks = next(iter(errors.values()))[0][2]
    draws = Resamples.draw(tasks, RESAMPLES, bootstrap_seed)
    groups = [(None, "overall")] + [(i, name) for i, name in enumerate(task_names) if (tasks == i).any()]
    per_episode, methods = {}, {}
    for s in specs:
        runs = errors[s.label]
        mse, strain = (runs[0][0], runs[0][1]) if len(runs) == 1 else (
            np.mean([r[0] for r in runs], axis=0), np.mean([r[1] for r in runs], axis=0))
        errs = per_episode[s.label] = episode_errors(mse, strain, horizons)
        row = {"model": s.model, "gamma": s.gamma, "lambda": s.lam,
               "metrics": summarize(mse, strain, tasks, horizons, task_names),
               "intervals": _grouped(groups, lambda task, m, h, errs=errs: mean_interval(errs[m][h], draws, task),
                                     horizons),
               "per_episode": {m: {h: v.tolist() for h, v in hs.items()} for m, hs in errs.items()}}
        if s.model in GENERATIVE_MODELS:
            row["sampling_seeds"] = seeds[s.label]
        if len(runs) > 1:
            row["per_seed"] = {str(seed): _headline(summarize(*r, horizons=horizons, task_names=task_names))
                               for seed, r in zip(seeds[s.label], runs, strict=True)}
            row["seed_spread"] = _seed_spread(list(row["per_seed"].values()))
        methods[s.label] = row
    pairs = [(a, b) for a, b in COMPARISONS if a in per_episode and b in per_episode]
    out = {"episode_tasks": [task_names[t] for t in tasks],
           "bootstrap": {"method": METHOD, "level": LEVEL, "resamples": RESAMPLES, "seed": bootstrap_seed,
                         "unit": "test episode", "strata": "task",
                         "note": BOOTSTRAP_NOTE.format(resamples=RESAMPLES, seed=bootstrap_seed)},
           "methods": methods,
           "relative_improvements": improvements(methods, horizons),
           "relative_improvement_intervals": {
               f"{a} vs {b}": _grouped(groups, lambda task, m, h, a=a, b=b: reduction_interval(
                   per_episode[a][m][h], per_episode[b][m][h], draws, task), horizons, flat=True) for a, b in pairs}}
    if all(label in per_episode for label in OPERATING_POINTS):
        first, second = (per_episode[label] for label in OPERATING_POINTS)

        def difference(task, m, h):
            rows = slice(None) if task is None else tasks == task
            interval = difference_interval(first[m][h], second[m][h], draws, task)
            return {"difference": float(first[m][h][rows].mean() - second[m][h][rows].mean()), "interval": interval,
                    "within_noise": within_noise(interval)}

        out["operating_point_difference"] = {"first": OPERATING_POINTS[0], "second": OPERATING_POINTS[1],
                                             **_grouped(groups, difference, horizons, flat=True)}
    return out


def _grouped(groups, cell, horizons: Sequence[int], flat: bool = False) -> dict:
    """{"overall": {metric: {h: cell(None, metric, h)}}, "per_task": {name: {metric: {h: cell(task, ...)}}}} (the
    layout of a row's metrics), or with `flat` the tasks beside "overall" (the layout of relative_improvements)."""
    def node(task):
        return {m: {str(h): cell(task, m, str(h)) for h in horizons} for m in ("global_mse", "edge_mse")}
    tasks = {name: node(task) for task, name in groups if task is not None}
    return {"overall": node(None), **tasks} if flat else {"overall": node(None), "per_task": tasks}


def _headline(summary: dict) -> dict:
    """A summary's Global and Edge-strain values, overall and per task (no per-step curves)."""
    pick = lambda node: {"global_mse": node["global_mse"], "edge_mse": node["edge_mse"]}  # noqa: E731
    return {"overall": pick(summary["overall"]), "per_task": {t: pick(v) for t, v in summary["per_task"].items()}}


def _seed_spread(per_seed: list[dict]) -> dict:
    """max - min over sampling seeds of every value of `_headline` summaries."""
    def spread(nodes):
        return {m: {h: float(max(n[m][h] for n in nodes) - min(n[m][h] for n in nodes)) for h in nodes[0][m]}
                for m in ("global_mse", "edge_mse")}
    return {"overall": spread([p["overall"] for p in per_seed]),
            "per_task": {t: spread([p["per_task"][t] for p in per_seed]) for t in per_seed[0]["per_task"]}}


def data_record(checkpoints: dict[str, Path], split_dir: Path, raw_dir: Path) -> dict:
    """Which data each checkpoint was trained on beside the data it is evaluated on: {"out_of_sample": whether any
    weights were trained on another split, "data": {"trained_on": {kind: the split key the checkpoint records, and
    its training config's data seed, episodes and split seed}, "evaluated_on": the run's split key, split seed and
    episodes, and the seed and episodes of the raw data it was split from}}."""
    from pipeline.checkpoint import load_file
    from pipeline.fingerprint import split_key

    split_meta = read_json(Path(split_dir) / "split.json", "split description")
    params = split_meta.get("params") or {}
    manifest_path = Path(raw_dir) / "manifest.json"
    manifest = read_json(manifest_path, "raw data manifest") if manifest_path.is_file() else {}
    raw = manifest.get("params", {}) if manifest.get("generation_key") == params.get("source_generation_key") else {}
    evaluated = {"split": split_key(split_dir), "split_seed": params.get("seed"), "fractions": params.get("fractions"),
                 "split_episodes": (split_meta.get("summary") or {}).get("episodes"),
                 "generation_key": params.get("source_generation_key"), "generate_seed": raw.get("seed"),
                 "generate_episodes": raw.get("episodes")}
    trained = {}
    for kind, path in sorted(checkpoints.items()):
        ckpt = load_file(path)
        config = ckpt.get("config") or {}
        trained[kind] = {"checkpoint": str(path), "split": (ckpt.get("inputs") or {}).get("split"),
                         "generate_seed": (config.get("generate") or {}).get("seed"),
                         "generate_episodes": (config.get("generate") or {}).get("episodes"),
                         "split_seed": (config.get("split") or {}).get("seed")}
    return {"out_of_sample": any(t["split"] != evaluated["split"] for t in trained.values()),
            "data": {"trained_on": trained, "evaluated_on": evaluated}}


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
    """Table 1: h-step Global MSE (1e-5) for each horizon and the longest-horizon Edge-strain MSE (1e-3); a row that
    records bootstrap intervals shows "value [lo, hi]"."""
    labels = [m for m in METHOD_ORDER if m in methods and m != "Oracle"]
    labels = [m for m in labels if group == "overall" or group in methods[m]["metrics"]["per_task"]]
    h_max = max(horizons)
    header = [f"{h}-step Global" for h in horizons] + [f"{h_max}-step Edge"]
    cells_of = [("global_mse", h, GLOBAL_UNIT) for h in horizons] + [("edge_mse", h_max, EDGE_UNIT)]
    cells = []
    for name, h, unit in cells_of:
        texts = _ranked([_metric(methods[m], group, name, h) / unit for m in labels], decimals)
        for i, m in enumerate(labels):
            interval = _interval(methods[m], group, name, h)
            if interval is not None:
                texts[i] += " " + _bracket([v / unit for v in interval], decimals)
        cells.append(texts)
    lines = ["| Method | " + " | ".join(header) + " |", "|---|" + "---:|" * len(header)]
    for i, label in enumerate(labels):
        lines.append(f"| {label} | " + " | ".join(col[i] for col in cells) + " |")
    return "\n".join(lines) + "\n"


def _metric(method: dict, group: str, name: str, h: int) -> float:
    metrics = method["metrics"]
    node = metrics["overall"] if group == "overall" else metrics["per_task"][group]
    return float(node[name][str(h)])


def _interval(method: dict, group: str, name: str, h: int) -> list[float] | None:
    intervals = method.get("intervals")
    if intervals is None:
        return None
    node = intervals["overall"] if group == "overall" else intervals["per_task"].get(group)
    return None if node is None else node[name][str(h)]


def _bracket(interval: Sequence[float], decimals: int) -> str:
    return "[" + ", ".join(f"{v:.{decimals}f}" if math.isfinite(v) else "nan" for v in interval) + "]"


def _group_node(tree: dict, group: str) -> dict | None:
    """A comparison's node for `group` ("overall" or a task; relative_improvements' layout)."""
    return tree.get(group)


def format_improvements(improv: dict, horizons: Sequence[int], intervals: dict | None = None,
                        groups: Sequence[str] = ("overall",)) -> str:
    """Percent reductions, a row per comparison and group; with `intervals` (the results'
    relative_improvement_intervals) each cell reads "value% [lo, hi]"."""
    if not improv:
        return "_No MeshPriorDiT/baseline pair was evaluated._\n"
    h_max = max(horizons)
    header = [f"{h}-step Global" for h in horizons] + [f"{h_max}-step Edge"]
    cells_of = [("global_mse", h) for h in horizons] + [("edge_mse", h_max)]
    lines = ["| Comparison | " + " | ".join(header) + " |", "|---|" + "---:|" * len(header)]
    for group in groups:
        for name, tree in improv.items():
            node = _group_node(tree, group)
            if node is None:
                continue
            bounds = None if intervals is None or name not in intervals else _group_node(intervals[name], group)
            texts = [f"{node[m][str(h)]:.2f}%" + ("" if bounds is None else " " + _bracket(bounds[m][str(h)], 2))
                     for m, h in cells_of]
            lines.append(f"| {name}{'' if group == 'overall' else f', {group}'} | " + " | ".join(texts) + " |")
    return "\n".join(lines) + "\n"


def noise_lines(results: dict) -> list[str]:
    """Which comparisons the data cannot tell apart: the cells whose paired 95 % interval of the difference (or the
    reduction) includes zero, for the two operating points and for each reduction."""
    horizons = results["horizons"]
    h_max = max(horizons)
    cells_of = [("global_mse", h, f"{h}-step Global") for h in horizons] + [("edge_mse", h_max, f"{h_max}-step Edge")]
    groups = ["overall", *results["task_names"]]
    lines = []
    diff = results.get("operating_point_difference")
    if diff is not None:
        noisy = [f"{g} {label}" for g in groups if _group_node(diff, g) is not None for m, h, label in cells_of
                 if _group_node(diff, g)[m][str(h)]["within_noise"]]
        lines.append(f"- {diff['first']} and {diff['second']}: "
                     + (f"within noise (the interval of their difference includes zero) at {', '.join(noisy)}."
                        if noisy else "their difference's interval excludes zero in every cell."))
    for name, tree in (results.get("relative_improvement_intervals") or {}).items():
        noisy = [f"{g} {label}" for g in groups if _group_node(tree, g) is not None for m, h, label in cells_of
                 if within_noise(_group_node(tree, g)[m][str(h)])]
        lines.append(f"- {name}: " + (f"within noise at {', '.join(noisy)}." if noisy
                                      else "the reduction's interval excludes zero in every cell."))
    return lines


def seed_lines(results: dict) -> list[str]:
    """The between-seed spread (max - min over sampling seeds) of the generative rows, when several seeds ran."""
    rows = {k: m for k, m in results["methods"].items() if "seed_spread" in m}
    if not rows:
        return []
    horizons = results["horizons"]
    h_max = max(horizons)
    cells_of = [("global_mse", h, GLOBAL_UNIT) for h in horizons] + [("edge_mse", h_max, EDGE_UNIT)]
    header = [f"{h}-step Global" for h in horizons] + [f"{h_max}-step Edge"]
    lines = ["| Method (seeds) | " + " | ".join(header) + " |", "|---|" + "---:|" * len(header)]
    for label in (m for m in METHOD_ORDER if m in rows):
        row = rows[label]
        texts = [f"{row['metrics']['overall'][m][str(h)] / unit:.3f} (spread "
                 f"{row['seed_spread']['overall'][m][str(h)] / unit:.3f})" for m, h, unit in cells_of]
        seeds = ", ".join(str(s) for s in row["sampling_seeds"])
        lines.append(f"| {label} ({seeds}) | " + " | ".join(texts) + " |")
    return lines


def data_lines(results: dict) -> list[str]:
    """What the weights were trained on beside what they are evaluated on, when the evaluation is out-of-sample."""
    data = results.get("data")
    if not data or not results.get("out_of_sample"):
        return []
    evaluated = data["evaluated_on"]
    lines = [f"**Out-of-sample evaluation**: these weights were not trained on this data. Evaluated on the split "
             f"{evaluated['split'][:12]}... ({_describe(evaluated)}); trained on:"]
    for kind, t in data["trained_on"].items():
        same = "this split" if t["split"] == evaluated["split"] else "another split"
        lines.append(f"- {kind} `{t['checkpoint']}`: split {str(t['split'])[:12]}... ({same}; {_describe(t)})")
    return lines


def _describe(record: dict) -> str:
    return (f"data seed {record.get('generate_seed', '?')}, {record.get('generate_episodes', '?')} episodes, "
            f"split seed {record.get('split_seed', '?')}")


def table_markdown(results: dict) -> str:
    horizons = results["horizons"]
    note = results.get("bootstrap", {}).get("note")
    parts = [f"# Table 1 ({results['split']} split, {results['episodes']} episodes)\n"]
    if data_lines(results):
        parts.append("\n".join(data_lines(results)) + "\n")
    parts += [f"Global MSE in units of 1e-5, Edge-strain MSE in units of 1e-3; lower is better; {RANK_LEGEND}"
              + (f"; [lo, hi]: {note}" if note else "") + ".\n",
              format_table(results["methods"], horizons)]
    for task in results["task_names"]:
        if any(task in m["metrics"]["per_task"] for m in results["methods"].values()):
            parts += [f"\n## {task}\n", format_table(results["methods"], horizons, group=task)]
    intervals = results.get("relative_improvement_intervals")
    groups = ("overall",) if intervals is None else ("overall", *results["task_names"])
    parts += ["\n## Relative reduction (from unrounded values; positive = lower error)\n",
              format_improvements(results["relative_improvements"], horizons, intervals, groups)]
    if noise_lines(results):
        parts += ["\n## Within noise\n", "\n".join(noise_lines(results)) + "\n"]
    if seed_lines(results):
        parts += ["\n## Sampling seeds (overall; mean over seeds, spread = max - min)\n",
                  "\n".join(seed_lines(results)) + "\n"]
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
    text = table_markdown(results)  # before either file: a table that cannot be drawn leaves no JSON to skip on
    write_json_atomic(json_path, results)
    write_text_atomic(md_path, text)
    return json_path, md_path
