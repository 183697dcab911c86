"""Where a CPU control step's time goes, stage by stage, measured inside the serial kernel (no stage switched off).

    python -m bench.profile.sim_stages                 # six scripted episodes (two of each task), one thread; ~30 s
    python -m bench.profile.sim_stages --batch 3 --repeats 5

The CPU runs a whole control step as one launch per episode (`kernels.serial.control_step_serial`), so no outside
timer can split it. This script compiles a copy of `clothsim/kernels/serial.py` whose kernel reads the CPU's time-stamp
counter (`__builtin_readcyclecounter`, a native snippet) around each stage of the substep and around the settle,
summing the cycles per episode into an extra array; the solver launches that copy instead. Unlike
bench/profile/sim_ablation.py nothing is switched off, so every episode runs its own trajectory and the stages add up to the
step. Cycles are turned into time at the counter's nominal rate (the kernel's `cpu MHz`); the fastest of --repeats
replays of the whole episodes is shown. The copy is made by inserting the stamps before fixed lines of the kernel:
when those lines change, the script stops with the line it could not find. Results replace the CPU's section of
results/profile-sim-stages.md (bench/provenance.py).
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import warp as wp

import clothsim.solver as solver_module
from bench.provenance import write_results
from clothsim.bench import episode_solver, step_episodes
from clothsim.config import SimConfig
from clothsim.simulate import episode_actions, reset_to_plans
from clothsim.tasks import TASK_NAMES
from clothsim.template import grid_template

ROOT = Path(__file__).resolve().parents[2]

STAMP = '''@wp.func_native("""
long long now_ = (long long)__builtin_readcyclecounter();
t[slot] = t[slot] + now_ * sign;
""")
def stamp(t: wp.array(dtype=wp.int64), slot: int, sign: int):
    ...


'''
# (line of control_step_serial a stamp goes before, [(stage, -1 start / +1 stop)], indent)
MARKS = [
    ("        for p in range(first, stop):\n            predict_particle", [(0, -1)], 8),
    ("        for _it in range(iterations):", [(0, 1), (1, -1)], 8),
    ("            if k % long_every == 0:", [(1, 1), (2, -1)], 12),
    ("        for p in range(first, stop):\n            tether_particle", [(2, 1), (3, -1)], 8),
    ("        swept = wp.int32(1)  # edges the last sweep moved", [(3, 1), (4, -1)], 8),
    ("        rebuild_episode_if_due(b, x_pred", [(4, 1), (5, -1)], 8),
    ("        for p in range(first, stop):\n            contact_particle", [(5, 1), (6, -1)], 8),
    ("        swept = wp.int32(1)  # the contacts", [(6, 1), (7, -1)], 8),
    ("        # The contact pass reads", [(7, 1)], 8),
    ("    # ---- settle", [(8, -1)], 4),
]
STAGES = ["predict", "distance constraints", "long-range limits", "tethers", "strain sweep before contacts",
          "candidate rebuilds", "contacts + ground", "strain sweep after contacts + finish", "settle (+ its rebuild)"]
SLOTS = 16
PREAMBLE = """# Simulator CPU step by stage

`python -m bench.profile.sim_stages`: the serial CPU kernel instrumented with the time-stamp counter around each stage
(see the script's docstring), over whole scripted episodes; ms per control step of one episode, the fastest of
the repeats. Nothing is switched off, so the stages add up to the step (the rest: the anchor copy and the copy
back of each substep's result)."""


def instrumented_kernels(source: str) -> str:
    """The serial kernel module's source with `prof` stamps around the kernel's stages."""
    source = source.replace("wp.set_module_options(", STAMP + "wp.set_module_options(", 1)
    start = source.index("def control_step_serial(")
    head, body = source[:start], source[start:]
    signature_end = body.index("):\n")
    body = body[:signature_end] + "prof: wp.array(dtype=wp.int64),\n" + body[signature_end:]
    for line, stamps, indent in MARKS:
        at = body.find(line)
        if at < 0:
            raise SystemExit(f"error: kernels.serial.control_step_serial no longer has the line {line.strip()!r}: "
                             "update bench/profile/sim_stages.py MARKS")
        body = body[:at] + "".join(" " * indent + f"stamp(prof, b * {SLOTS} + {s}, {sign})\n"
                                   for s, sign in stamps) + body[at:]
    return head + body.rstrip("\n") + f"\n    stamp(prof, b * {SLOTS} + 8, 1)\n"


def counter_hz() -> float:
    """The time-stamp counter's rate: the nominal clock Linux reports (constant_tsc)."""
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("cpu MHz"):
            return float(line.split(":")[1]) * 1e6
    raise SystemExit("error: no 'cpu MHz' in /proc/cpuinfo to convert time-stamp counts")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=6, help="episodes (tasks cycling), stepped by one thread")
    parser.add_argument("--repeats", type=int, default=3, help="replays of the whole episodes; the fastest is shown")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "profile-sim-stages.md")
    args = parser.parse_args()
    if args.batch < 1 or args.repeats < 1:
        raise SystemExit("error: --batch and --repeats must be positive")

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "kernels_staged.py"
        path.write_text(instrumented_kernels((ROOT / "clothsim" / "kernels" / "serial.py").read_text()))
        spec = importlib.util.spec_from_file_location("kernels_staged", path)
        staged = importlib.util.module_from_spec(spec)
        sys.modules["kernels_staged"] = staged
        spec.loader.exec_module(staged)
        wp.load_module(staged, device="cpu")
    solver_module.serial = staged  # the solver launches the instrumented serial kernel
    record = solver_module.ClothSolver._record
    prof = wp.zeros(args.batch * SLOTS, dtype=wp.int64, device="cpu")

    def record_with_prof(self, key, kernel, dim, inputs, outputs=()):
        if kernel is staged.control_step_serial:
            inputs = [*inputs, prof]
        return record(self, key, kernel, dim, inputs, outputs)

    solver_module.ClothSolver._record = record_with_prof
    config = SimConfig()
    solver, plans = episode_solver(grid_template(), config, np.arange(args.batch), "cpu")
    actions = episode_actions(plans, solver.device)
    reset_to_plans(solver, plans)
    step_episodes(solver, actions, 1)  # warm-up
    steps = config.num_actions
    best = None
    for _ in range(args.repeats):
        reset_to_plans(solver, plans)
        prof.zero_()
        start = time.perf_counter()
        step_episodes(solver, actions, steps)
        wall = time.perf_counter() - start
        if best is None or wall < best[0]:
            best = (wall, prof.numpy().reshape(args.batch, SLOTS)[:, :len(STAGES)].astype(np.float64),
                    solver.rebuild_counts() / steps)
    wall, cycles, rebuilds = best
    ms = cycles / counter_hz() / steps * 1e3  # (B, stages) ms per control step
    tasks = [TASK_NAMES[i % 3] for i in range(args.batch)]  # episode_solver: task = episode id % 3
    header = "| stage | " + " | ".join(tasks) + " | mean |"
    lines = [header, "|---|" + "---:|" * (len(tasks) + 1)]
    for k, name in enumerate(STAGES):
        lines.append(f"| {name} | " + " | ".join(f"{v:.2f}" for v in ms[:, k]) + f" | {ms[:, k].mean():.2f} |")
    lines.append("| **sum of stages** | " + " | ".join(f"{v:.2f}" for v in ms.sum(1)) + f" | {ms.sum(1).mean():.2f} |")
    lines.append("| candidate rebuilds per step | " + " | ".join(f"{v:.1f}" for v in rebuilds)
                 + f" | {rebuilds.mean():.1f} |")
    body = "\n".join(lines) + (f"\n\nWall time of the replay: {wall / steps / args.batch * 1e3:.2f} ms per control "
                               f"step of one episode (one thread).")
    print(body)
    write_results(args.out, PREAMBLE, "cpu", [], body)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
