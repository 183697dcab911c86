"""The serial schedule (CPU): one launch per control step, one thread per episode, visiting particles and
constraints in the parallel schedule's order, so it computes the same numbers (bench/profile/sim_stages.py instruments
this kernel's source: its stage lines are anchors there)."""

from __future__ import annotations

import warp as wp

from clothsim.kernels import MODULE_OPTIONS
from clothsim.kernels.candidates import rebuild_episode_if_due
from clothsim.kernels.constraints import project_limit, project_pair, strain_sweep
from clothsim.kernels.contacts import contact_particle, separate_particle
from clothsim.kernels.integrate import clamp_to_ground, finish_particle, predict_particle
from clothsim.kernels.tethers import tether_particle

wp.set_module_options(MODULE_OPTIONS)


@wp.kernel
def control_step_serial(
    x: wp.array(dtype=wp.vec3),  # (P,) in: positions at the start of the control step; out: at its end
    v: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=wp.float32),
    anchor: wp.array(dtype=wp.vec3), action: wp.array(dtype=wp.vec3), nbr_offsets: wp.array(dtype=wp.int32),
    nbr_index: wp.array(dtype=wp.int32), nbr_inv_rest_sq: wp.array(dtype=wp.float32),
    damping_share: wp.array(dtype=wp.float32), num_vertices: int,
    substeps: int,  # frac = (k + 1) / substeps at substep k, as the substep-by-substep launches pass it
    dt: float, gravity: float, drag_factor: float, ground_friction: float,
    x_pred: wp.array(dtype=wp.vec3),
    pair_i: wp.array(dtype=wp.int32), pair_j: wp.array(dtype=wp.int32), rest: wp.array(dtype=wp.float32),
    alpha: wp.array(dtype=wp.float32), num_pairs: int,
    long_i: wp.array(dtype=wp.int32), long_j: wp.array(dtype=wp.int32), long_max: wp.array(dtype=wp.float32),
    num_long: int, iterations: int,
    uv: wp.array(dtype=wp.vec2), candidates: wp.array(dtype=wp.int32), candidate_count: wp.array(dtype=wp.int32),
    max_candidates: int, collision_distance: float, self_friction: float, grasp_index: wp.array(dtype=wp.int32),
    max_grasped: int, pinch_offset: wp.array(dtype=wp.vec3), tether_reach: wp.array(dtype=wp.float32),
    edge_i: wp.array(dtype=wp.int32), edge_j: wp.array(dtype=wp.int32),
    edge_rest: wp.array(dtype=wp.float32), num_edges: int, strain_limit: float, strain_passes: int,
    strain_post_passes: int, long_every: int, inv_dt: float,
    x_tmp: wp.array(dtype=wp.vec3),  # (P,) scratch: each substep's result before it is copied back into x
    rebuild_when_moved: int, grid_rebuild_every: int, skin: float, query_radius: float, rest_skip: float,
    grid_dim: int, cell_start: wp.array(dtype=wp.int32), cell_fill: wp.array(dtype=wp.int32),
    sorted_particle: wp.array(dtype=wp.int32), particle_cell: wp.array(dtype=wp.int32),
    x_ref: wp.array(dtype=wp.vec3),  # (P,) the positions the candidate lists were built from
    stale: wp.array(dtype=wp.int32),  # (B,) 1 until the episode's first rebuild after a reset
    rebuild_count: wp.array(dtype=wp.int32),  # (B,) rebuilds since the reset
    overflow: wp.array(dtype=wp.int32),
    settle_iterations: int, settle_contact_iterations: int, settle_strain_limit: float, settle_omega: float,
    settle_strain_tolerance: float, settle_contact_activation: float,
):
    # One thread = one episode's control step: the anchor copy, the candidate rebuilds (dense per-episode grids) and
    # the substeps in the parallel schedule's order, in one launch instead of ~50 (their overhead was ~0.5 ms per
    # step, ~3 % of the 40 x 40 cloth's on one core; with several solver threads they also contended for the GIL).
    b = wp.tid()
    first = b * num_vertices
    stop = first + num_vertices
    for p in range(first, stop):
        anchor[p] = x[p]
    for k in range(substeps):
        # float32 division of exact integers: the bits of Python's float64 quotient rounded to float32 (checked for
        # every k < n <= 1024), so the pinch follows the same path.
        frac = float(k + 1) / float(substeps)
        # ---- the substep, x -> x_tmp, in the parallel schedule's order (constraints sorted by colour)
        for p in range(first, stop):
            predict_particle(p, b, x, v, inv_mass, anchor, action, nbr_offsets, nbr_index, nbr_inv_rest_sq,
                             damping_share, num_vertices, frac, dt, gravity, drag_factor, ground_friction, x_pred)
        for _it in range(iterations):
            for c in range(num_pairs):
                project_pair(b, c, x_pred, inv_mass, pair_i, pair_j, rest, alpha, num_vertices)
            if k % long_every == 0:
                for c in range(num_long):
                    project_limit(b, c, x_pred, inv_mass, long_i, long_j, long_max, num_vertices)
        for p in range(first, stop):
            tether_particle(p, b, x_pred, inv_mass, uv, num_vertices, grasp_index, max_grasped, pinch_offset,
                            tether_reach)
        # A sweep after one that moved no edge would move none either, and is skipped (10-20 % of the second sweeps
        # after the contacts); so is the second finish when no sweep after the contacts moved anything.
        swept = wp.int32(1)  # edges the last sweep moved (1: not known to be in the band)
        for _pass in range(strain_passes):
            if swept > 0:
                swept = strain_sweep(b, x_pred, inv_mass, edge_i, edge_j, edge_rest, num_edges, strain_limit, 1.0,
                                     0.0, num_vertices)
        rebuild_episode_if_due(b, x_pred, rebuild_when_moved, wp.where(k % grid_rebuild_every == 0, 1, 0), skin,
                               inv_mass, uv, num_vertices, query_radius, rest_skip, max_candidates, grid_dim,
                               cell_start, cell_fill, sorted_particle, particle_cell, x_ref, stale, rebuild_count,
                               candidates, candidate_count, overflow)
        for p in range(first, stop):
            contact_particle(p, x, x_pred, inv_mass, candidates, candidate_count, max_candidates,
                             collision_distance, self_friction, inv_dt, x_tmp, v)
        swept = wp.int32(1)  # the contacts and the ground clamp (each substep, for a cloth on the floor) moved some
        moved_any = wp.int32(0)  # dynamic loop variable
        for _pass in range(strain_post_passes):
            if swept > 0:
                swept = strain_sweep(b, x_tmp, inv_mass, edge_i, edge_j, edge_rest, num_edges, strain_limit, 1.0,
                                     0.0, num_vertices)
                moved_any += swept
        if moved_any > 0:
            for p in range(first, stop):
                finish_particle(p, x, x_tmp, inv_mass, inv_dt, v)
        # The contact pass reads the start positions while writing the new ones, so the substep cannot work in
        # place; copying back (N vec3) keeps x the current state for the next substep and the rebuilds.
        for p in range(first, stop):
            x[p] = x_tmp[p]
    # ---- settle (positions only): contacts and the strain band iterated to rest, ending the control step
    if settle_iterations > 0:
        rebuild_episode_if_due(b, x, rebuild_when_moved, 0, skin, inv_mass, uv, num_vertices, query_radius, rest_skip,
                               max_candidates, grid_dim, cell_start, cell_fill, sorted_particle, particle_cell, x_ref,
                               stale, rebuild_count, candidates, candidate_count, overflow)
    for r in range(settle_iterations):
        moved = wp.int32(0)  # dynamic loop variable
        if r < settle_contact_iterations:
            for p in range(first, stop):
                moved += separate_particle(p, x, inv_mass, candidates, candidate_count, max_candidates,
                                           collision_distance, settle_contact_activation, x_tmp)
            for p in range(first, stop):
                x[p] = x_tmp[p]
        moved += strain_sweep(b, x, inv_mass, edge_i, edge_j, edge_rest, num_edges, settle_strain_limit, settle_omega,
                              settle_strain_tolerance, num_vertices)
        for p in range(first, stop):
            clamp_to_ground(p, x, inv_mass)
        if moved == 0:
            break  # at rest: the remaining iterations would move nothing (the parallel schedule runs them)
