"""Where a control step's GPU time goes: per-kernel (and per-memcpy) device time of the simulator's launch sequence.

    python bench/sim_profile.py --device cuda --batch 1024 --steps 3

Runs the launch sequence of `ClothSolver._control_step` eagerly (no CUDA graph, so each launch is timed by Warp's
activity timing, `wp.timing_begin` / `wp.timing_end`) on mid-motion diagonal-fold episodes, sums device time by
kernel name over `--steps` control steps and prints a table (also the device's section of results/profile-sim.md,
bench/provenance.py). Eager launch adds host overhead between kernels but not to the kernels' own times.
"""

from __future__ import annotations

import argparse
import collections
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import warp as wp  # noqa: E402

from bench.provenance import write_results  # noqa: E402
from clothsim.bench import mid_motion_solver  # noqa: E402
from clothsim.config import SimConfig  # noqa: E402
from clothsim.template import grid_template  # noqa: E402


def profile(device: str, batch: int, steps: int, config: SimConfig) -> tuple[list[tuple[str, int, float]], float]:
    """[(name, launches, device seconds)] sorted by time, and the summed device seconds, over `steps` steps."""
    solver = mid_motion_solver(grid_template(), config, batch, device)
    solver._control_step()  # warm-up: module load
    wp.synchronize_device(solver.device)
    wp.timing_begin(cuda_filter=wp.TIMING_ALL)
    for _ in range(steps):
        solver._control_step()
    results = wp.timing_end()
    seconds: dict[str, float] = collections.defaultdict(float)
    launches: dict[str, int] = collections.defaultdict(int)
    for r in results:
        seconds[r.name] += r.elapsed / 1e3  # elapsed is in ms
        launches[r.name] += 1
    rows = sorted(((name, launches[name], s) for name, s in seconds.items()), key=lambda row: -row[2])
    return rows, sum(seconds.values())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--batch", type=int, nargs="+", default=[1024])
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "profile-sim.md")
    args = parser.parse_args()
    wp.config.quiet = True
    config = SimConfig()
    lines = [f"- 40 x 40 cloth, {config.substeps} substeps, candidate lists rebuilt "
             f"{'when moved by the skin' if config.rebuild_when_moved else f'every {config.grid_rebuild_every}'}; eager "
             "launches (no graph); times summed over all launches of a kernel", ""]
    for batch in args.batch:
        rows, total = profile(args.device, batch, args.steps, config)
        if total <= 0:
            print("error: no CUDA activity was timed (Warp's activity timing covers CUDA devices only)",
                  file=sys.stderr)
            return 2
        lines += [f"### batch {batch}", "",
                  f"device time per control step: {1e3 * total / args.steps:.3f} ms "
                  f"(= {batch * args.steps / total:,.0f} env-steps/s if the GPU were never idle)", "",
                  "| kernel / activity | launches per step | ms per step | share |", "|---|---:|---:|---:|"]
        for name, count, s in rows:
            lines.append(f"| {name} | {count / args.steps:.0f} | {1e3 * s / args.steps:.3f} | {100 * s / total:.1f}% |")
        lines.append("")
    text = "\n".join(lines)
    print(text)
    write_results(args.out, "# Simulator: device time per kernel", args.device, [], text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
