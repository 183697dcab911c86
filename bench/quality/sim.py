"""Issue #2's physics criteria over many scripted episodes: worst edge strain, its 99th percentile, closest pair.

    python -m bench.quality.sim                          # seeds 3 (the tests' default episodes), 5, 100-104
    python -m bench.quality.sim --seeds 3 5 --device cuda

Every seed runs the three tasks (corner-to-side fold, diagonal fold, vertical lift) at the default physics on the
default 40 x 40 cloth. Per episode: valid (or the reject reason), the worst |strain| of any edge in any frame (the
issue asks < 10 %), the 99th percentile and median, and the closest pair the self-collision must space, in collision
distances (1 = exactly the collision distance). Results replace the device's section of results/sim-quality.md
(bench/provenance.py).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from bench.provenance import write_results
from clothsim import TASK_NAMES, SimConfig, simulate
from clothsim.template import grid_template
from clothsim.validity import episode_figures

ROOT = Path(__file__).resolve().parents[2]

PREAMBLE = """# Simulator physics over scripted episodes

Issue #2's criteria on the default 40 x 40 cloth at the default physics (`bench/quality/sim.py`): the worst edge
strain |l - L| / L of any edge in any frame (target < 10 %), its 99th percentile and median, and the closest pair of
particles the self-collision must space (material distance >= 2 collision distances), in collision distances."""


def quality_rows(seeds: list[int], device: str, threads: int) -> list[dict]:
    template, config = grid_template(), SimConfig()
    rows = []
    start = time.perf_counter()
    for seed in seeds:
        episodes = simulate([0, 1, 2], seed=seed, template=template, config=config, device=device,
                            tasks=[0, 1, 2], threads=threads)
        simulated = time.perf_counter()
        for b in range(len(episodes)):
            rows.append({"seed": seed, "task": TASK_NAMES[int(episodes.task[b])], "valid": bool(episodes.valid[b]),
                         "reason": episodes.reject_reason[b],
                         **episode_figures(episodes.positions[b], template, config)})
        # a line per seed: a run stopped by a timeout still shows how far it got and where the time went
        print(f"seed {seed}: simulated by {simulated - start:.1f} s, figures by {time.perf_counter() - start:.1f} s",
              flush=True)
    return rows


def render(rows: list[dict]) -> str:
    lines = ["| seed | task | valid | worst strain | p99 | median | closest pair |", "|---:|---|---|---:|---:|---:|---:|"]
    for r in rows:
        valid = "yes" if r["valid"] else f"no: {r['reason']}"
        lines.append(f"| {r['seed']} | {r['task']} | {valid} | {r['worst_strain']:.4f} | {r['p99_strain']:.3f} | "
                     f"{r['median_strain']:.4f} | {r['closest']:.2f} |")
    worst = np.array([r["worst_strain"] for r in rows])
    closest = np.array([r["closest"] for r in rows])
    lines += ["", f"Worst strain < 10 %: {int((worst < 0.10).sum())} of {len(rows)} episodes (worst of all "
              f"{worst.max():.4f}, median episode {np.median(worst):.4f}); closest pair >= 0.75 collision distances: "
              f"{int((closest >= 0.75).sum())} of {len(rows)}; valid: {sum(r['valid'] for r in rows)} of {len(rows)}."]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[3, 5, 100, 101, 102, 103, 104])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=2, help="CPU solver threads")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "sim-quality.md")
    args = parser.parse_args()
    threads = args.threads if args.device == "cpu" else 1
    try:
        rows = quality_rows(args.seeds, args.device, threads)
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None
    body = render(rows)
    print(body)
    write_results(args.out, PREAMBLE, args.device, [], body)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
