"""`results/report.md`: the targets, Table 1 with the Hold-still and Constant-velocity floors, per-task tables,
reductions beside the paper's, learning curves, accuracy against sampling cost, and Figures 2-5 as PNGs.

Figures 3 and 5 (heatmaps) are drawn from the evaluation and sweep JSON, the learning curves from the checkpoints'
metrics.jsonl; Figures 2, 4 and 5 (top) need rollouts, so the trained models are loaded and a few episodes per task
are rolled out again (same seed as the evaluation).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from clothsim.fileio import read_json, write_text_atomic
from dataset.windows import H_FUTURE, K_HIST
from pipeline.evaluate import (
    RANK_LEGEND,
    data_lines,
    format_improvements,
    format_table,
    noise_lines,
    seed_lines,
)
from pipeline.evaluation_config import SPLITS
from pipeline.figures import (
    SnapshotRow,
    error_maps,
    learning_curves,
    nfe_curves,
    per_step_curves,
    prior_step_error,
    residual_smoothing,
    rollout_snapshots,
    sweep_heatmaps,
)
from pipeline.learning import run_curves, summary
from pipeline.metrics import GLOBAL_UNIT
from pipeline.nfe import nfe_markdown
from pipeline.rollout import rollout_episodes
from pipeline.targets import PAPER_REDUCTIONS, check_targets

if TYPE_CHECKING:
    from pipeline.context import RunContext

# Preference for the qualitative figure when several models are trained.
QUALITATIVE_ORDER = ("MeshPriorDiT-Balanced", "MeshPriorDiT-MinMSE", "GNN-Only", "DiT-DDPM")


def evaluation_json(results_dir: Path, split: str) -> Path:
    """The evaluation JSON of `split`; FileNotFoundError naming the splits that were evaluated if it is missing.

    Never another split's: a report titled for the test split must not be built from validation numbers."""
    path = results_dir / f"evaluation_{split}.json"
    if path.is_file():
        return path
    others = [s for s in SPLITS if (results_dir / f"evaluation_{s}.json").is_file()]  # not the _h<H> variants
    found = (f"only {', '.join(others)} (report on one with --set eval.split={others[0]})" if others
             else "none")
    raise FileNotFoundError(f"no evaluation results for the {split} split in {results_dir}: found {found}; "
                            f"run `mpd evaluate --split {split}` first")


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
    # Figures 4 and 5 (top) show what the residual does: a MeshPriorDiT row that uses it (gamma > 0).
    corrected = next((m for m in ("MeshPriorDiT-Balanced", "MeshPriorDiT-MinMSE")
                      if m in methods and methods[m]["gamma"]), None)
    if "GNN-Only" in methods and corrected is not None:
        prior_pred, _ = roll("GNN-Only")
        ours, _ = (pred, None) if corrected == best else roll(corrected)
        for i in range(len(rows)):
            err_prior = (prior_pred[i, -1] - target[i, -1]).norm(dim=-1).cpu().numpy()  # (N,)
            err_final = (ours[i, -1] - target[i, -1]).norm(dim=-1).cpu().numpy()
            correction = (ours[i, -1] - prior_pred[i, -1]).norm(dim=-1).cpu().numpy()
            task = names[int(chosen["task"][i])]
            out[f"fig4_{task}"] = error_maps(
                np.asarray(ctx.template.uv), np.asarray(ctx.template.faces), err_prior, err_final, correction,
                chosen["grasp_mask"][i].cpu().numpy(),
                f"{task}, episode {int(chosen['episode'][i])}, step {horizon}: GNN-Only vs {corrected}",
                figures_dir / f"fig4_error_{task}_ep{int(chosen['episode'][i])}.png", label=corrected)
        out["fig4_method"] = corrected
        lam = methods[corrected]["lambda"]
        if not lam:  # smoothing off at this point: show the strongest smoothing the sweep tried instead
            lams = [x for x in (evaluation.get("sweep_lambdas") or ctx.cfg.eval.lambdas) if x > 0]
            lam = max(lams) if lams else 0.5
            out["fig5_lambda_note"] = (f"{corrected} uses lambda = 0; the panel shows lambda = {lam:g}, the largest "
                                       "of the sweep grid")
        out["fig5_residual"] = smoothing_figure(ctx, chosen, lam, names, figures_dir)
    elif "GNN-Only" in methods:
        out["fig4_note"] = ("Figures 4 and 5 (top) are not drawn: no evaluated MeshPriorDiT point uses the residual "
                            "(gamma = 0 at both operating points, so both rows are GNN-Only).")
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
        np.asarray(ctx.template.uv), np.asarray(ctx.template.faces), e_raw[0, -1].cpu().numpy(),
        e_topo[0, -1].cpu().numpy(), batch["grasp_mask"][0].cpu().numpy(), stats, lam,
        f"{task}, episode {int(chosen['episode'][i])}, step {H_FUTURE} of the first window (gamma = 1)",
        figures_dir / "fig5_residual_smoothing.png")


# ------------------------------------------------------------------------------------------------
#                                      The report
# ------------------------------------------------------------------------------------------------

def build_report(ctx: RunContext, with_rollouts: bool = True) -> Path:
    results_dir = ctx.results_dir
    evaluation = read_json(evaluation_json(results_dir, ctx.cfg.eval.split), "evaluation results")
    sweep_path = results_dir / "sweep.json"
    sweep = read_json(sweep_path, "gamma-lambda sweep") if sweep_path.is_file() else None
    if sweep is not None:
        evaluation["sweep_lambdas"] = sweep["lambdas"]
    nfe_path = results_dir / f"nfe_{evaluation['split']}.json"
    nfe = read_json(nfe_path, "NFE study") if nfe_path.is_file() else None
    figures_dir = results_dir / "figures"
    figures: dict[str, Path | str] = {}
    figures["fig3"] = per_step_curves(evaluation["methods"], evaluation["task_names"],
                                      figures_dir / "fig3_per_step_mse.png", evaluation["split"])
    if sweep is not None:
        figures["fig5"] = sweep_heatmaps(np.asarray(sweep["global_mse"]), np.asarray(sweep["edge_mse"]),
                                         sweep["gammas"], sweep["lambdas"], sweep["selected"], sweep["horizon"],
                                         figures_dir / "fig5_sweep_heatmaps.png")
    curves = run_curves(ctx.run_dir)
    if curves:
        figures["learning"] = learning_curves(curves, figures_dir / "learning_curves.png")
        if "prior" in curves and curves["prior"].val:
            figures["prior_step"] = prior_step_error(curves["prior"], figures_dir / "prior_step_error.png")
    if nfe is not None:
        figures["nfe"] = nfe_curves(nfe, figures_dir / f"nfe_{evaluation['split']}.png")
    if with_rollouts:
        # The figures roll out the weights the evaluation scored: out-of-sample ones where it was out-of-sample.
        ctx.out_of_sample = ctx.out_of_sample or bool(evaluation.get("out_of_sample"))
        figures.update(qualitative_figures(ctx, evaluation, figures_dir))
    learning = {kind: summary(c) for kind, c in curves.items()}
    text = report_markdown(evaluation, sweep, figures, results_dir, ctx.provenance(), learning, nfe)
    path = results_dir / "report.md"
    write_text_atomic(path, text)
    return path


def _rel(path: Path | str, root: Path) -> str:
    return str(Path(path).relative_to(root))


def _fmt(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def targets_section(evaluation: dict, learning: dict) -> list[str]:
    rows = check_targets(evaluation, learning)
    mark = {True: "met", False: "**not met**", None: "not measured"}
    lines = ["## Targets", "", "What a learned model must show on this data (issue #19), measured here:", "",
             "| target | result | measured |", "|---|---|---|"]
    lines += [f"| {t['target']} | {mark[t['met']]} | {t['detail']} |" for t in rows]
    return lines


def paper_section(evaluation: dict) -> list[str]:
    """Our relative reductions beside the paper's (Global MSE, percent)."""
    horizons, improv = evaluation["horizons"], evaluation["relative_improvements"]
    if not improv:
        return []
    lines = ["## Relative reductions beside the paper's", "",
             "Percent reduction of Global MSE (positive = lower error), ours from the unrounded values in the JSON, "
             "the paper's as its text quotes them.", "",
             "| comparison | " + " | ".join(f"{h}-step ours / paper" for h in horizons) + " |",
             "|---|" + "---:|" * len(horizons)]
    for name, groups in improv.items():
        paper = PAPER_REDUCTIONS.get(name, {})
        cells = [f"{groups['overall']['global_mse'][str(h)]:.2f} / "
                 + (f"{paper[str(h)]:.2f}" if str(h) in paper else "-") for h in horizons]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def learning_section(learning: dict, figures: dict, results_dir: Path) -> list[str]:
    if not learning:
        return []
    lines = ["## Learning", "",
             "| model | steps (scheduled) | batch | training minutes | final val loss | val loss over the last fifth "
             "| rollout probe (model / Hold-still, 1e-5) |", "|---|---:|---:|---:|---:|---|---|"]
    for s in learning.values():
        p, probe = s["plateau"], s.get("probe")
        flat = ("-" if p["flat"] is None else
                f"{100 * p['change']:+.1f} % ({'flat' if p['flat'] else 'still falling' if p['falling'] else 'rising'})")
        probe_text = "-" if not probe else (f"{probe['model'] / GLOBAL_UNIT:.2f} / "
                                            f"{_fmt(None if probe['hold'] is None else probe['hold'] / GLOBAL_UNIT, 2)}")
        steps = f"{s['steps']} ({s['scheduled_steps']})" + ("" if s["finished"] else ", unfinished")
        if s.get("warm_start"):
            steps = f"{s['warm_start']['steps']} + {steps}"
        lines.append(f"| {s['label']} | {steps} | {s['batch_size']} | {_fmt(s['train_minutes'], 1)} | "
                     f"{_fmt(s.get('val_loss'), 4)} | {flat} | {probe_text} |")
    lines += warm_start_notes(learning)
    prior = learning.get("prior", {}).get("step_rmse_m")
    if prior:
        lines += ["", f"The prior's one-step error on validation windows (free vertices, RMSE): "
                      f"{1e3 * prior['model']:.2f} mm, against {1e3 * prior['hold']:.2f} mm for Hold-still and "
                      f"{1e3 * prior['cv']:.2f} mm for Constant-velocity on the same windows."]
    lines += ["", "Training minutes are the device time of the training steps (validation, probes and checkpoints "
                  "excluded), summed over every call that trained the model and, for a warm-started model, over the "
                  "training of the weights it started from. The rollout probe is the model's validation rollout "
                  "error at each validation (the Residual DiT at gamma = 1, lambda = 0)."]
    for key, caption in (("learning", "Learning curves: loss against step, validation loss and validation "
                                      "rollout error against training minutes. A warm-started model's curve "
                                      "follows its origin's (where its checkpoint kept the origin's log), offset "
                                      "in steps and minutes; the dotted line marks the warm start."),
                         ("prior_step", "The prior's one-step error against training minutes, beside Hold-still "
                                        "and Constant-velocity.")):
        if key in figures:
            lines += ["", caption, "", f"![{key}]({_rel(figures[key], results_dir)})"]
    return lines


def warm_start_notes(learning: dict) -> list[str]:
    """One line per warm-started model: what it started from, what it added, and which curve the plateau reads."""
    lines = []
    for s in learning.values():
        w = s.get("warm_start")
        if not w:
            continue
        own, p = s.get("own_train_minutes"), s["plateau"]
        earlier = "".join(f" (itself warm-started from `{path}`)" for path in w["chain"][1:])
        sha = f"sha256 {w['sha256'][:12]}..., " if w.get("sha256") else ""  # the path may hold other weights later
        line = (f"- {s['label']}: warm-started from `{w['path']}`{earlier} ({sha}{w['steps']} steps, "
                f"{w['train_minutes']:.1f} training minutes), then {s['steps']} steps, {_fmt(own, 1)} minutes "
                f"({_fmt(s['train_minutes'], 1)} training minutes in all). Its final validation loss and its change "
                "over the last fifth are measured on the continuation's own curve")
        line += f" (its steps {p['from_step']} to {p['to_step']})." if p["flat"] is not None else "."
        if w["other_data"]:
            line += (" Weights it started from were trained on another split of the data than this run's: "
                     + ", ".join(f"`{path}`" for path in w["other_data"]) + ".")
        lines.append(line)
    return ["", *lines] if lines else []


def operating_points_section(evaluation: dict, sweep: dict | None) -> list[str]:
    points = evaluation["operating_points"]
    lines = ["## Operating points", "",
             f"Balanced gamma={points['balanced']['gamma']:g}, lambda={points['balanced']['lambda']:g}; "
             f"MinMSE gamma={points['minmse']['gamma']:g}, lambda={points['minmse']['lambda']:g} "
             f"(source: {points['source']})."]
    if sweep is not None:
        lines += ["", f"Chosen on the {sweep.get('split', '?')} split ({sweep.get('episodes', '?')} episodes) at "
                      f"{sweep['horizon']} steps. {sweep['balanced_rule']}"]
    for key, label in (("balanced", "Balanced"), ("minmse", "MinMSE")):
        if points[key]["gamma"] == 0:
            lines += ["", f"**The sweep did not select the residual for {label}** (gamma = 0): that row is the "
                          "mesh prior alone and equals GNN-Only; the Residual DiT did not improve on it on "
                          "validation."]
    return lines


def report_markdown(evaluation: dict, sweep: dict | None, figures: dict, results_dir: Path, provenance: dict,
                    learning: dict | None = None, nfe: dict | None = None) -> str:
    learning = learning or {}
    horizons, methods = evaluation["horizons"], evaluation["methods"]
    card = provenance.get("device_name", provenance["device"])
    lines = [
        f"# MeshPriorDiT report: {provenance['config_name']}",
        "",
        f"Config `{provenance['config_name']}`, seed {provenance['seed']}, written {provenance['created']} on "
        f"{card}. Evaluation on the **{evaluation['split']}** split: {evaluation['episodes']} episodes, "
        f"autoregressive rollouts of W x 5 steps from frame {evaluation['start_frame']} (only the first window sees "
        f"observed states), Residual DiT Heun steps {evaluation['residual_steps']} (NFE "
        f"{2 * evaluation['residual_steps']} per window), DDPM steps {evaluation['ddpm_steps']}. Full config and "
        "unrounded numbers: `evaluation_*.json`, `sweep.json`, `nfe_*.json`.",
        "",
        "Hold-still (free vertices stay at the last observed state) and Constant-velocity (free vertices keep their "
        "last observed velocity) learn nothing: they are the floors a learned row must clear, rolled out and scored "
        "exactly like the models, with grasped vertices on the command in every row.",
        "",
    ]
    if data_lines(evaluation):
        lines += [*data_lines(evaluation), ""]
    lines += targets_section(evaluation, learning)
    lines += ["", "## Metrics", "",
              f"- {evaluation['definitions']['global_mse']}",
              f"- {evaluation['definitions']['edge_mse']}",
              "- Relative reductions are computed from the unrounded values in the JSON.", ""]
    lines += operating_points_section(evaluation, sweep)
    note = evaluation.get("bootstrap", {}).get("note")
    lines += ["", f"## Table 1 ({evaluation['split']}, all tasks)", "",
              f"Global MSE in 1e-5, Edge-strain MSE in 1e-3; {RANK_LEGEND}" + (f"; [lo, hi]: {note}" if note else "")
              + ".", "",
              format_table(methods, horizons).rstrip()]
    for task in evaluation["task_names"]:
        if any(task in m["metrics"]["per_task"] for m in methods.values()):
            n = next(m["metrics"]["per_task"][task]["episodes"] for m in methods.values()
                     if task in m["metrics"]["per_task"])
            lines += ["", f"### {task} ({n} episodes)", "", format_table(methods, horizons, group=task).rstrip()]
    intervals = evaluation.get("relative_improvement_intervals")
    groups = ("overall",) if intervals is None else ("overall", *evaluation["task_names"])
    lines += ["", "## Relative reduction of Global / Edge-strain MSE" + (" (overall)" if intervals is None else ""),
              "", format_improvements(evaluation["relative_improvements"], horizons, intervals, groups).rstrip(), ""]
    if noise_lines(evaluation):
        lines += ["### Within noise", "", *noise_lines(evaluation), ""]
    if seed_lines(evaluation):
        lines += ["### Sampling seeds (overall; mean over seeds, spread = max - min)", "", *seed_lines(evaluation),
                  ""]
    lines += paper_section(evaluation)
    lines += [""] + learning_section(learning, figures, results_dir)
    if nfe is not None:
        lines += ["", "## Accuracy against sampling cost (beyond the paper)", "",
                  nfe_markdown(nfe).split("\n", 2)[2].rstrip()]
        if "nfe" in figures:
            lines += ["", f"![nfe]({_rel(figures['nfe'], results_dir)})"]
    figure_text = [
        ("fig2", f"Figure 2: qualitative rollouts ({figures.get('fig2_method', '')}), per task the prediction (blue) "
                 "above the ground truth (gray) as shaded surfaces at the same steps; red: grasped vertices; orange: "
                 "planned gripper path."),
        ("fig3", "Figure 3: per-step MSE (1e-5) over the rollout, overall and per task; dashed / dotted: Hold-still "
                 "/ Constant-velocity."),
        ("fig5_residual", "Figure 5 (top): magnitude of the raw generated position residual and of its topology-aware "
                          "(Jacobi-smoothed) counterpart on the material layout, with neighbour variation, coordinate "
                          "and edge-strain MSE before -> after."
                          + (f" {figures['fig5_lambda_note']}." if "fig5_lambda_note" in figures else "")),
        ("fig5", "Figure 5: gamma x lambda sweep on validation; Balanced (solid) and MinMSE (dashed) outlined."),
    ]
    lines += ["", "## Figures"]
    for key, caption in figure_text:
        if key in figures:
            lines += ["", caption, "", f"![{key}]({_rel(figures[key], results_dir)})"]
    fig4 = sorted(k for k in figures if k.startswith("fig4_") and k not in ("fig4_method", "fig4_note"))
    if fig4:
        lines += ["", f"Figure 4: per-vertex position error at the last rollout step on the material layout, GNN-Only "
                      f"(a) and {figures.get('fig4_method')} (b) on one colour scale, and the magnitude of the "
                      "correction between them (c)."]
        lines += [f"\n![{k}]({_rel(figures[k], results_dir)})" for k in fig4]
    if "fig4_note" in figures:
        lines += ["", figures["fig4_note"]]
    config = json.loads(json.dumps(provenance["config"], default=list))
    points = evaluation["operating_points"]
    if points["source"] != "config defaults (no sweep run)":  # show what was used, not the unused fallbacks
        for key in ("balanced", "minmse"):
            config["eval"][f"{key}_gamma"] = points[key]["gamma"]
            config["eval"][f"{key}_lambda"] = points[key]["lambda"]
    lines += ["", "## Config", "", "<details><summary>experiment config (eval.balanced_* / minmse_*: the operating "
              "points used)</summary>", "", "```json", json.dumps(config, indent=1), "```", "", "</details>", ""]
    return "\n".join(lines)
