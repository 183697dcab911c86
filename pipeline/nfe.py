"""Accuracy against sampling cost: the Residual DiT's rollout error at NFE 2 ... 100, Heun and Euler.

Beyond the paper, which samples with Heun at NFE 100 only. Every row rolls the same episodes out with the same
seeds at one operating point (MinMSE from the validation sweep, else the config's), changing only the ODE solver
and its number of network evaluations per window; a gamma = 0 row (the prior alone, no sampling) gives the cost
every row shares. Writes `<run>/results/nfe_<split>.json` and `nfe_<split>.md`.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from clothsim.fileio import write_json_atomic, write_text_atomic
from clothsim.tasks import TASK_NAMES
from models.flow import solver_steps
from pipeline.distributed import device_name
from pipeline.evaluate import operating_points, score_predictor
from pipeline.metrics import EDGE_UNIT, GLOBAL_UNIT
from pipeline.predictors import MeshPriorDiTPredictor

if TYPE_CHECKING:
    from pipeline.context import RunContext

NFE_GRID = (2, 4, 10, 20, 50, 100)
NFE_SOLVERS = ("heun", "euler")
NFE_TOLERANCE = 0.05  # "within 5 % of NFE 100"


def _timed_score(predictor, episodes, graph, horizon: int, horizons: Sequence[int], task_names, batch_size: int,
                 start_frame: int, seed: int) -> tuple[dict, float]:
    device = episodes["positions"].device
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    t0 = time.perf_counter()
    summary = score_predictor(predictor, episodes, graph.mesh_edges.to(device), graph.rest_lengths.to(device),
                              horizon, horizons, task_names, batch_size, start_frame, seed)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return summary, time.perf_counter() - t0


def nfe_rows(ctx: RunContext, episodes: dict[str, torch.Tensor], gamma: float, lam: float, horizon: int,
             horizons: Sequence[int], nfes: Sequence[int], solvers: Sequence[str], task_names) -> list[dict]:
    """One row per (solver, NFE) plus the prior-only row (NFE 0); each with Global / Edge MSE and seconds."""
    ev = ctx.cfg.eval
    prior, dit = ctx.models.get("prior"), ctx.models.get("residual")
    windows = episodes["positions"].shape[0] * (horizon // 5)
    rows = []
    plan = [("none", 0)] + [(s, n) for s in solvers for n in nfes]
    for solver, nfe in plan:
        steps = 0 if nfe == 0 else solver_steps(solver, nfe)
        predictor = (MeshPriorDiTPredictor(prior, None, ctx.graph, 0.0, 0.0) if nfe == 0 else
                     MeshPriorDiTPredictor(prior, dit, ctx.graph, gamma, lam, steps, solver))
        summary, seconds = _timed_score(predictor, episodes, ctx.graph, horizon, horizons, task_names,
                                        ev.batch_size, ev.start_frame, ctx.cfg.seed)
        rows.append({"solver": solver, "nfe": nfe, "steps": steps, "seconds": seconds,
                     "ms_per_window": 1e3 * seconds / windows,
                     "global_mse": summary["overall"]["global_mse"], "edge_mse": summary["overall"]["edge_mse"]})
    return rows


def fewest_within(rows: list[dict], horizons: Sequence[int], tolerance: float = NFE_TOLERANCE) -> dict:
    """Per solver, the fewest NFE whose Global MSE at every horizon is within `tolerance` of the reference: Heun at
    the largest NFE of the grid (the paper's NFE 100)."""
    heun = [r for r in rows if r["solver"] == "heun"]
    if not heun:
        return {}
    ref = max(heun, key=lambda r: r["nfe"])
    out = {}
    for solver in sorted({r["solver"] for r in rows if r["nfe"] > 0}):
        ok = [r["nfe"] for r in rows if r["solver"] == solver and r["nfe"] > 0 and all(
            r["global_mse"][str(h)] <= (1 + tolerance) * ref["global_mse"][str(h)] for h in horizons)]
        out[solver] = min(ok) if ok else None
    return out


def nfe_markdown(result: dict) -> str:
    horizons = result["horizons"]
    lines = [f"# Accuracy against sampling cost ({result['split']} split, {result['episodes']} episodes)", "",
             f"MeshPriorDiT at gamma={result['gamma']:g}, lambda={result['lambda']:g} ({result['point']}); "
             f"Global MSE in 1e-5, Edge-strain MSE in 1e-3; seconds for the whole {max(horizons)}-step rollout of "
             f"every episode on {result['device']} (prior, sampling and composition; the NFE 0 row is the prior "
             "alone, i.e. GNN-Only).", "",
             "| solver | NFE | " + " | ".join(f"{h}-step Global" for h in horizons)
             + f" | {max(horizons)}-step Edge | seconds | ms / window |",
             "|---|---:|" + "---:|" * (len(horizons) + 3)]
    for r in result["rows"]:
        cells = [f"{r['global_mse'][str(h)] / GLOBAL_UNIT:.3f}" for h in horizons]
        cells.append(f"{r['edge_mse'][str(max(horizons))] / EDGE_UNIT:.3f}")
        solver = "prior only" if r["nfe"] == 0 else r["solver"]
        lines.append(f"| {solver} | {r['nfe']} | " + " | ".join(cells)
                     + f" | {r['seconds']:.1f} | {r['ms_per_window']:.2f} |")
    lines.append("")
    ref = max((r["nfe"] for r in result["rows"] if r["solver"] == "heun"), default=None)
    for solver, nfe in result["fewest_within_5pct"].items():
        lines.append(f"- {solver}: " + (f"NFE {nfe} is the fewest within 5 % of Heun NFE {ref} at every horizon."
                                        if nfe is not None else f"no NFE tried is within 5 % of Heun NFE {ref}."))
    return "\n".join(lines) + "\n"


def nfe_study(ctx: RunContext, split: str, horizons: Sequence[int], max_episodes: int,
              nfes: Sequence[int] = NFE_GRID, solvers: Sequence[str] = NFE_SOLVERS, tag: str | None = None) -> Path:
    """Roll out to max(horizons) on `split` (never train), score at `horizons`, write the JSON and markdown
    (results/nfe_<tag>.*, the tag the split by default); returns the markdown path."""
    if split == "train":
        raise ValueError("the NFE study runs on val or test, not on the split the models were fitted to")
    for kind in ("prior", "residual"):
        ctx.models.get(kind)  # FileNotFoundError naming the missing checkpoint before any work
    for solver in solvers:
        for nfe in nfes:
            solver_steps(solver, nfe)
    points = operating_points(ctx.results_dir, ctx.cfg.eval)
    gamma, lam = points["minmse"]["gamma"], points["minmse"]["lambda"]
    if gamma == 0.0:  # the sweep chose no residual: the study still measures the DiT, at full gain
        gamma, lam, point = 1.0, points["minmse"]["lambda"], "gamma = 1 (the sweep's MinMSE point has gamma = 0)"
    else:
        point = f"MinMSE, {points['source']}"
    horizons = sorted(set(horizons))
    episodes = ctx.episodes(split, max_episodes)
    rows = nfe_rows(ctx, episodes, gamma, lam, max(horizons), horizons, nfes, solvers, TASK_NAMES)
    result = {"split": split, "episodes": int(episodes["positions"].shape[0]), "horizons": horizons,
              "gamma": gamma, "lambda": lam, "point": point, "rows": rows,
              "fewest_within_5pct": fewest_within(rows, horizons), "device": device_name(ctx.device),
              "episode_ids": episodes["episode"].cpu().tolist(), **ctx.provenance()}
    results_dir = ctx.results_dir
    results_dir.mkdir(parents=True, exist_ok=True)
    tag = split if tag is None else tag
    write_json_atomic(results_dir / f"nfe_{tag}.json", result)
    md = results_dir / f"nfe_{tag}.md"
    write_text_atomic(md, nfe_markdown(result))
    return md
