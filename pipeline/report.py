"""`results/report.md`: Table 1, per-task tables, relative improvements and Figures 2-5 as PNGs.

Figures 3 and 5 are drawn from the evaluation and sweep JSON; Figures 2 and 4 need rollouts, so the trained models
are loaded and a few episodes per task are rolled out again (same seed as the evaluation).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from dataset.io import read_json, write_text_atomic
from dataset.windows import H_FUTURE, K_HIST
from pipeline.evaluate import format_improvements, format_table
from pipeline.figures import (
    SnapshotRow,
    error_maps,
    per_step_curves,
    residual_smoothing,
    rollout_snapshots,
    sweep_heatmaps,
)
from pipeline.rollout import rollout_episodes

if TYPE_CHECKING:
    from pipeline.run import RunContext

# Preference for the qualitative figure when several models are trained.
QUALITATIVE_ORDER = ("MeshPriorDiT-Balanced", "MeshPriorDiT-MinMSE", "GNN-Only", "DiT-DDPM")


def evaluation_json(results_dir: Path, split: str) -> Path:
    """The evaluation JSON of `split`, else the test one, else any; FileNotFoundError if there is none."""
    for candidate in (f"evaluation_{split}.json", "evaluation_test.json", "evaluation_val.json"):
        if (results_dir / candidate).is_file():
            return results_dir / candidate
    raise FileNotFoundError(f"no evaluation results in {results_dir}; run `mpd evaluate` first")


# ------------------------------------------------------------------------------------------------
#                                      Figures that need rollouts (2 and 4)
# ------------------------------------------------------------------------------------------------

def figure_rows(tasks: np.ndarray, per_task: int) -> list[int]:
    """The first `per_task` episode rows of every task present, in task order."""
    rows = []
    for task in np.unique(tasks):
        rows += np.flatnonzero(tasks == task)[:per_task].tolist()
    return rows


def qualitative_figures(ctx: RunContext, evaluation: dict, figures_dir: Path) -> dict[str, Path]:
    ev, methods = ctx.cfg.eval, evaluation["methods"]
    if ev.figure_episodes_per_task == 0:
        return {}
    horizon = max(evaluation["horizons"])
    # Figure episodes come from the evaluated ones (episode ids in the JSON), the first few of every task.
    split = evaluation["split"]
    tasks = ctx.split_tasks(split)
    evaluated = np.flatnonzero(np.isin(ctx.split_episode_ids(split), evaluation["episode_ids"]))
    rows = evaluated[figure_rows(tasks[evaluated], ev.figure_episodes_per_task)]
    chosen = ctx.episodes(split, rows=rows)
    names = evaluation["task_names"]

    def roll(label: str) -> tuple[torch.Tensor, torch.Tensor]:
        spec = methods[label]
        predictor = ctx.predictor(spec["model"], spec["gamma"], spec["lambda"])
        torch.manual_seed(ctx.cfg.seed)
        return rollout_episodes(predictor, chosen, horizon, ev.start_frame)

    out = {}
    best = next(label for label in QUALITATIVE_ORDER if label in methods)
    pred, target = roll(best)
    start = ev.start_frame
    snapshot_rows = [
        SnapshotRow(title=f"{names[int(chosen['task'][i])]} (ep {int(chosen['episode'][i])})",
                    observed_last=chosen["positions"][i, start + K_HIST - 1].cpu().numpy(),
                    prediction=pred[i].cpu().numpy(), target=target[i].cpu().numpy(),
                    actions=chosen["actions"][i, start + K_HIST - 1 : start + K_HIST - 1 + horizon].cpu().numpy(),
                    grasp_mask=chosen["grasp_mask"][i].cpu().numpy())
        for i in range(len(rows))
    ]
    out["fig2"] = rollout_snapshots(snapshot_rows, np.asarray(ctx.template.faces), ev.snapshots,
                                    figures_dir / "fig2_rollouts.png")
    out["fig2_method"] = best
    if "GNN-Only" in methods and best.startswith("MeshPriorDiT"):
        prior_pred, _ = roll("GNN-Only")
        for i in range(len(rows)):
            err_prior = (prior_pred[i, -1] - target[i, -1]).norm(dim=-1).cpu().numpy()  # (N,)
            err_final = (pred[i, -1] - target[i, -1]).norm(dim=-1).cpu().numpy()
            correction = (pred[i, -1] - prior_pred[i, -1]).norm(dim=-1).cpu().numpy()
            task = names[int(chosen["task"][i])]
            out[f"fig4_{task}"] = error_maps(
                np.asarray(ctx.template.uv), np.asarray(ctx.template.faces), err_prior, err_final, correction,
                chosen["grasp_mask"][i].cpu().numpy(),
                f"{task}, episode {int(chosen['episode'][i])}, step {horizon}: GNN-Only vs {best}",
                figures_dir / f"fig4_error_{task}_ep{int(chosen['episode'][i])}.png")
        # The Balanced lambda, or the paper's (0.8) when the sweep chose no smoothing, so the panels can differ.
        lam = methods.get("MeshPriorDiT-Balanced", methods[best])["lambda"] or ctx.cfg.eval.balanced_lambda
        out["fig5_residual"] = smoothing_figure(ctx, chosen, lam, names, figures_dir)
    return out


@torch.no_grad()
def smoothing_figure(ctx: RunContext, chosen: dict[str, torch.Tensor], lam: float, names: list[str],
                     figures_dir: Path) -> Path:
    """Figure 5's top row on the first window of a vertical-lift episode (else the first chosen one): the raw
    residual (gamma = 1) against its Jacobi-smoothed version, with neighbour variation, edge-strain and coordinate
    MSE before and after, at the window's last step."""
    from models.decoder import neighbor_variation, position_residual, topology_smooth
    from pipeline.metrics import per_step_edge_strain_mse

    lift = [i for i in range(len(chosen["task"])) if names[int(chosen["task"][i])] == "vertical-lift"]
    i = lift[0] if lift else 0
    start = ctx.cfg.eval.start_frame
    t = start + K_HIST - 1
    positions = chosen["positions"][i : i + 1]
    batch = {"hist": positions[:, start : t + 1], "future": positions[:, t + 1 : t + 1 + H_FUTURE],
             "actions": chosen["actions"][i : i + 1, t : t + H_FUTURE], "grasp_mask": chosen["grasp_mask"][i : i + 1]}
    prior, dit, graph = ctx.models.get("prior"), ctx.models.get("residual"), ctx.graph
    prior_disp = prior.rollout(batch["hist"], batch["actions"], batch["grasp_mask"])
    torch.manual_seed(ctx.cfg.seed)
    residual = dit.sample(batch, prior_disp, steps=ctx.cfg.eval.residual_steps)
    q_prior, e_raw = position_residual(batch["hist"][:, -1], prior_disp, residual, batch["actions"],
                                       batch["grasp_mask"], 1.0)
    e_topo = topology_smooth(e_raw, batch["grasp_mask"], lam, graph)
    target, mask = batch["future"], batch["grasp_mask"]
    edges, rest = graph.mesh_edges, graph.rest_lengths
    measures = {
        "neighbour variation (mm)": lambda e: 1e3 * neighbor_variation(e[:, -1], mask, graph),
        "coordinate MSE (1e-5)": lambda e: ((q_prior + e - target)[:, -1] ** 2).mean() / 1e-5,
        "edge-strain MSE (1e-3)": lambda e: per_step_edge_strain_mse(q_prior + e, target, edges, rest)[:, -1] / 1e-3,
    }
    stats = {name: (float(fn(e_raw)), float(fn(e_topo))) for name, fn in measures.items()}
    task = names[int(chosen["task"][i])]
    return residual_smoothing(
        q_prior[0, -1].cpu().numpy(), e_raw[0, -1].cpu().numpy(), e_topo[0, -1].cpu().numpy(),
        batch["grasp_mask"][0].cpu().numpy(), stats, lam,
        f"{task}, episode {int(chosen['episode'][i])}, step {H_FUTURE} of the first window",
        figures_dir / "fig5_residual_smoothing.png")


# ------------------------------------------------------------------------------------------------
#                                      The report
# ------------------------------------------------------------------------------------------------

def build_report(ctx: RunContext, with_rollouts: bool = True) -> Path:
    results_dir = ctx.results_dir
    evaluation = read_json(evaluation_json(results_dir, ctx.cfg.eval.split), "evaluation results")
    sweep_path = results_dir / "sweep.json"
    sweep = read_json(sweep_path, "gamma-lambda sweep") if sweep_path.is_file() else None
    figures_dir = results_dir / "figures"
    figures: dict[str, Path | str] = {}
    figures["fig3"] = per_step_curves(evaluation["methods"], evaluation["task_names"],
                                      figures_dir / "fig3_per_step_mse.png", evaluation["split"])
    if sweep is not None:
        figures["fig5"] = sweep_heatmaps(np.asarray(sweep["global_mse"]), np.asarray(sweep["edge_mse"]),
                                         sweep["gammas"], sweep["lambdas"], sweep["selected"], sweep["horizon"],
                                         figures_dir / "fig5_sweep_heatmaps.png")
    if with_rollouts:
        figures.update(qualitative_figures(ctx, evaluation, figures_dir))
    text = report_markdown(evaluation, sweep, figures, results_dir, ctx.provenance())
    path = results_dir / "report.md"
    write_text_atomic(path, text)
    return path


def _rel(path: Path | str, root: Path) -> str:
    return str(Path(path).relative_to(root))


def report_markdown(evaluation: dict, sweep: dict | None, figures: dict, results_dir: Path, provenance: dict) -> str:
    horizons, methods = evaluation["horizons"], evaluation["methods"]
    points = evaluation["operating_points"]
    lines = [
        f"# MeshPriorDiT report: {provenance['config_name']}",
        "",
        f"Config `{provenance['config_name']}`, seed {provenance['seed']}, written {provenance['created']} on "
        f"{provenance['device']}. Evaluation on the **{evaluation['split']}** split: {evaluation['episodes']} "
        f"episodes, autoregressive rollouts of W x 5 steps from frame {evaluation['start_frame']} (only the first "
        f"window sees observed states), Residual DiT Heun steps {evaluation['residual_steps']} "
        f"(NFE {2 * evaluation['residual_steps']} per window), DDPM steps {evaluation['ddpm_steps']}. "
        "Full config and unrounded numbers: `evaluation_*.json`, `sweep.json`.",
        "",
        "## Metrics",
        "",
        f"- {evaluation['definitions']['global_mse']}",
        f"- {evaluation['definitions']['edge_mse']}",
        "- Relative reductions are computed from the unrounded values in the JSON.",
        "",
        "## Operating points",
        "",
        f"Balanced gamma={points['balanced']['gamma']:g}, lambda={points['balanced']['lambda']:g}; "
        f"MinMSE gamma={points['minmse']['gamma']:g}, lambda={points['minmse']['lambda']:g} "
        f"(source: {points['source']}).",
    ]
    if sweep is not None:
        lines += ["", sweep["balanced_rule"]]
    lines += ["", f"## Table 1 ({evaluation['split']}, all tasks)", "",
              "Global MSE in 1e-5, Edge-strain MSE in 1e-3; best in bold, second in italics.", "",
              format_table(methods, horizons).rstrip()]
    for task in evaluation["task_names"]:
        if any(task in m["metrics"]["per_task"] for m in methods.values()):
            n = next(m["metrics"]["per_task"][task]["episodes"] for m in methods.values()
                     if task in m["metrics"]["per_task"])
            lines += ["", f"### {task} ({n} episodes)", "", format_table(methods, horizons, group=task).rstrip()]
    lines += ["", "## Relative reduction of Global / Edge-strain MSE (overall)", "",
              format_improvements(evaluation["relative_improvements"], horizons).rstrip()]
    figure_text = [
        ("fig2", f"Figure 2: qualitative rollouts ({figures.get('fig2_method', '')}), one row per task. Blue: predicted "
                 "boundary; gray: ground truth; red: grasped vertices; orange: planned gripper path."),
        ("fig3", "Figure 3: per-step MSE (1e-5) over the rollout, overall and per task."),
        ("fig5_residual", "Figure 5 (top): the raw generated position residual and its topology-aware (Jacobi-smoothed) "
                          "counterpart, x-z projection, with neighbour variation, coordinate and edge-strain MSE "
                          "before -> after."),
        ("fig5", "Figure 5: gamma x lambda sweep on validation; Balanced (solid) and MinMSE (dashed) outlined."),
    ]
    lines += ["", "## Figures"]
    for key, caption in figure_text:
        if key in figures:
            lines += ["", caption, "", f"![{key}]({_rel(figures[key], results_dir)})"]
    fig4 = sorted(k for k in figures if k.startswith("fig4_"))
    if fig4:
        lines += ["", "Figure 4: per-vertex position error at the last rollout step on the material layout, before "
                      "(GNN-Only) and after residual correction, and the correction's magnitude."]
        lines += [f"\n![{k}]({_rel(figures[k], results_dir)})" for k in fig4]
    lines += ["", "## Config", "", "<details><summary>experiment config</summary>", "", "```json",
              json.dumps(provenance["config"], indent=1, default=list), "```", "", "</details>", ""]
    return "\n".join(lines)
