"""Simulator throughput: environment-steps/s, particle-substeps/s and estimated memory traffic, per batch size.

    python -m bench.sim --device cpu                        # batch 1, 2 and 8 of the 40 x 40 cloth, all cores
    python -m bench.sim --device cuda --batch 1 1024 4096   # on the GPU machine
    python -m bench.sim --device cuda --batch 4096 --batch-grid hash counting   # both candidate grids

Each batch size runs `clothsim.bench.run_benchmark`: one untimed warm-up control step (kernel load, CUDA graph
capture), then `--repeats` times: the batch's scripted episodes (tasks cycling over the three) reset to their start
and their first `--steps` control steps (default: all 37) timed; the median is reported. The device's section of
results/bench-sim.md (bench/provenance.py: keyed by the device's name) is replaced, so CPU and GPU sections live side
by side.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import warp as wp

from bench.provenance import cpu_jiffies, device_name, steal_share, write_results
from clothsim.bench import run_benchmark
from clothsim.config import SimConfig
from clothsim.solver import BATCH_GRIDS
from clothsim.template import grid_template

ROOT = Path(__file__).resolve().parents[1]

TITLE = "# Simulator throughput"
INTRO = """\
One environment step = one 0.08 s control step of one cloth (`ClothSolver.step`, a replayed CUDA graph on GPUs), timed
over whole scripted episodes (tasks cycling over the batch) as dataset generation runs them.
Warm-up (kernel load, CUDA graph capture) is excluded; each batch is timed `repeats` times, the median is shown
(best in brackets). Memory traffic is the model in `clothsim/bench.py` (`traffic_per_control_step`): bytes of the
per-particle and per-constraint arrays each launch reads and writes, every element once per launch; neighbour reads
are counted as cache hits. It is an effective bandwidth, compared with the card's peak DRAM bandwidth. Candidate
rebuilds: per cloth and control step (of 40 substeps), when the displacement since the last one spans the skin
(`SimConfig.rebuild_when_moved`). Grid: where a rebuild
finds the candidates (`ClothSolver`): `episode`, a dense grid per episode (the CPU's serial schedule); `hash`, one
`wp.HashGrid` over the batch built before every contact pass; `counting`, a counting-sorted cell table of the due
episodes only (`clothsim/kernels/counting_grid.py`). CPU steal: the share
of the machine's CPU time the hypervisor gave to other guests while the batch ran (/proc/stat); on a shared VM the
same code's rates vary run to run by tens of percent, and more so with steal.

Targets (issue #2), default 40 x 40 cloth: >= 100 env-steps/s on the 2-core CPU (all its cores: `--threads`);
>= 10,000 env-steps/s on one H100 with a batch >= 1,024. Reference: SoftGym (FleX) runs ~55 env-steps/s on an RTX 3080.
"""
CPU_TARGET, GPU_TARGET, GPU_TARGET_BATCH = 100.0, 10_000.0, 1024
DATA_ENGINE_TARGET, DATA_ENGINE_BATCH = 30_000.0, 4096
# Peak DRAM bandwidth (bytes/s) by device-name fragment, most specific first.
PEAK_BANDWIDTH = (("H100 PCIe", 2.0e12), ("H100 NVL", 3.9e12), ("H100", 3.35e12), ("H200", 4.8e12),
                  ("A100-SXM4-80GB", 2.04e12), ("A100", 1.555e12), ("RTX 3080", 0.76e12))


def peak_bandwidth(name: str) -> float | None:
    return next((bw for fragment, bw in PEAK_BANDWIDTH if fragment in name), None)


# ------------------------------------------------------------------------------------------------
#                                      Results file
# ------------------------------------------------------------------------------------------------

def format_section(results: list[dict], args: argparse.Namespace) -> str:
    first = results[0]
    device, name = first["device"], device_name(first["device"])
    peak = peak_bandwidth(name) if device != "cpu" else None
    load = os.getloadavg()
    nx, ny = args.grid
    lines = [
        f"- template: {nx} x {ny} grid, {first['num_vertices']} vertices, {first['num_constraints']} distance "
        f"constraints, {first['num_limit_pairs']} long-range limits; {first['substeps']} substeps x {first['iterations']} sweep(s) per control step",
        f"- load average while measuring (1, 5, 15 min): {load[0]:.2f}, {load[1]:.2f}, {load[2]:.2f}"
        + (f" — the machine was shared with other jobs ({os.cpu_count()} cores): rates are lower bounds"
           if load[0] > 2 else ""),
        "",
        "| batch | grid | threads | steps x repeats | env-steps/s (best) | particle-substeps/s | est. traffic GB/s"
        + (" | % of peak |" if peak else " |") + " candidate rebuilds per step | CPU steal % | warm-up s |",
        "|---:|---|---:|---:|---:|---:|---:|" + ("---:|" if peak else "") + "---:|---:|---:|",
    ]
    for r in results:
        row = (f"| {r['batch']} | {r['grid']} | {r['threads']} | {r['steps']} x {r['repeats']} | "
               f"{r['env_steps_per_s']:,.1f} "
               f"({r['env_steps_per_s_best']:,.1f}) | {r['particle_substeps_per_s']:.3e} | "
               f"{r['memory_traffic_gb_per_s']:.2f} |")
        if peak:
            row += f" {100 * r['memory_traffic_gb_per_s'] * 1e9 / peak:.1f} |"
        steal = "n/a" if r["cpu_steal"] is None else f"{100 * r['cpu_steal']:.1f}"
        lines.append(row + f" {r['rebuilds_per_step']:.2f} | {steal} | {r['warmup_seconds']:.2f} |")

    lines += ["", target_line(results, device, (nx, ny))]
    for batch in sorted({r["batch"] for r in results}):
        same = [r for r in results if r["batch"] == batch]
        if len(same) > 1:
            alike = len({r["final_positions_sha256"] for r in same}) == 1
            lines.append(f"Batch {batch:,}: the {', '.join(r['grid'] for r in same)} grids ended "
                         + ("bit for bit alike (the same contacts found)." if alike else
                            "in DIFFERENT states: they did not find the same contacts."))
    biggest = max(results, key=lambda r: (r["batch"], r["env_steps_per_s"]))
    traffic = biggest["bytes_per_control_step"]
    lines += ["", f"Estimated bytes per control step at batch {biggest['batch']} (MB):", "",
              "| " + " | ".join(traffic) + " |", "|" + "---:|" * len(traffic),
              "| " + " | ".join(f"{v / 1e6:.2f}" for v in traffic.values()) + " |"]
    if peak:
        lines += ["", f"Peak DRAM bandwidth assumed for {name}: {peak / 1e12:.2f} TB/s."]
    return "\n".join(lines)


def target_line(results: list[dict], device: str, grid: tuple[int, int]) -> str:
    if tuple(grid) != (40, 40):
        return "Targets apply to the default 40 x 40 cloth; not assessed for this template."
    if device == "cpu":
        # Judged on batches holding all three tasks (tasks cycle over the batch: a batch of 2 has no lift).
        mixed = [r for r in results if r["batch"] >= 3] or results
        best = max(mixed, key=lambda r: r["env_steps_per_s"])
        verdict = "met" if best["env_steps_per_s"] >= CPU_TARGET else "NOT met"
        line = (f"CPU target >= {CPU_TARGET:.0f} env-steps/s on this machine: {verdict} "
                f"({best['env_steps_per_s']:,.1f} at batch {best['batch']} on {best['threads']} thread(s)")
        one = [r for r in results if r["batch"] == 1]
        return line + (f"; one cloth alone: {one[0]['env_steps_per_s']:,.1f})." if one else ").")
    big = [r for r in results if r["batch"] >= GPU_TARGET_BATCH]
    if not big:
        return f"GPU target (>= {GPU_TARGET:,.0f} env-steps/s at batch >= {GPU_TARGET_BATCH}): not measured."
    best = max(big, key=lambda r: r["env_steps_per_s"])
    verdict = "met" if best["env_steps_per_s"] >= GPU_TARGET else "NOT met"
    line = (f"GPU target >= {GPU_TARGET:,.0f} env-steps/s at batch >= {GPU_TARGET_BATCH}: {verdict} "
            f"({best['env_steps_per_s']:,.0f} at batch {best['batch']}, {best['grid']} grid; SoftGym ~55 on an RTX "
            "3080).")
    at_4096 = [r for r in results if r["batch"] == DATA_ENGINE_BATCH]
    if at_4096:
        top = max(at_4096, key=lambda r: r["env_steps_per_s"])
        verdict = "met" if top["env_steps_per_s"] >= DATA_ENGINE_TARGET else "NOT met"
        line += (f" Data-engine target (issue #20) >= {DATA_ENGINE_TARGET:,.0f} at batch {DATA_ENGINE_BATCH:,}: "
                 f"{verdict} ({top['env_steps_per_s']:,.0f}, {top['grid']} grid).")
    return line


# ------------------------------------------------------------------------------------------------
#                                      Main
# ------------------------------------------------------------------------------------------------

def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    parser.add_argument("--batch", type=int, nargs="+", default=None,
                        help="cloths per launch, several allowed (default: 1 2 8 on cpu, 1 256 1024 4096 on cuda)")
    parser.add_argument("--steps", type=int, default=None,
                        help="timed control steps of each episode from its start (default: all of them, 37)")
    parser.add_argument("--repeats", type=int, default=3, help="timings per batch size; the median is reported")
    parser.add_argument("--threads", type=int, default=None,
                        help="CPU threads, each stepping its share of the batch (default: all cores on cpu, capped "
                             "at the batch; 1 on cuda)")
    parser.add_argument("--grid", type=int, nargs=2, default=(40, 40), metavar=("NX", "NY"), help="cloth grid size")
    parser.add_argument("--batch-grid", nargs="+", choices=BATCH_GRIDS, default=None,
                        help="the parallel schedule with these candidate grids, each batch with each "
                             "(default: the device's own schedule)")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "bench-sim.md")
    args = parser.parse_args(argv)
    cuda = args.device != "cpu"
    args.batch = args.batch or ([1, 256, 1024, 4096] if cuda else [1, 2, 8])
    args.threads = args.threads or (1 if cuda else os.cpu_count() or 1)
    if min(args.batch) < 1 or (args.steps is not None and args.steps < 1) or args.repeats < 1 or args.threads < 1:
        parser.error("--batch, --steps, --repeats and --threads must be positive")
    if cuda and args.threads > 1:
        parser.error("--threads splits a batch over CPU cores; on cuda raise --batch instead")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    wp.config.quiet = True
    template = grid_template(*args.grid)
    results = []
    options = ([{}] if args.batch_grid is None
               else [{"episode_grids": False, "batch_grid": grid} for grid in args.batch_grid])
    for batch, option in ((b, o) for b in args.batch for o in options):
        jiffies = cpu_jiffies()
        try:
            r = run_benchmark(args.device, batch, args.steps, template=template, config=SimConfig(),
                              repeats=args.repeats, threads=min(args.threads, batch), **option)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        r["cpu_steal"] = steal_share(jiffies, cpu_jiffies())
        results.append(r)
        print(f"{r['device']} batch {batch:>5} {r['grid']:>8} x{r['threads']} threads: "
              f"{r['env_steps_per_s']:>10,.1f} env-steps/s  "
              f"{r['particle_substeps_per_s']:.3e} particle-substeps/s  "
              f"{r['memory_traffic_gb_per_s']:8.2f} GB/s (est.)  warm-up {r['warmup_seconds']:.2f} s", flush=True)
    grid = "" if tuple(args.grid) == (40, 40) else f"{args.grid[0]} x {args.grid[1]} cloth"
    write_results(args.out, f"{TITLE}\n\n{INTRO}", results[0]["device"], [grid], format_section(results, args), argv)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
