"""Does a mesh prior trained on more episodes roll out better? The priors of several finished runs of one data
generator (same seed, simulator and template, different episode counts), scored on the same test episodes, none of
which any of them trained or validated on.

Episodes are a pure function of (generator seed, episode id), so a run with more episodes holds every episode of a
smaller one, but its split shuffles them: the smaller run's test episodes may be the larger one's training episodes.
The script takes the test split of the last run, drops every episode id that is in any run's train or val split,
keeps a task-balanced subset and rolls each prior out from frame 0 (GNN-Only, as `mpd evaluate`), beside Hold-still
and Constant-velocity; Global MSE in 1e-5 m^2 averaged over rollout steps 1..h, as the report's Table 1.

    python -m experiments.prior_data_size --runs runs/cpu-750 runs/cpu

writes results/studies/prior-data-size.md. It runs on the CPU.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from bench.provenance import write_results
from clothsim.tasks import TASK_NAMES
from dataset.loader import EpisodeDataset, load_split_template
from models.graph import MeshGraph
from pipeline.evaluate import evaluate_methods
from pipeline.predictors import build_predictor
from pipeline.rollout import select_episodes
from pipeline.training_stages import load_run_checkpoint, model_from_checkpoint, splits_dir

ROOT = Path(__file__).resolve().parents[1]

UNIT = 1e-5  # m^2
# What makes episode id e the same episode in two runs: the generator's seed and tasks, the simulator, the template.
GENERATOR_KEYS = (("generate", "seed"), ("generate", "tasks"), ("sim",), ("template",))


class OnePrior:
    """The `models` build_predictor wants, holding one run's trained prior."""

    def __init__(self, prior: torch.nn.Module):
        self.prior = prior

    def get(self, kind: str) -> torch.nn.Module:
        if kind != "prior":
            raise ValueError(f"only the prior is loaded here, not {kind!r}")
        return self.prior


def generator_settings(config: dict) -> dict:
    """The settings of a checkpoint's config that decide what episode id e is."""
    out = {}
    for keys in GENERATOR_KEYS:
        value = config
        for key in keys:
            value = value.get(key) if isinstance(value, dict) else None
        out[".".join(keys)] = value
    return out


def unseen_rows(test_ids: np.ndarray, seen: set[int]) -> np.ndarray:
    """Rows of the test split whose episode id no run trained or validated on."""
    return np.flatnonzero([int(e) not in seen for e in test_ids])


def split_ids(run_dir: Path, split: str) -> set[int]:
    return {int(e) for e in EpisodeDataset(splits_dir(run_dir) / f"{split}.zarr").episode_ids}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=Path, nargs="+", required=True, help="finished run directories")
    parser.add_argument("--episodes", type=int, default=150, help="test episodes scored (task-balanced)")
    parser.add_argument("--horizons", type=int, nargs="+", default=[5, 15, 20, 35])
    parser.add_argument("--batch", type=int, default=60)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "studies" / "prior-data-size.md")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.batch < 1 or min(args.horizons) < 1:
        print("error: --episodes, --batch and every horizon must be positive", file=sys.stderr)
        return 2
    try:
        template = load_split_template(splits_dir(args.runs[-1]))
        graph = MeshGraph.from_template(template, "cpu")
        priors, generators, seen, train_counts = {}, {}, set(), {}
        for run_dir in args.runs:
            ckpt, path = load_run_checkpoint(run_dir, "prior", graph)  # read once, checked as load_trained does
            generators[run_dir] = generator_settings(ckpt["config"])
            priors[run_dir] = model_from_checkpoint(ckpt, path, "prior", graph)
            train = split_ids(run_dir, "train")
            train_counts[run_dir] = len(train)
            seen |= train | split_ids(run_dir, "val")
        test = EpisodeDataset(splits_dir(args.runs[-1]) / "test.zarr")
    except (FileNotFoundError, ValueError, KeyError) as exc:
        print(f"error: {exc}".splitlines()[0], file=sys.stderr)
        return 2
    first = generators[args.runs[0]]
    for run_dir, settings in generators.items():
        differ = sorted(k for k in first if settings[k] != first[k])
        if differ:
            print(f"error: {run_dir} was generated with other {', '.join(differ)} than {args.runs[0]}: its episode "
                  "ids are other episodes", file=sys.stderr)
            return 2
    rows = unseen_rows(test.episode_ids, seen)
    rows = rows[select_episodes(test.tasks[rows], args.episodes, len(TASK_NAMES))]
    if len(rows) == 0:
        print(f"error: every test episode of {args.runs[-1]} is in some run's train or val split", file=sys.stderr)
        return 2
    episodes = test.as_tensors("cpu", rows=rows)
    predictors = {"Hold-still": build_predictor("hold", None, graph), "Constant-velocity": build_predictor("cv", None,
                                                                                                          graph)}
    for run_dir, prior in priors.items():
        predictors[f"GNN-Only, `{run_dir}` ({train_counts[run_dir]} training episodes)"] = build_predictor(
            "gnn", OnePrior(prior), graph)
    scores = evaluate_methods(predictors, episodes, graph, args.horizons, TASK_NAMES, args.batch)
    for label, summary in scores.items():
        print(label, [round(summary["overall"]["global_mse"][str(h)] / UNIT, 3) for h in args.horizons], flush=True)

    hold = scores["Hold-still"]["overall"]["global_mse"]
    ratio = 15 in args.horizons  # the target is read at 15 steps
    heads = [f"{h}-step" for h in args.horizons] + (["15-step / Hold-still"] if ratio else [])
    table = ["| predictor | " + " | ".join(heads) + " |", "|---|" + "---:|" * len(heads)]
    for label, summary in scores.items():
        g = summary["overall"]["global_mse"]
        cells = [f"{g[str(h)] / UNIT:.3f}" for h in args.horizons] + ([f"{g['15'] / hold['15']:.3f}"] if ratio else [])
        table.append(f"| {label} | " + " | ".join(cells) + " |")
    tasks = np.bincount(episodes["task"].numpy(), minlength=len(TASK_NAMES))
    body = "\n".join([
        f"- test episodes: {len(rows)} of the {len(test)} in `{args.runs[-1]}`'s test split that no run trained or "
        f"validated on ({', '.join(f'{n} {t}' for n, t in zip(tasks, TASK_NAMES, strict=True))}), rolled out from frame 0",
        "- Global MSE in 1e-5 m^2, mean over rollout steps 1..h",
        "",
        *table,
    ])
    preamble = "# Mesh priors trained on more episodes, on the same unseen test episodes\n\n" + __doc__.split(
        "\n\n    python")[0]
    write_results(args.out, preamble, "cpu", [" vs ".join(str(r) for r in args.runs)], body, argv)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
