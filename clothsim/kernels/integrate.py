"""The substep's start and end for one particle: the prediction (gravity, implicit air drag, internal damping
along the mesh edges, Coulomb friction on the ground; a grasped vertex on its commanded path) and the finish (the
ground plane y = 0, then the velocity of the solved position)."""

from __future__ import annotations

import warp as wp

ON_GROUND = wp.constant(1.0e-5)  # a particle this close above y = 0 rests on the floor (friction, contact pushes)


@wp.func
def predict_particle(
    p: int,
    b: int,  # p's episode, p // num_vertices (the callers know it: no integer division per particle)
    x: wp.array(dtype=wp.vec3),  # (P,) positions at the start of the substep
    v: wp.array(dtype=wp.vec3),  # (P,) velocities from the previous substep
    inv_mass: wp.array(dtype=wp.float32),  # (P,) 0 = grasped (kinematic)
    anchor: wp.array(dtype=wp.vec3),  # (P,) positions at the start of the control step
    action: wp.array(dtype=wp.vec3),  # (B,) gripper displacement of this control step
    nbr_offsets: wp.array(dtype=wp.int32),  # (N+1,) CSR over template vertices: their mesh-edge neighbours
    nbr_index: wp.array(dtype=wp.int32),  # (M,) neighbour template vertex
    nbr_inv_rest_sq: wp.array(dtype=wp.float32),  # (M,) 1 / rest length^2 of that edge
    damping_share: wp.array(dtype=wp.float32),  # (N,) internal damping / the vertex's edge count
    num_vertices: int,
    frac: float,  # fraction of the control step reached at the end of this substep
    dt: float,
    gravity: float,
    drag_factor: float,  # 1 / (1 + air_drag * dt): implicit linear drag
    ground_friction: float,
    x_pred: wp.array(dtype=wp.vec3),  # (P,) out
):
    if inv_mass[p] == 0.0:
        # Kinematic: the pinch is exactly on the commanded path (frac = 1 on the last substep gives anchor + action).
        x_pred[p] = anchor[p] + action[b] * frac
        return
    i = p - b * num_vertices
    base = b * num_vertices
    xi = x[p]
    vi = v[p]
    # Internal damping: remove part of the relative velocity along each mesh edge (kills stretch jitter, leaves
    # rigid motion and free fall untouched): the mean over the edges of d (d . dv) / L^2, the relative velocity's
    # part along the edge with the rest length L for |d| (edges stay within 10 % of it): no division per edge.
    dv = wp.vec3(0.0)
    for k in range(nbr_offsets[i], nbr_offsets[i + 1]):
        q = base + nbr_index[k]
        d = x[q] - xi
        dv = dv + d * (wp.dot(v[q] - vi, d) * nbr_inv_rest_sq[k])
    vi = vi + dv * damping_share[i]
    vi = (vi + wp.vec3(0.0, -gravity * dt, 0.0)) * drag_factor
    if xi[1] <= ON_GROUND:
        # On the ground: Coulomb friction with the weight as normal force removes up to mu * g * dt of sliding
        # speed. Acting on the velocity (before the constraints) it never undoes a constraint's pull.
        vt = wp.vec3(vi[0], 0.0, vi[2])
        limit = ground_friction * gravity * dt
        speed_sq = wp.dot(vt, vt)
        if speed_sq < limit * limit * 0.9999:
            vi = vi - vt  # sticks (min(speed, limit) / speed = 1 exactly): no square root, no division
        else:
            speed = wp.sqrt(speed_sq)
            if speed > 0.0:
                vi = vi - vt * (wp.min(speed, limit) / speed)
    x_pred[p] = xi + vi * dt


@wp.func
def above_ground(xp: wp.vec3) -> wp.vec3:
    # The ground plane y = 0.
    return wp.vec3(xp[0], wp.max(xp[1], 0.0), xp[2])


@wp.func
def clamp_to_ground(p: int, x: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=wp.float32)):
    if inv_mass[p] > 0.0:
        x[p] = above_ground(x[p])


@wp.func
def finish_particle(
    p: int,
    x: wp.array(dtype=wp.vec3),  # (P,) positions at the start of the substep
    x_out: wp.array(dtype=wp.vec3),  # (P,) solved positions, clamped to the ground here
    inv_mass: wp.array(dtype=wp.float32),  # (P,)
    inv_dt: float,
    v_out: wp.array(dtype=wp.vec3),  # (P,) (x_out - x) / dt
):
    # The end of a free particle's substep: the ground plane y = 0, after the contacts and again after the strain
    # limiting that follows them (an edge pulled toward a particle on the floor may point below it), and the
    # velocity of the final position.
    if inv_mass[p] == 0.0:
        return  # kinematic: exactly on the commanded path, its velocity set by the contact pass
    finish_at(p, x_out[p], x, inv_dt, x_out, v_out)


@wp.func
def finish_at(p: int, xp: wp.vec3, x: wp.array(dtype=wp.vec3), inv_dt: float, x_out: wp.array(dtype=wp.vec3),
              v_out: wp.array(dtype=wp.vec3)):
    # finish_particle on a free particle's solved position xp in hand: the ground, then the velocity.
    xo = above_ground(xp)
    x_out[p] = xo
    v_out[p] = (xo - x[p]) * inv_dt
