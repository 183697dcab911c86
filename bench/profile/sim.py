"""Where a control step's GPU time goes: per-kernel (and per-memcpy) device time of the simulator's launch sequence.

    python -m bench.profile.sim --device cuda --batch 1024 --steps 3

Runs the launch sequence of `ClothSolver._control_step` eagerly (no CUDA graph, so each launch is timed by Warp's
activity timing, `wp.timing_begin` / `wp.timing_end`) on mid-motion diagonal-fold episodes, sums device time by
kernel name over `--steps` control steps and prints a table (also the device's section of results/profile-sim.md,
bench/provenance.py). Eager launch adds host overhead between kernels but not to the kernels' own times.

    python -m bench.profile.sim --query-work --device cpu --batch 256 --tile 4 --steps 2

prints instead (writes nothing) the candidate query's work per query and how many episodes each rebuild pass flags
(`query_work`): counts that predict the GPU cost of `collect_candidates` on any device, the CPU included.
"""

from __future__ import annotations

import argparse
import collections
import sys
from pathlib import Path

import numpy as np
import warp as wp

from bench.provenance import write_results
from clothsim.bench import mid_motion_solver
from clothsim.config import SimConfig
from clothsim.simulate import reset_to_plans
from clothsim.solver import ClothSolver, grid_cloth_offsets, hash_grid_dims
from clothsim.tasks import plan_episode
from clothsim.template import grid_template

ROOT = Path(__file__).resolve().parents[2]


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


# ------------------------------------------------------------------------------------------------
#                                      Candidate-query work (device independent)
# ------------------------------------------------------------------------------------------------

def hash_query_work(points: np.ndarray, query: np.ndarray, query_group: np.ndarray, num_groups: int, cell: float,
                    radius: float, dims: int) -> dict[str, np.ndarray]:
    """Per query, what Warp's grouped `hash_grid_query` (warp/native/hashgrid.h) does on a grid of dims^3 hash
    cells of width `cell` built from `points` (P, 3) float32 with group = point // (P / num_groups), queried at
    `query` (Q, 3) with `radius` for group `query_group` (Q,): the cells it visits, those holding points of any
    episode (each costs two binary searches of its (cell, group)-sorted keys: their steps, ~ceil(log2(n + 1)) each),
    those holding the query's own episode, the own points it visits (returned to the kernel) and the other episodes'
    points sharing its cells (what an ungrouped query would visit). A numpy model of the index arithmetic, in float32
    as the kernels compute it (cell_width_inv = 1 / cell)."""
    inv = np.float32(1.0) / np.float32(cell)
    r = np.float32(radius)
    n_per = points.shape[0] // num_groups
    group = np.arange(points.shape[0], dtype=np.int64) // n_per

    def index(c):  # virtual cell coordinates -> physical cell (hash_grid_index: periodic wrap)
        c = np.mod(c, dims)
        return (c[..., 2] * dims + c[..., 1]) * dims + c[..., 0]

    point_cell = index(np.floor(points * inv).astype(np.int64))
    total = np.bincount(point_cell, minlength=dims**3)
    keys = np.sort(point_cell * num_groups + group)  # the grid's sorted (cell, group) keys
    start = np.floor((query - r) * inv).astype(np.int64)
    end = np.floor((query + r) * inv).astype(np.int64)
    span = end - start + 1  # cells per axis
    q = len(query)
    out = {name: np.zeros(q, np.int64) for name in ("cells", "nonempty", "own_cells", "search_steps", "visited",
                                                     "foreign", "near_cells", "near_visited", "near_foreign")}
    rel = query * inv  # the query in cell units, for the cells' gaps to it
    g = query_group.astype(np.int64)
    for dz in range(int(span[:, 2].max())):
        for dy in range(int(span[:, 1].max())):
            for dx in range(int(span[:, 0].max())):
                inside = (dx < span[:, 0]) & (dy < span[:, 1]) & (dz < span[:, 2])
                c = index(start + np.array([dx, dy, dz]))
                t = np.where(inside, total[c], 0)
                first = np.searchsorted(keys, c * num_groups)
                own_first = np.searchsorted(keys, c * num_groups + g)
                own = np.where(inside, np.searchsorted(keys, c * num_groups + g + 1) - own_first, 0)
                rest = np.maximum(first + t - own_first, 0)  # the second search runs over [own_first, cell end)
                steps = np.where(t > 0, np.ceil(np.log2(t + 1.0)) + np.ceil(np.log2(rest + 1.0)), 0)
                out["cells"] += inside
                out["nonempty"] += t > 0
                out["own_cells"] += own > 0
                out["search_steps"] += steps.astype(np.int64)
                out["visited"] += own
                out["foreign"] += t - own
                # a traversal that skips the cells farther than the radius from the query (gap per axis, squared)
                lo = (start + np.array([dx, dy, dz])).astype(np.float32)
                gap = np.maximum(np.maximum(lo - rel, rel - (lo + 1)), 0) * np.float32(cell)
                near = inside & ((gap * gap).sum(1) < r * r)
                out["near_cells"] += near
                out["near_visited"] += np.where(near, own, 0)
                out["near_foreign"] += np.where(near, t - own, 0)
    return out


def grid_layouts(batch: int, cell: float) -> dict[str, tuple[float, int, bool]]:
    """(cell width, dims, grouped query) of the grid layouts compared by `query_work`: CUDA's before (a grouped
    query, 128^3 from batch 64 on), now (`candidates.collect_candidates`: an ungrouped query in a table sized by
    `solver.hash_grid_dims`) and the cells of twice the query radius, which visit 8 cells instead of 27."""
    before = 128 if batch >= 64 else 64
    now = hash_grid_dims(batch, cuda=True)
    layouts = {f"cell r, {before}^3, grouped (CUDA before)": (cell, before, True),
               f"cell r, {now}^3, ungrouped (CUDA now)": (cell, now, False)}
    if now != before:
        layouts[f"cell r, {before}^3, ungrouped"] = (cell, before, False)
    layouts[f"cell 2r, {now}^3, ungrouped"] = (2 * cell, now, False)
    return layouts


def reads_per_query(w: dict[str, float], grouped: bool) -> float:
    """A dependent-read count of one query (what bounds a latency-bound thread): one cell-table read per cell, then
    grouped: the binary-search steps and the own points (their index, then their position); ungrouped: each point
    of the visited cells, own (index and position) or another episode's (its index only)."""
    if grouped:
        return w["cells"] + w["search_steps"] + 2 * w["visited"]
    return w["cells"] + 2 * w["visited"] + w["foreign"]


def query_work(batch: int, steps: int, config: SimConfig, workload: str = "mid", tile: int = 1,
               sample_every: int = 8, device: str = "cpu") -> dict:
    """The candidate query's work in the parallel schedule, device independent: runs `batch` episodes with one hash
    grid over the batch (`ClothSolver(episode_grids=False, spread_grid=True)`, CUDA's schedule) for `steps` control
    steps ("mid": the mid-motion diagonal folds of the profile; "episodes": the scripted episodes from their start,
    tasks cycling, as bench/sim.py times them), and records at every candidate-rebuild pass (`_rebuild_candidates`)
    how many episodes are flagged, and at the passes k * sample_every + sample_every // 2 that flag any the per-query
    work of `hash_query_work` for each of `grid_layouts`, on the batch tiled `tile` times (episode e of the tiled
    batch is episode e % batch, at its own grid_cloth_offsets shift: a stand-in for a batch too big to simulate
    here). Accepted candidates are the solver's candidate counts (layout independent)."""
    template = grid_template()
    config.validate()
    solver = ClothSolver(template, config, batch, device, spread_grid=True, episode_grids=False)
    if workload == "mid":
        plans = [plan_episode(template, config, 0, i, 1) for i in range(batch)]
        frame = min(config.num_actions - 1, config.tasks.start_delay[1] + config.tasks.move_steps[0] // 2)
        actions = np.stack([np.stack([p.actions[frame] for p in plans])] * steps)
    else:
        plans = [plan_episode(template, config, 0, i, i % 3) for i in range(batch)]
        actions = np.stack([p.actions[:steps] for p in plans], 1)  # (steps, B, 3)
    reset_to_plans(solver, plans)
    n = template.num_vertices
    big = batch * tile
    layouts = grid_layouts(big, solver.cell_size)
    flagged: list[int] = []
    work = {name: collections.defaultdict(list) for name in layouts}
    accepted: list[np.ndarray] = []
    rebuild = solver._rebuild_candidates

    def recorded(positions, scheduled, skip):
        rebuild(positions, scheduled, skip)
        flags = solver.rebuild_flag.numpy().astype(bool)
        flagged.append(int(flags.sum()))
        if (len(flagged) - 1) % sample_every != sample_every // 2 or not flags.any():
            return
        x = positions.numpy().reshape(batch, n, 3)
        free = solver.inv_mass.numpy().reshape(batch, n) > 0
        count = solver.candidate_count.numpy().reshape(batch, n)
        source = np.arange(big) % batch
        qmask = free[source] & flags[source][:, None]  # (big, n): the particles that query
        accepted.append(count[source][qmask])
        for name, (cell, dims, _) in layouts.items():
            offsets = grid_cloth_offsets(big, cell, (dims, dims, dims))
            pts = (x[source] + offsets[:, None, :]).astype(np.float32)
            w = hash_query_work(pts.reshape(-1, 3), pts[qmask], np.nonzero(qmask)[0], big, cell,
                                solver.cell_size, dims)
            for key, value in w.items():
                work[name][key].append(value)

    solver._rebuild_candidates = recorded
    for t in range(steps):
        solver.set_action(wp.array(actions[t], dtype=wp.vec3, device=solver.device))
        solver._control_step()
    calls = len(flagged)
    acc = np.concatenate(accepted) if accepted else np.zeros(0)
    rows = {name: {key: float(np.concatenate(v).mean()) for key, v in w.items()} for name, w in work.items()}
    for name, row in rows.items():
        row["reads"] = reads_per_query(row, layouts[name][2]) if row else float("nan")
    return {"batch": batch, "tile": tile, "steps": steps, "workload": workload, "calls_per_step": calls / steps,
            "flagged_per_call": float(np.mean(flagged)) / batch, "flagged_max": max(flagged) / batch,
            "calls_with_none": sum(f == 0 for f in flagged) / calls,
            "launches_with_query_per_step": sum(f > 0 for f in flagged) / steps,
            "accepted": float(acc.mean()) if acc.size else 0.0, "queries_sampled": int(acc.size), "layouts": rows}


def query_work_lines(r: dict) -> list[str]:
    lines = [f"### candidate-query work: {r['workload']} workload, batch {r['batch']}"
             + (f" tiled x{r['tile']} = {r['batch'] * r['tile']}" if r["tile"] > 1 else "") + f", {r['steps']} steps",
             "", f"- rebuild passes per control step: {r['calls_per_step']:.1f}; episodes flagged per pass: "
             f"{100 * r['flagged_per_call']:.1f} % (most {100 * r['flagged_max']:.1f} %); passes with none flagged: "
             f"{100 * r['calls_with_none']:.0f} %",
             f"- accepted candidates per query: {r['accepted']:.2f} (over {r['queries_sampled']:,} sampled queries)", "",
             "| grid layout | cells per query | holding any episode | holding own | binary-search steps | "
             "own points visited | other episodes' points in those cells | cells within the radius | own points "
             "in them | other episodes' in them | dependent reads (reads_per_query) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, w in r["layouts"].items():
        lines.append(f"| {name} | {w['cells']:.1f} | {w['nonempty']:.1f} | {w['own_cells']:.1f} | "
                     f"{w['search_steps']:.1f} | {w['visited']:.1f} | {w['foreign']:.1f} | {w['near_cells']:.1f} | "
                     f"{w['near_visited']:.1f} | {w['near_foreign']:.1f} | {w['reads']:.0f} |")
    return lines + [""]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--batch", type=int, nargs="+", default=[1024])
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "profile-sim.md")
    parser.add_argument("--query-work", action="store_true",
                        help="print the candidate query's work (query_work) instead of profiling; any device")
    parser.add_argument("--workload", choices=("mid", "episodes"), default="mid",
                        help="--query-work: mid-motion folds (the profile's) or scripted episodes from the start")
    parser.add_argument("--tile", type=int, default=1, help="--query-work: model the batch tiled this many times")
    parser.add_argument("--sample-every", type=int, default=8,
                        help="--query-work: model the query at every n-th rebuild pass")
    args = parser.parse_args()
    wp.config.quiet = True
    config = SimConfig()
    if args.query_work:
        for batch in args.batch:
            r = query_work(batch, args.steps, config, args.workload, args.tile, args.sample_every, args.device)
            print("\n".join(query_work_lines(r)), flush=True)
        return 0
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
