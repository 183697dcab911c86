"""The parallel schedule (CUDA): one launch per stage and colour over B x (particles or constraints of a colour),
each a thin wrapper of the physics the serial schedule shares (the solver's `_control_step` launches them in
order)."""

from __future__ import annotations

import warp as wp

from clothsim.kernels import MODULE_OPTIONS
from clothsim.kernels.constraints import limit_strain_pair, project_limit, project_pair
from clothsim.kernels.contacts import contact_particle, separate_particle
from clothsim.kernels.integrate import clamp_to_ground, finish_particle, predict_particle
from clothsim.kernels.tethers import tether_particle

wp.set_module_options(MODULE_OPTIONS)


@wp.kernel
def predict_positions(
    x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=wp.float32),
    anchor: wp.array(dtype=wp.vec3), action: wp.array(dtype=wp.vec3), nbr_offsets: wp.array(dtype=wp.int32),
    nbr_index: wp.array(dtype=wp.int32), nbr_inv_rest_sq: wp.array(dtype=wp.float32),
    damping_share: wp.array(dtype=wp.float32), num_vertices: int, frac: float, dt: float, gravity: float,
    drag_factor: float, ground_friction: float, x_pred: wp.array(dtype=wp.vec3),
):
    p = wp.tid()
    predict_particle(p, p // num_vertices, x, v, inv_mass, anchor, action, nbr_offsets, nbr_index, nbr_inv_rest_sq,
                     damping_share, num_vertices, frac, dt, gravity, drag_factor, ground_friction, x_pred)


@wp.kernel
def offset_grid_points(x: wp.array(dtype=wp.vec3), cloth_offset: wp.array(dtype=wp.vec3), num_vertices: int,
                       points: wp.array(dtype=wp.vec3)):
    p = wp.tid()
    points[p] = x[p] + cloth_offset[p // num_vertices]


@wp.kernel
def solve_distance_color(
    x_pred: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=wp.float32), pair_i: wp.array(dtype=wp.int32),
    pair_j: wp.array(dtype=wp.int32), rest: wp.array(dtype=wp.float32), alpha: wp.array(dtype=wp.float32),
    first: int, num_vertices: int,
):
    b, k = wp.tid()
    project_pair(b, first + k, x_pred, inv_mass, pair_i, pair_j, rest, alpha, num_vertices)


@wp.kernel
def solve_limit_color(
    x_pred: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=wp.float32), pair_i: wp.array(dtype=wp.int32),
    pair_j: wp.array(dtype=wp.int32), max_distance: wp.array(dtype=wp.float32), first: int, num_vertices: int,
):
    b, k = wp.tid()
    project_limit(b, first + k, x_pred, inv_mass, pair_i, pair_j, max_distance, num_vertices)


@wp.kernel
def resolve_tethers(
    x_pred: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=wp.float32), uv: wp.array(dtype=wp.vec2),
    num_vertices: int, grasp_index: wp.array(dtype=wp.int32), max_grasped: int,
    pinch_offset: wp.array(dtype=wp.vec3), tether_reach: wp.array(dtype=wp.float32),
):
    p = wp.tid()
    tether_particle(p, p // num_vertices, x_pred, inv_mass, uv, num_vertices, grasp_index, max_grasped,
                    pinch_offset, tether_reach)


@wp.kernel
def limit_strain_color(
    x_pred: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=wp.float32), pair_i: wp.array(dtype=wp.int32),
    pair_j: wp.array(dtype=wp.int32), rest: wp.array(dtype=wp.float32), strain_limit: float, omega: float,
    tolerance: float, first: int, num_vertices: int,
):
    b, k = wp.tid()
    limit_strain_pair(b, first + k, x_pred, inv_mass, pair_i, pair_j, rest, strain_limit, omega, tolerance,
                      num_vertices)


# ------------------------------------------------------------------------------------------------
#                                      Settle iterations, per episode until at rest
# ------------------------------------------------------------------------------------------------
# An episode's iteration that moves nothing leaves it at rest (the serial schedule stops there): `settling[b]` turns
# 0 after it and every later launch returns at once for b. Over the scripted episodes the settles moved anything
# in ~3.4 of their 40 iterations (counted on the CPU, 6 episodes), so most of the settle's traffic is skipped.

@wp.kernel
def settle_separate(
    x: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=wp.float32), candidates: wp.array(dtype=wp.int32),
    candidate_count: wp.array(dtype=wp.int32), max_candidates: int, collision_distance: float, activation: float,
    num_vertices: int, settling: wp.array(dtype=wp.int32), moved: wp.array(dtype=wp.int32),
    x_out: wp.array(dtype=wp.vec3),
):
    p = wp.tid()
    b = p // num_vertices
    if settling[b] == 0:
        return
    if separate_particle(p, x, inv_mass, candidates, candidate_count, max_candidates, collision_distance,
                         activation, x_out) != 0:
        moved[b] = 1  # any thread of the episode: the same value


@wp.kernel
def settle_commit(x_out: wp.array(dtype=wp.vec3), num_vertices: int, settling: wp.array(dtype=wp.int32),
                  x: wp.array(dtype=wp.vec3)):
    # The Jacobi contact pass's result becomes the state (the settling episodes' particles only).
    p = wp.tid()
    if settling[p // num_vertices] == 1:
        x[p] = x_out[p]


@wp.kernel
def settle_strain_color(
    x: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=wp.float32), pair_i: wp.array(dtype=wp.int32),
    pair_j: wp.array(dtype=wp.int32), rest: wp.array(dtype=wp.float32), strain_limit: float, omega: float,
    tolerance: float, first: int, num_vertices: int, settling: wp.array(dtype=wp.int32),
    moved: wp.array(dtype=wp.int32),
):
    b, k = wp.tid()
    if settling[b] == 0:
        return
    if limit_strain_pair(b, first + k, x, inv_mass, pair_i, pair_j, rest, strain_limit, omega, tolerance,
                         num_vertices) != 0:
        moved[b] = 1


@wp.kernel
def settle_clamp(x: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=wp.float32), num_vertices: int,
                 settling: wp.array(dtype=wp.int32)):
    p = wp.tid()
    if settling[p // num_vertices] == 1:
        clamp_to_ground(p, x, inv_mass)


@wp.kernel
def settle_begin(settling: wp.array(dtype=wp.int32), moved: wp.array(dtype=wp.int32)):
    b = wp.tid()
    settling[b] = 1
    moved[b] = 0


@wp.kernel
def settle_progress(settling: wp.array(dtype=wp.int32), moved: wp.array(dtype=wp.int32)):
    # After an iteration: an episode that moved nothing in it is at rest (the serial schedule's break).
    b = wp.tid()
    settling[b] = moved[b]
    moved[b] = 0


# ------------------------------------------------------------------------------------------------

@wp.kernel
def finish_substep(x: wp.array(dtype=wp.vec3), x_out: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=wp.float32),
                   inv_dt: float, v_out: wp.array(dtype=wp.vec3)):
    finish_particle(wp.tid(), x, x_out, inv_mass, inv_dt, v_out)


@wp.kernel
def resolve_contacts(
    x: wp.array(dtype=wp.vec3), x_pred: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=wp.float32),
    candidates: wp.array(dtype=wp.int32), candidate_count: wp.array(dtype=wp.int32), max_candidates: int,
    collision_distance: float, self_friction: float, inv_dt: float, x_out: wp.array(dtype=wp.vec3),
    v_out: wp.array(dtype=wp.vec3),
):
    contact_particle(wp.tid(), x, x_pred, inv_mass, candidates, candidate_count, max_candidates,
                     collision_distance, self_friction, inv_dt, x_out, v_out)
