"""Warp kernels of the XPBD cloth solver. Two launches per substep: `predict_positions` then `solve_constraints`.

All particle arrays are flat over the batch: particle p = b * N + i for episode b, template vertex i. Template
data (constraint adjacency, material coordinates) is shared by every episode and indexed by i.

Every kernel is a *gather*: a thread only writes its own particle, reading neighbours from the previous buffer
(Jacobi). There are no atomics, so results are identical run to run on any device and do not depend on how many
other episodes share the launch.
"""

from __future__ import annotations

import warp as wp


@wp.kernel
def predict_positions(
    x: wp.array(dtype=wp.vec3),  # (P,) positions at the start of the substep
    v: wp.array(dtype=wp.vec3),  # (P,) velocities from the previous substep
    inv_mass: wp.array(dtype=wp.float32),  # (P,) 0 = grasped (kinematic)
    anchor: wp.array(dtype=wp.vec3),  # (P,) positions at the start of the control step
    action: wp.array(dtype=wp.vec3),  # (B,) gripper displacement of this control step
    nbr_offsets: wp.array(dtype=wp.int32),  # (N+1,) CSR over template vertices
    nbr_index: wp.array(dtype=wp.int32),  # (M,) neighbour template vertex
    num_vertices: int,
    frac: float,  # fraction of the control step reached at the end of this substep
    dt: float,
    gravity: float,
    drag_factor: float,  # 1 / (1 + air_drag * dt): implicit linear drag
    internal_damping: float,
    x_pred: wp.array(dtype=wp.vec3),  # (P,) out
):
    p = wp.tid()
    b = p // num_vertices
    if inv_mass[p] == 0.0:
        # Kinematic: the pinch is exactly on the commanded path (frac = 1 on the last substep gives anchor + action).
        x_pred[p] = anchor[p] + action[b] * frac
        return
    i = p - b * num_vertices
    base = b * num_vertices
    vi = v[p]
    # Internal damping: remove part of the relative velocity along each constraint (kills stretch jitter, leaves
    # rigid motion and free fall untouched).
    dv = wp.vec3(0.0)
    count = float(0.0)
    for k in range(nbr_offsets[i], nbr_offsets[i + 1]):
        q = base + nbr_index[k]
        d = x[q] - x[p]
        length = wp.length(d)
        if length > 1.0e-9:
            n = d / length
            dv = dv + n * wp.dot(v[q] - vi, n)
            count += 1.0
    if count > 0.0:
        vi = vi + dv * (internal_damping / count)
    vi = (vi + wp.vec3(0.0, -gravity * dt, 0.0)) * drag_factor
    x_pred[p] = x[p] + vi * dt


@wp.func
def ground_contact(p_new: wp.vec3, p_old: wp.vec3, friction: float):
    """Project below-ground positions to y = 0 with position-based Coulomb friction on the substep's sliding."""
    if p_new[1] >= 0.0:
        return p_new
    depth = -p_new[1]
    slide = wp.vec3(p_new[0] - p_old[0], 0.0, p_new[2] - p_old[2])
    slide_len = wp.length(slide)
    out = wp.vec3(p_new[0], 0.0, p_new[2])
    if slide_len <= friction * depth:
        out = wp.vec3(p_old[0], 0.0, p_old[2])  # static: no sliding
    else:
        out = out - slide * (friction * depth / slide_len)  # dynamic
    return out


@wp.kernel
def solve_constraints(
    x: wp.array(dtype=wp.vec3),  # (P,) positions at the start of the substep
    x_pred: wp.array(dtype=wp.vec3),  # (P,) predicted positions
    inv_mass: wp.array(dtype=wp.float32),  # (P,)
    nbr_offsets: wp.array(dtype=wp.int32),  # (N+1,)
    nbr_index: wp.array(dtype=wp.int32),  # (M,)
    nbr_rest: wp.array(dtype=wp.float32),  # (M,) rest distance
    nbr_alpha: wp.array(dtype=wp.float32),  # (M,) compliance / dt^2 (XPBD alpha tilde)
    uv: wp.array(dtype=wp.vec2),  # (N,) material coordinates
    grid: wp.uint64,
    num_vertices: int,
    relaxation: float,
    collision_distance: float,
    query_radius: float,
    rest_skip: float,
    self_friction: float,
    ground_friction: float,
    tether_anchor: wp.array(dtype=wp.int32),  # (P,) particle index of the nearest grasped vertex, -1 = none
    tether_length: wp.array(dtype=wp.float32),  # (P,) its material distance
    inv_dt: float,
    x_out: wp.array(dtype=wp.vec3),  # (P,) solved positions
    v_out: wp.array(dtype=wp.vec3),  # (P,) (x_out - x) / dt
):
    p = wp.tid()
    b = p // num_vertices
    xp = x_pred[p]
    w = inv_mass[p]
    if w == 0.0:
        x_out[p] = xp
        v_out[p] = (xp - x[p]) * inv_dt
        return
    i = p - b * num_vertices
    base = b * num_vertices

    # ---- distance constraints (stretch / shear / bend), averaged Jacobi XPBD, one iteration per substep
    corr = wp.vec3(0.0)
    count = float(0.0)
    for k in range(nbr_offsets[i], nbr_offsets[i + 1]):
        q = base + nbr_index[k]
        d = xp - x_pred[q]
        length = wp.length(d)
        if length > 1.0e-9:
            c = length - nbr_rest[k]
            dlambda = -c / (w + inv_mass[q] + nbr_alpha[k])
            corr = corr + d * (w * dlambda / length)
            count += 1.0
    if count > 0.0:
        corr = corr * (relaxation / count)

    # ---- self-collision against non-neighbouring particles of the same episode (grouped hash grid)
    ccorr = wp.vec3(0.0)
    ccount = float(0.0)
    ui = uv[i]
    query = wp.hash_grid_query(grid, xp, query_radius, b)
    other = int(0)
    while wp.hash_grid_query_next(query, other):
        j = other - base
        if j == i:
            continue
        if wp.length(uv[j] - ui) < rest_skip:
            continue  # rest neighbours: their distance is the constraints' business
        xo = x_pred[other]
        d = xp - xo
        length = wp.length(d)
        if length < collision_distance and length > 1.0e-9:
            n = d / length
            share = w / (w + inv_mass[other])
            push = n * ((collision_distance - length) * share)
            # Friction between layers: cancel part of the tangential relative motion over the substep.
            rel = (xp - x[p]) - (xo - x[other])
            tang = rel - n * wp.dot(rel, n)
            tang_len = wp.length(tang)
            limit = self_friction * (collision_distance - length)
            if tang_len > 1.0e-12:
                push = push - tang * (wp.min(tang_len, limit) / tang_len * share)
            ccorr = ccorr + push
            ccount += 1.0
    if ccount > 0.0:
        ccorr = ccorr / ccount

    out = xp + corr + ccorr
    # ---- long-range attachment (Kim et al. 2012): never farther from the pinch than the material distance, so
    # the gripper cannot over-stretch the cloth however slowly Jacobi propagates its pull.
    anchor_p = tether_anchor[p]
    if anchor_p >= 0:
        d = out - x_pred[anchor_p]
        length = wp.length(d)
        if length > tether_length[p]:
            out = x_pred[anchor_p] + d * (tether_length[p] / length)
    out = ground_contact(out, x[p], ground_friction)
    x_out[p] = out
    v_out[p] = (out - x[p]) * inv_dt
