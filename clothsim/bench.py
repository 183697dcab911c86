"""Simulator throughput: environment-steps/s, particle-substeps/s and an estimate of the achieved memory traffic.

An environment step is one control step (0.08 s of simulated time) of one cloth. The timed loop is exactly what
dataset generation runs: scripted episodes of the three tasks stepped through their own actions (`ClothSolver.step`,
a replayed CUDA graph on GPUs), so the still start, the carry, the landing and the hold each cost what they cost in
the data (contact work varies several-fold between them). The first step, which compiles or loads the kernels and
captures the graph, is a warm-up and is not timed.

Memory traffic is a model, not a counter reading: `traffic_per_control_step` adds up, kernel by kernel, the bytes of
the per-particle and per-constraint arrays each launch reads and writes, counting every element once per launch
(what the launch must move if nothing stays in cache between launches). Reads of neighbouring particles inside a
launch (constraint adjacency, hash-grid candidates) are counted as cache hits, and template arrays shared by all
cloths (constraint indices, rest lengths, uv) are counted once per launch, not per cloth. Divided by the measured
time it gives an effective bandwidth to hold against the card's peak (H100 SXM ~3.35 TB/s): how far the launch
sequence is from being bandwidth-bound. On a large batch part of it is served by the 50 MB L2, so DRAM traffic can be
lower than this figure.
"""

from __future__ import annotations

import hashlib
import statistics
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import warp as wp

from clothsim.config import SimConfig
from clothsim.simulate import episode_actions, reset_to_plans
from clothsim.solver import ClothSolver, check_cpu_threads
from clothsim.tasks import plan_episode
from clothsim.template import Template, grid_template

VEC3, F32, I32 = 12, 4, 4  # bytes
HASH_GRID_CELLS_VISITED = 27  # query radius = cell size: a 3 x 3 x 3 block of cells per particle
COUNTING_CELLS_VISITED = 14  # the counting grid's query: the own cell and the 13 forward ones (at most)
RADIX_SORT_PASSES = 4  # the ungrouped grid's cell keys are 32-bit, sorted 8 bits per pass, each reading and writing pairs


# ------------------------------------------------------------------------------------------------
#                                      Memory-traffic model
# ------------------------------------------------------------------------------------------------

def traffic_per_control_step(num_vertices: int, num_pairs: int, batch: int, config: SimConfig,
                             grid_cells: int = 128**3, num_limit_pairs: int = 0,
                             num_edges: int = 0, rebuilds: float | None = None,
                             episode_grids: bool = False, batch_grid: str = "hash") -> dict[str, float]:
    """Bytes moved per control step of `batch` cloths, per kernel (see the module docstring for what is counted).

    num_pairs: distance constraints (stretch, shear, bend); num_limit_pairs: unilateral long-range limits, if the
    solver has them (their writes counted as if every limit were active: an upper bound for that kernel);
    num_edges: mesh edges, swept by the strain limiting (likewise an upper bound); rebuilds: candidate-list rebuilds
    per cloth and control step (measured: `ClothSolver.rebuild_counts`; None: every grid_rebuild_every substeps).
    With config.rebuild_when_moved the parallel schedule bounds every cloth's displacement and builds the batch's
    grid before every contact pass, and queries it for the cloths due; episode_grids (the CPU's per-episode dense
    grids) are sorted only at an episode's own rebuilds, and so is batch_grid "counting" (kernels.counting_grid:
    only the due episodes' particles are sorted, each querying at most 14 cells).
    """
    p = num_vertices * batch
    sub = config.substeps
    sweeps = sub * config.iterations  # Gauss-Seidel sweeps over all constraint colours
    limit_sweeps = -(-sub // config.long_range_every) * config.iterations  # substeps 0, every, 2 every, ...
    strain_sweeps = sub * (config.strain_limit_passes + config.strain_limit_post_passes)
    scheduled = -(-sub // config.grid_rebuild_every)
    rebuilds = scheduled if rebuilds is None else rebuilds
    counting = batch_grid == "counting" and not episode_grids
    grid_builds = rebuilds if episode_grids or counting else (sub if config.rebuild_when_moved else scheduled)
    # predict_positions: read x, v, inv_mass; write x_pred (neighbours' x, v: cache hits).
    predict = p * (2 * VEC3 + F32 + VEC3)
    # solve_distance_color, one launch per colour: both endpoints read and written, both inverse masses; the
    # template's pair indices, rest lengths and compliances once per sweep for all cloths.
    solve = batch * num_pairs * (4 * VEC3 + 2 * F32) + num_pairs * (2 * I32 + 2 * F32)
    # solve_limit_color: the same per pair; template data = indices and the limit. limit_strain_color too.
    limits = batch * num_limit_pairs * (4 * VEC3 + 2 * F32) + num_limit_pairs * (2 * I32 + F32)
    strain = batch * num_edges * (4 * VEC3 + 2 * F32) + num_edges * (2 * I32 + F32)
    # resolve_contacts: read x_pred, x, inv_mass, the candidate count; write x_out, v (the candidates' indices and
    # positions and the pinch vertices' positions for the tethers: cache hits, most particles have none); plus each
    # particle's tether reach (resolve_tethers).
    contacts = p * (2 * VEC3 + F32 + I32 + 2 * VEC3 + F32)
    # collect_candidates, once per rebuild: read x, inv_mass and the hash-grid cell ranges of the 3 x 3 x 3 block;
    # write the count and the overflow flag.
    cells = COUNTING_CELLS_VISITED if counting else HASH_GRID_CELLS_VISITED
    collect = p * (VEC3 + F32 + cells * 2 * I32 + 2 * I32)
    if counting:
        # count_cells (read x; write x_ref, count, slot, rank; the slot's count), place_cells (the first of a slot),
        # scatter_cells (read x, uv, slot, rank, start; write id, x, uv), finish_lists (write count; clear the slot)
        per_point = VEC3 + (VEC3 + 4 * I32) + 2 * I32 + (VEC3 + 8 + 3 * I32 + I32 + VEC3 + 8) + 2 * I32
        grid = p * per_point
    else:
        # Hash-grid rebuild (ungrouped, solver.hash_grid_dims): copy points; cell keys (read point; write key,
        # id); radix sort of (i32 key, i32 id); cell offsets (read cells, write starts/ends); clear both tables.
        per_point = 2 * VEC3 + (VEC3 + 2 * I32) + RADIX_SORT_PASSES * 2 * (2 * I32) + 3 * I32
        grid = p * per_point + 2 * grid_cells * I32
    anchor_copy = p * 2 * VEC3  # copy x -> anchor at the start of the control step
    # displacement_partials + flag_rebuilds: read x_pred and x_ref (the per-lane bounds stay in cache)
    check = p * 2 * VEC3 if config.rebuild_when_moved else 0
    items = {
        "predict_positions": sub * predict,
        "solve_distance": sweeps * solve,
        "solve_max_distance": limit_sweeps * limits,
        "limit_strain": strain_sweeps * strain,
        "resolve_contacts": sub * contacts,
        "rebuild_check": sub * check,
        "hash_grid_build": grid_builds * grid,
        "collect_candidates": rebuilds * collect,
        "anchor_copy": anchor_copy,
    }
    items["total"] = float(sum(items.values()))
    return items


# ------------------------------------------------------------------------------------------------
#                                      Benchmark
# ------------------------------------------------------------------------------------------------

def mid_motion_solver(template: Template, config: SimConfig, batch: int, device: str, task: int = 1,
                      **solver_options) -> ClothSolver:
    """A solver holding `batch` scripted episodes of `task` with a mid-motion action set (the gripper carrying the
    cloth: contacts and stretch, rather than the still start): what bench/profile/sim.py profiles. Held for many
    steps it drags the cloth across the floor, a state the scripted episodes never reach: the benchmark replays
    those instead (`run_benchmark`). solver_options: ClothSolver's keyword options (spread_grid, episode_grids,
    batch_grid)."""
    config.validate()
    solver = ClothSolver(template, config, batch, device, **solver_options)
    plans = [plan_episode(template, config, 0, i, task) for i in range(batch)]
    reset_to_plans(solver, plans)
    frame = min(config.num_actions - 1, config.tasks.start_delay[1] + config.tasks.move_steps[0] // 2)
    solver.set_action(wp.array(np.stack([p.actions[frame] for p in plans]), dtype=wp.vec3, device=solver.device))
    return solver


def episode_solver(template: Template, config: SimConfig, episode_ids, device: str,
                   **solver_options) -> tuple[ClothSolver, list]:
    """A solver for the scripted episodes `episode_ids` (task = id % 3, seed 0: what `simulate` and dataset generation
    run), with their plans. solver_options: ClothSolver's keyword options (default: the device's schedule)."""
    config.validate()
    plans = [plan_episode(template, config, 0, int(i), int(i) % 3) for i in episode_ids]
    return ClothSolver(template, config, len(plans), device, **solver_options), plans


def step_episodes(solver: ClothSolver, actions: wp.array, steps: int) -> None:
    """Run the next `steps` scripted control steps from the start (actions from `simulate.episode_actions`)."""
    for t in range(steps):
        solver.set_action(actions, offset=t * solver.batch)
        solver.step()


def run_benchmark(device: str = "cpu", batch: int = 16, steps: int | None = None, template: Template | None = None,
                  config: SimConfig = SimConfig(), repeats: int = 1, threads: int = 1, **solver_options) -> dict:
    """Time `batch` scripted episodes (tasks cycling corner-to-side fold, diagonal fold, vertical lift, as dataset
    generation runs them): each repeat resets them and times their first `steps` control steps (default: the whole
    episode, config.num_actions), following their own actions, so the cost of every phase (still start, carry,
    landing, hold) counts as often as it does in the data.

    The warm-up (kernel load, CUDA graph capture: one control step) is excluded. With repeats > 1 the median is
    reported, with the fastest and slowest alongside. threads > 1 (CPU): the batch is split over that many solvers
    stepping in parallel threads, as `clothsim.simulate(..., threads=)` runs it. solver_options: ClothSolver's
    keyword options (episode_grids, batch_grid, ...; default: the device's schedule).
    """
    steps = config.num_actions if steps is None else steps
    for name, value in (("batch", batch), ("steps", steps), ("repeats", repeats)):
        if value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value}")
    if steps > config.num_actions:
        raise ValueError(f"steps ({steps}) must not exceed an episode's {config.num_actions} control steps")
    check_cpu_threads(threads, device)
    if threads > batch:
        raise ValueError(f"threads ({threads}) must not exceed the batch ({batch}): each thread steps >= 1 cloth")
    template = grid_template() if template is None else template
    runs = [episode_solver(template, config, rows, device, **solver_options)
            for rows in np.array_split(np.arange(batch), threads)]
    runs = [(solver, plans, episode_actions(plans, solver.device)) for solver, plans in runs]
    solver = runs[0][0]
    pool = ThreadPoolExecutor(threads) if threads > 1 else None

    def step_all(n: int) -> None:
        if pool is None:
            step_episodes(solver, runs[0][2], n)
            return
        list(pool.map(lambda run: step_episodes(run[0], run[2], n), runs))

    start = time.perf_counter()
    for run_solver, plans, actions in runs:  # warm-up: kernel compile/load and CUDA graph capture, one at a time
        reset_to_plans(run_solver, plans)
        step_episodes(run_solver, actions, 1)
    wp.synchronize_device(solver.device)
    warmup = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        for run_solver, plans, _actions in runs:  # untimed
            reset_to_plans(run_solver, plans)
        wp.synchronize_device(solver.device)
        start = time.perf_counter()
        step_all(steps)
        wp.synchronize_device(solver.device)
        times.append(time.perf_counter() - start)
    if pool is not None:
        pool.shutdown()
    if not all(np.isfinite(run[0].positions()).all() for run in runs):
        raise RuntimeError("benchmark state went non-finite: the solver diverged")
    seconds = statistics.median(times)
    final = np.concatenate([run[0].positions() for run in runs])

    n = template.num_vertices
    num_limits = solver.long_i.shape[0]
    # the last repeat's rebuilds (every repeat replays the same episodes)
    rebuilds = float(np.concatenate([run[0].rebuild_counts() for run in runs]).mean()) / steps
    traffic = traffic_per_control_step(n, len(solver.constraint_pairs), batch, config,
                                       grid_cells=sum(run[0].grid_cells for run in runs),
                                       num_limit_pairs=num_limits, num_edges=solver.edge_i.shape[0],
                                       rebuilds=rebuilds, episode_grids=solver.episode_grids,
                                       batch_grid=solver.batch_grid)
    env_steps = steps * batch
    return {
        "device": solver.device,
        "device_name": wp.get_device(solver.device).name,
        "batch": batch,
        "grid": "episode" if solver.episode_grids else solver.batch_grid,
        "threads": threads,
        "steps": steps,
        "repeats": repeats,
        "num_vertices": n,
        "num_constraints": len(solver.constraint_pairs),
        "num_limit_pairs": num_limits,
        "substeps": config.substeps,
        "iterations": config.iterations,
        "rebuilds_per_step": rebuilds,
        "warmup_seconds": warmup,
        "seconds": seconds,
        "seconds_min": min(times),
        "seconds_max": max(times),
        "env_steps_per_s": env_steps / seconds,
        "env_steps_per_s_best": env_steps / min(times),
        "particle_substeps_per_s": env_steps * config.substeps * n / seconds,
        "bytes_per_control_step": traffic,
        # the last repeat's end state: two schedules that find the same contacts must end bit for bit alike
        "final_positions_sha256": hashlib.sha256(final.tobytes()).hexdigest(),
        "memory_traffic_gb_per_s": steps * traffic["total"] / seconds / 1e9,
    }
