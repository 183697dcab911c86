"""The stages after training, sweep -> evaluate (-> nfe) -> report, and `mpd rollout`, on one run directory.

Each stage is a `*_run(ctx)` that `mpd run` (pipeline.run) calls and a `*_command` behind its own `mpd` command.
Run directory (DESIGN.md "Workspace"): data/raw, data/splits, checkpoints/<kind>/, results/. The sweep, the
evaluation, the NFE study and the report each record a fingerprint (pipeline.fingerprint: the settings they read and
the digests of the checkpoints and results they were made from), which `mpd run` compares before skipping them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from clothsim.fileio import read_json, write_atomically, write_json_atomic
from clothsim.tasks import TASK_NAMES
from dataset.windows import K_HIST, check_rollout_horizon
from pipeline.config import config_to_dict
from pipeline.context import RunContext, open_run, require_checkpoints, trained_kinds
from pipeline.evaluate import (
    METRIC_DEFINITIONS,
    data_record,
    method_rows,
    method_specs,
    operating_points,
    rollout_errors,
    sampling_seeds,
    write_results,
)
from pipeline.fingerprint import file_digest, section_settings
from pipeline.predictors import MODEL_NAMES
from pipeline.rollout import check_horizon, rollout_episodes
from pipeline.sweep import BALANCED_RULE, select_operating_points, sweep_grid
from pipeline.training_stages import checkpoint_path


def stage_settings(ctx: RunContext, keys: tuple[str, ...], **extra) -> dict:
    """The settings a stage records: the seed, the `keys` of the eval section it reads (the rest of `eval` cannot
    change its result: each stage's *_KEYS below), and `extra` (its own arguments)."""
    return {**section_settings(config_to_dict(ctx.cfg), "eval", keys), **extra}


def rolled_out_inputs(ctx: RunContext) -> dict:
    """What the evaluation and the NFE study roll out: the split, every trained checkpoint, the operating points."""
    return {**ctx.model_inputs(sorted(trained_kinds(ctx.run_dir))),
            "operating_points": operating_points(ctx.results_dir, ctx.cfg.eval)}


def reported_horizons(eval_horizons: tuple[int, ...], horizon: int) -> list[int]:
    """The configured horizons (5/15/20/35) up to `horizon`, and `horizon` itself."""
    return sorted({h for h in eval_horizons if h <= horizon} | {horizon})


# ------------------------------------------------------------------------------------------------
#                                      mpd evaluate
# ------------------------------------------------------------------------------------------------

EVALUATE_KEYS = ("split", "horizons", "max_episodes", "batch_size", "start_frame", "residual_steps", "ddpm_steps",
                 "sampling_seeds")


def evaluate_fingerprint(ctx: RunContext, horizon: int) -> dict:
    return {"settings": stage_settings(ctx, EVALUATE_KEYS, horizon=horizon), "inputs": rolled_out_inputs(ctx)}


def evaluate_run(ctx: RunContext, split: str, horizon: int, progress: bool = True) -> Path:
    """Evaluate every trained model on `split`; returns the Table-1 markdown path (JSON beside it). With
    `ctx.out_of_sample` the weights may have been trained on another split; the results then say which."""
    ev = ctx.cfg.eval
    if split == "train":
        raise ValueError("evaluate on val or test; the train split is what the models were fitted to")
    check_rollout_horizon(horizon, "--horizon")
    ctx.split_path(split)
    horizons = reported_horizons(ev.horizons, horizon)
    points = operating_points(ctx.results_dir, ev)
    kinds = trained_kinds(ctx.run_dir)
    specs = method_specs(kinds, points)
    episodes = ctx.episodes(split, ev.max_episodes)
    check_horizon(horizon, ev.start_frame, episodes["positions"].shape[1])
    predictors = {s.label: ctx.predictor(s.model, s.gamma, s.lam) for s in specs}
    seeds = sampling_seeds(specs, ev.sampling_seeds or (ctx.cfg.seed,))
    errors = rollout_errors(predictors, episodes, ctx.graph, horizons, TASK_NAMES, ev.batch_size, seeds,
                            ev.start_frame, progress, ctx.results_dir / "evaluate.jsonl")
    rows = method_rows(specs, errors, seeds, horizons, TASK_NAMES, ctx.cfg.seed)
    results = {
        "split": split, "horizons": horizons, "episodes": int(episodes["positions"].shape[0]),
        "episode_ids": episodes["episode"].cpu().tolist(), "episode_tasks": rows.pop("episode_tasks"),
        "start_frame": ev.start_frame, "residual_steps": ev.residual_steps, "ddpm_steps": ev.ddpm_steps,
        "task_names": list(TASK_NAMES), "definitions": METRIC_DEFINITIONS,
        "units": {"global_mse": "m^2 (tables: 1e-5)", "edge_mse": "strain^2 (tables: 1e-3)"},
        "operating_points": points, **rows,
        **data_record({k: checkpoint_path(ctx.run_dir, k) for k in kinds}, ctx.split_dir, ctx.run_dir / "data" / "raw"),
        "fingerprint": evaluate_fingerprint(ctx, horizon), **ctx.provenance(),
    }
    _, md_path = write_results(ctx.results_dir, results, default_horizon=max(ev.horizons))
    return md_path


def evaluate_command(horizon: int, split: str, config: str, overrides: list[str], run_dir: Path | None,
                     device: str, out_of_sample: bool = False) -> Path:
    return evaluate_run(open_run(config, overrides, run_dir, device, out_of_sample), split, horizon)


# ------------------------------------------------------------------------------------------------
#                                      mpd sweep
# ------------------------------------------------------------------------------------------------

SWEEP_KEYS = ("sweep_split", "sweep_horizon", "sweep_max_episodes", "gammas", "lambdas", "balanced_global_weight",
              "batch_size", "start_frame", "residual_steps")


def sweep_fingerprint(ctx: RunContext) -> dict:
    """The sweep rolls out the meshpriordit only: its inputs are the split and the prior and residual checkpoints."""
    return {"settings": stage_settings(ctx, SWEEP_KEYS), "inputs": ctx.model_inputs(("prior", "residual"))}


def sweep_run(ctx: RunContext, split: str, progress: bool = True) -> Path:
    """gamma x lambda sweep on `split` (never test); writes results/sweep.json and the Figure 5 heatmaps."""
    from pipeline.evaluate import score_predictor
    from pipeline.figures import sweep_heatmaps

    ev = ctx.cfg.eval
    if split != "val":
        raise ValueError(f"the sweep selects operating points on the val split only, got {split!r}: never on test "
                         f"(what the evaluation reports) nor train (what the models were fitted to)")
    ctx.split_path(split)
    require_checkpoints(ctx.run_dir, "meshpriordit")
    episodes = ctx.episodes(split, ev.sweep_max_episodes)
    check_horizon(ev.sweep_horizon, ev.start_frame, episodes["positions"].shape[1])
    edges, rest = ctx.graph.mesh_edges, ctx.graph.rest_lengths
    log_path = ctx.results_dir / "sweep.jsonl"

    def score(predictor) -> dict:
        label = f"gamma={predictor.gamma:g} lambda={predictor.lam:g}"
        return score_predictor(predictor, episodes, edges, rest, ev.sweep_horizon, [ev.sweep_horizon], TASK_NAMES,
                               ev.batch_size, ev.start_frame, ctx.cfg.seed, progress, label)

    def log(gamma: float, lam: float, summary: dict) -> None:
        from pipeline.evaluate import append_jsonl

        append_jsonl(log_path, {"gamma": gamma, "lambda": lam, "global_mse": summary["overall"]["global_mse"],
                                "edge_mse": summary["overall"]["edge_mse"]})

    grid = sweep_grid(score, lambda g, lam: ctx.predictor("meshpriordit", g, lam), ev.gammas, ev.lambdas,
                      ev.sweep_horizon, on_point=log)
    selected = select_operating_points(grid["global_mse"], grid["edge_mse"], ev.gammas, ev.lambdas,
                                       ev.balanced_global_weight)
    rule = BALANCED_RULE.format(w=ev.balanced_global_weight, split=split, h=ev.sweep_horizon)
    figure = sweep_heatmaps(grid["global_mse"], grid["edge_mse"], ev.gammas, ev.lambdas, selected, ev.sweep_horizon,
                            ctx.results_dir / "figures" / "fig5_sweep_heatmaps.png")
    out = ctx.results_dir / "sweep.json"
    write_json_atomic(out, {
        "split": split, "horizon": ev.sweep_horizon, "episodes": int(episodes["positions"].shape[0]),
        "gammas": list(ev.gammas), "lambdas": list(ev.lambdas), "global_mse": grid["global_mse"].tolist(),
        "edge_mse": grid["edge_mse"].tolist(), "per_task": grid["per_task"], "selected": selected,
        "balanced_rule": rule, "figure": str(figure.relative_to(ctx.results_dir)),
        "fingerprint": sweep_fingerprint(ctx), **ctx.provenance(),
    })
    return out


def sweep_command(split: str, config: str, overrides: list[str], run_dir: Path | None, device: str) -> Path:
    return sweep_run(open_run(config, overrides, run_dir, device), split)


# ------------------------------------------------------------------------------------------------
#                                      mpd nfe
# ------------------------------------------------------------------------------------------------

NFE_KEYS = ("split", "horizons", "nfe_grid", "batch_size", "start_frame")


def nfe_fingerprint(ctx: RunContext, horizon: int, episodes: int) -> dict:
    return {"settings": stage_settings(ctx, NFE_KEYS, horizon=horizon, episodes=episodes),
            "inputs": rolled_out_inputs(ctx)}


def nfe_run(ctx: RunContext, split: str, horizon: int, max_episodes: int | None = None) -> Path:
    """The accuracy-against-sampling-cost study (pipeline/nfe.py) at the configured NFE grid."""
    from pipeline.nfe import NFE_SOLVERS, nfe_study

    ev = ctx.cfg.eval
    check_rollout_horizon(horizon, "--horizon")
    ctx.split_path(split)
    horizons = [h for h in reported_horizons(ev.horizons, horizon) if h == 15 or h == horizon]
    episodes = ev.nfe_max_episodes if max_episodes is None else max_episodes
    fingerprint = nfe_fingerprint(ctx, horizon, episodes)  # of the inputs before the study
    tag = split if horizon == max(ev.horizons) else f"{split}_h{horizon}"  # never the run's own study's file
    md = nfe_study(ctx, split, horizons, episodes, ev.nfe_grid, NFE_SOLVERS, tag)
    record = ctx.results_dir / f"nfe_{tag}.json"  # written by nfe_study; the fingerprint joins it for `mpd run`
    write_json_atomic(record, {**read_json(record, "NFE study"), "fingerprint": fingerprint})
    return md


def nfe_command(split: str, horizon: int | None, max_episodes: int | None, config: str, overrides: list[str],
                run_dir: Path | None, device: str) -> Path:
    ctx = open_run(config, overrides, run_dir, device)
    return nfe_run(ctx, split, max(ctx.cfg.eval.horizons) if horizon is None else horizon, max_episodes)


# ------------------------------------------------------------------------------------------------
#                                      mpd report
# ------------------------------------------------------------------------------------------------

REPORT_KEYS = ("split", "figure_episodes_per_task", "snapshots", "start_frame", "residual_steps", "ddpm_steps")


def report_fingerprint(ctx: RunContext) -> dict:
    """The report shows the evaluation, the sweep and the NFE study: its inputs are their files' sha256 (None when
    one is absent)."""
    split = ctx.cfg.eval.split
    shown = {"evaluation": f"evaluation_{split}.json", "sweep": "sweep.json", "nfe": f"nfe_{split}.json"}
    inputs = {name: file_digest(ctx.results_dir / file) if (ctx.results_dir / file).is_file() else None
              for name, file in shown.items()}
    return {"settings": stage_settings(ctx, REPORT_KEYS), "inputs": inputs}


def report_run(ctx: RunContext) -> Path:
    """results/report.md, and beside it report.json: the fingerprint of what the report shows (`mpd run` reads it)."""
    from pipeline.report import build_report

    path = build_report(ctx)
    write_json_atomic(ctx.results_dir / "report.json", {"report": path.name, "fingerprint": report_fingerprint(ctx),
                                                        **ctx.provenance()})
    return path


def report_command(config: str, overrides: list[str], run_dir: Path | None, device: str) -> Path:
    return report_run(open_run(config, overrides, run_dir, device))


# ------------------------------------------------------------------------------------------------
#                                      mpd rollout
# ------------------------------------------------------------------------------------------------

def rollout_command(model: str, episode: int, out: Path, config: str, overrides: list[str], run_dir: Path | None,
                    split: str, horizon: int, gamma: float | None, lam: float | None, export: Path | None,
                    device: str) -> Path:
    """Roll episode row `episode` of `split` out and render it beside ground truth; optionally export meshes."""
    from dataset.loader import EpisodeDataset
    from pipeline.outputs import check_output_dir, check_output_file

    if model not in MODEL_NAMES:
        raise ValueError(f"unknown model {model!r}; choose one of {', '.join(MODEL_NAMES)}")
    out = check_output_file(out, "--out", (".gif",))  # both outputs checked before any rollout or rendering
    if export is not None:
        export = check_output_dir(export, "--export")
    ctx = open_run(config, overrides, run_dir, device)
    if model == "meshpriordit" and (gamma is None or lam is None):
        points = operating_points(ctx.results_dir, ctx.cfg.eval)["balanced"]
        gamma = points["gamma"] if gamma is None else gamma
        lam = points["lambda"] if lam is None else lam
    elif model != "meshpriordit" and (gamma is not None or lam is not None):
        raise ValueError(f"--gamma/--lambda apply to meshpriordit only, not {model!r}")
    require_checkpoints(ctx.run_dir, model)
    dataset = EpisodeDataset(ctx.split_path(split))
    if not 0 <= episode < len(dataset):
        raise ValueError(f"episode {episode} is out of range: the {split} split has {len(dataset)} episodes "
                         f"(0..{len(dataset) - 1})")
    start = ctx.cfg.eval.start_frame
    episodes = ctx.episodes(split, rows=[episode])
    check_horizon(horizon, start, episodes["positions"].shape[1])
    predictor = ctx.predictor(model, gamma, lam, episodes=episodes)
    torch.manual_seed(ctx.cfg.seed)
    pred, target = rollout_episodes(predictor, episodes, horizon, start)
    observed = episodes["positions"][0, start : start + K_HIST].cpu().numpy()             # (K, N, 3)
    pred_frames = np.concatenate([observed, pred[0].cpu().numpy()])                         # (K+T, N, 3)
    true_frames = np.concatenate([observed, target[0].cpu().numpy()])
    actions = episodes["actions"][0, start : start + K_HIST + horizon - 1].cpu().numpy()    # (K+T-1, 3)
    from clothsim.render import render_gif

    episode_id = int(episodes["episode"][0])
    label = model if model != "meshpriordit" else f"meshpriordit (gamma={gamma:g}, lambda={lam:g})"
    title = f"{split} episode {episode_id}"
    metadata = {"model": model, "gamma": gamma, "lambda": lam, "split": split, "row": episode,
                "episode_id": episode_id, "horizon": horizon, "start_frame": start, **ctx.provenance()}
    render_gif([(f"{label}, {title}", pred_frames), (f"ground truth, {title}", true_frames)], ctx.template,
               episodes["grasp_mask"][0].cpu().numpy(), out, actions=actions, metadata=metadata)
    if export is not None:
        export_meshes(pred_frames, ctx.template.faces, export, ctx.cfg.eval.export_format)
    return out


def export_meshes(frames: np.ndarray, faces: np.ndarray, out_dir: Path, fmt: str = "obj") -> list[Path]:
    """One mesh file per frame (frame_000.obj, ...) through trimesh, each written atomically."""
    import trimesh

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, vertices in enumerate(frames):
        mesh = trimesh.Trimesh(vertices=np.asarray(vertices, dtype=np.float64), faces=np.asarray(faces), process=False)
        paths.append(write_atomically(out_dir / f"frame_{i:03d}.{fmt}",
                                      lambda tmp, mesh=mesh: mesh.export(tmp, file_type=fmt)))
    return paths
