"""Simulator throughput: environment-steps/s, particle-substeps/s and an estimate of achieved memory traffic."""

from __future__ import annotations

import time

import numpy as np
import warp as wp

from clothsim.config import SimConfig
from clothsim.solver import ClothSolver
from clothsim.tasks import plan_episode
from clothsim.template import Template, grid_template


def run_benchmark(device: str = "cpu", batch: int = 16, steps: int = 20, template: Template | None = None,
                  config: SimConfig = SimConfig()) -> dict:
    """Time `steps` control steps of `batch` diagonal-fold cloths after one warm-up step (compile, graph capture)."""
    if batch < 1 or steps < 1:
        raise ValueError(f"batch and steps must be positive, got batch={batch}, steps={steps}")
    template = grid_template() if template is None else template
    solver = ClothSolver(template, config, batch, device)
    plans = [plan_episode(template, config, 0, i, 1) for i in range(batch)]
    solver.reset(np.stack([p.initial_positions for p in plans]), np.stack([p.grasp_mask for p in plans]))
    actions = wp.array(np.stack([p.actions[0] for p in plans]), dtype=wp.vec3, device=solver.device)
    solver.set_action(actions)
    solver.step()
    wp.synchronize_device(solver.device)
    start = time.perf_counter()
    for _ in range(steps):
        solver.step()
    wp.synchronize_device(solver.device)
    seconds = time.perf_counter() - start
    n, c = template.num_vertices, len(solver.constraint_pairs)
    # Bytes per substep and cloth, counting each array element read or written once (a lower bound):
    # predict ~ (x, v, inv_mass, anchor, x_pred) + neighbour reads; colours 2 x (x_pred rw) per constraint + its data;
    # contacts x, x_pred, out, v + tethers.
    per_substep = n * (12 * 5 + 4) + 2 * c * (12 * 4) + c * 16 + n * (12 * 4 + 8) + n * 8 * 12
    substeps = steps * config.substeps * batch
    return {
        "device": solver.device,
        "batch": batch,
        "steps": steps,
        "seconds": seconds,
        "env_steps_per_s": steps * batch / seconds,
        "particle_substeps_per_s": substeps * n / seconds,
        "memory_traffic_gb_per_s": substeps * per_substep / seconds / 1e9,
    }
