"""Where a CPU control step's time goes: the same mid-motion step with one solver stage switched off at a time.

    python -m bench.profile.sim_ablation            # one cloth, one thread; ~1 minute

The CPU runs a whole control step in one serial kernel, so per-kernel timing (bench/profile/sim.py) cannot split it;
instead each variant's SimConfig turns one stage off (or coarsens it) and the difference to the default is that
stage's cost. Times are process CPU time (not wall time: this VM's steal time moves wall clocks by +-20 %), the
median of --repeats rounds of --steps control steps, variants interleaved so drift hits all alike. A variant also
changes the state it steps through (e.g. without the long-range limits the strain limiting works harder), so the
differences are indicative, not additive. Results replace the CPU's section of results/profile-sim-ablation.md
(bench/provenance.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from pathlib import Path

from bench.provenance import write_results
from clothsim.bench import mid_motion_solver
from clothsim.config import SimConfig
from clothsim.template import grid_template

ROOT = Path(__file__).resolve().parents[2]

VARIANTS: dict[str, dict] = {
    "default": {},
    "no strain limiting": {"strain_limit_passes": 0, "strain_limit_post_passes": 0},
    "no strain-limit sweeps after the contacts": {"strain_limit_post_passes": 0},
    "no settle iterations": {"settle_iterations": 0},
    "long-range limits every substep": {"long_range_every": 1},
    "no tethers": {"tethers": False},
    "no long-range limits": {"long_range_hops": ()},
    "no self-collision (no candidates)": {"collision_distance": 1e-5, "collision_skin": 0.0},
    "candidate rebuild every 4 substeps (fixed)": {"rebuild_when_moved": False},
    "candidate skin 3 mm": {"collision_skin": 0.003},
    "20 substeps": {"substeps": 20},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5, help="control steps per round")
    parser.add_argument("--repeats", type=int, default=9, help="rounds (the median is reported)")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "profile-sim-ablation.md")
    args = parser.parse_args()

    template = grid_template()
    solvers = {name: mid_motion_solver(template, dataclasses.replace(SimConfig(), **overrides), 1, "cpu", 1)
               for name, overrides in VARIANTS.items()}
    for solver in solvers.values():
        solver.step()  # warm-up (kernel load)
    times: dict[str, list[float]] = {name: [] for name in solvers}
    for _ in range(args.repeats):
        for name, solver in solvers.items():
            start = time.process_time()
            for _ in range(args.steps):
                solver.step()
            times[name].append((time.process_time() - start) / args.steps)
    base = statistics.median(times["default"])
    rows = ["| variant | ms per control step | default minus variant (ms) |", "|---|---:|---:|"]
    for name, values in times.items():
        median = statistics.median(values)
        rows.append(f"| {name} | {1000 * median:.2f} | {1000 * (base - median):+.2f} |")
    print("\n".join(rows))
    body = "\n".join([
        f"- 40 x 40 cloth, mid-motion diagonal fold; process CPU time, median of {args.repeats} x {args.steps} control "
        "steps", "",
        *rows, "",
        f"At the default one control step costs {1000 * base:.1f} ms of CPU ({1 / base:.0f} env-steps/s per core, "
        "before steal time).",
    ])
    write_results(args.out, "# Simulator: the CPU step with one stage switched off at a time", "cpu",
                  ["one cloth, one thread"], body)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
