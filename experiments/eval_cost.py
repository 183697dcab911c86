"""What evaluating published weights costs on this machine: seconds per rollout window of each method, measured on
synthetic windows with the real checkpoints, and the sweep + evaluation of the config extrapolated from them.

    python -m experiments.eval_cost                                  # results/h100's weights on this CPU
    python -m experiments.eval_cost --results results/cpu --config cpu --device cpu

A rollout window's cost does not depend on the values it is fed (fixed solver steps), so timing synthetic windows
(bench/synthetic.py) measures what `mpd sweep` and `mpd evaluate` spend per window; their totals are that times the
windows they roll out (episodes x horizon / 5 per method or grid point). Data generation and loading are not
counted. Results replace this device's section of results/studies/eval-cost.md (bench/provenance.py).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from bench.provenance import write_results
from bench.synthetic import synthetic_windows
from clothsim.template import grid_template
from dataset.windows import H_FUTURE
from models.graph import MeshGraph
from pipeline.checkpoint import load_model_checkpoint
from pipeline.config import load_config
from pipeline.predictors import DDPMPredictor, MeshPriorDiTPredictor
from pipeline.training_stages import model_from_checkpoint

ROOT = Path(__file__).resolve().parents[1]

TITLE = "# Evaluation cost of published weights"


def load_published(results: Path, kind: str, graph: MeshGraph, device: torch.device) -> torch.nn.Module:
    """The EMA weights of results/<name>/checkpoints/<kind>.pt in a model built from the config they record."""
    path = results / "checkpoints" / f"{kind}.pt"
    return model_from_checkpoint(load_model_checkpoint(path, kind, graph.template_hash), path, kind, graph, device)


def seconds_per_window(predictor, batch: dict[str, torch.Tensor], repeats: int) -> float:
    with torch.no_grad():
        predictor.predict(batch)  # warm-up
        start = time.perf_counter()
        for _ in range(repeats):
            predictor.predict(batch)
    return (time.perf_counter() - start) / (repeats * batch["hist"].shape[0])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", type=Path, default=ROOT / "results" / "h100")
    parser.add_argument("--config", default="h100", help="the config whose sweep and evaluation are extrapolated")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch", type=int, default=4, help="windows per timed call")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--threads", type=int, default=0, help="CPU intra-op threads (0 = torch default)")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "studies" / "eval-cost.md")
    args = parser.parse_args()
    missing = [k for k in ("prior", "residual", "ddpm") if not (args.results / "checkpoints" / f"{k}.pt").is_file()]
    if missing:
        raise SystemExit(f"error: {args.results}/checkpoints lacks {', '.join(f'{k}.pt' for k in missing)}")
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = load_config(args.config)
    ev = cfg.eval
    device = torch.device(args.device)
    template = grid_template(cfg.template.nx, cfg.template.ny, cfg.template.spacing)
    graph = MeshGraph.from_template(template, device)
    prior, residual, ddpm = (load_published(args.results, k, graph, device) for k in ("prior", "residual", "ddpm"))
    batch = synthetic_windows(template, args.batch, device)
    per_window = {
        "GNN-Only": seconds_per_window(MeshPriorDiTPredictor(prior, None, graph, 0.0, 0.0), batch, args.repeats),
        f"MeshPriorDiT (Heun, {ev.residual_steps} steps)": seconds_per_window(
            MeshPriorDiTPredictor(prior, residual, graph, 1.0, 0.8, ev.residual_steps), batch, args.repeats),
        f"DiT-DDPM ({ev.ddpm_steps} DDIM steps)": seconds_per_window(DDPMPredictor(ddpm, ev.ddpm_steps), batch,
                                                                     args.repeats),
    }
    gnn, mpd, dd = per_window.values()
    eval_windows = ev.max_episodes * (max(ev.horizons) // H_FUTURE)      # per method
    sweep_windows = ev.sweep_max_episodes * (ev.sweep_horizon // H_FUTURE)
    grid = [(g, lam) for g in ev.gammas for lam in ev.lambdas]
    sampled = sum(g != 0.0 for g, _ in grid)                              # gamma = 0 is one GNN-Only rollout
    sweep_rollouts = sampled + (len(grid) > sampled)
    sweep_s = sweep_windows * (sampled * mpd + (len(grid) > sampled) * gnn)
    evaluate_s = eval_windows * (gnn + 2 * mpd + dd)                     # GNN-Only, Balanced, MinMSE, DiT-DDPM
    shown = args.results.resolve().relative_to(ROOT) if args.results.resolve().is_relative_to(ROOT) else args.results
    lines = [f"- weights: `{shown}/checkpoints` (prior, residual, ddpm); config `{args.config}`: sweep {len(grid)} points x "
             f"{ev.sweep_max_episodes} episodes x {ev.sweep_horizon} steps, evaluation {ev.max_episodes} episodes x "
             f"{max(ev.horizons)} steps; {args.batch} windows per timed call, {torch.get_num_threads()} threads", "",
             "| method | seconds per window | windows / s |", "|---|---:|---:|"]
    lines += [f"| {name} | {s:.3f} | {1 / s:.2f} |" for name, s in per_window.items()]
    lines += ["", "| stage | windows | estimated hours |", "|---|---:|---:|",
              f"| `mpd sweep` | {sweep_windows * sweep_rollouts:,} | {sweep_s / 3600:.1f} |",
              f"| `mpd evaluate` | {eval_windows * 4:,} | {evaluate_s / 3600:.1f} |",
              "", "Extrapolated from the measured seconds per window (the rollouts' cost does not depend on the data); "
              "data generation, loading and the NFE study (`mpd nfe`) are not counted."]
    preamble = TITLE + "\n\n" + __doc__.split("\n\n", 2)[2].strip()
    title = write_results(args.out, preamble, args.device, [], "\n".join(lines))
    print("\n".join(lines))
    print(f"wrote {args.out} ({title})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
