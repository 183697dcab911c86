"""Self-collision, one Jacobi pass per particle over its contact candidates (candidates.py): over-relaxed pushes to
the collision distance with friction between layers, a push against a particle on the floor given whole to the one
above; and the settle iterations' position-only variant."""

from __future__ import annotations

import warp as wp

from clothsim.kernels.integrate import ON_GROUND, finish_at

CONTACT_OMEGA = wp.constant(1.5)  # over-relaxation of the Jacobi contact pass (see contact_particle)


@wp.func
def contact_correction(
    p: int,
    xp: wp.vec3,  # the free particle's position
    x: wp.array(dtype=wp.vec3),  # (P,) positions at the start of the substep (friction)
    x_pos: wp.array(dtype=wp.vec3),  # (P,) the positions being separated
    inv_mass: wp.array(dtype=wp.float32),
    candidates: wp.array(dtype=wp.int32),  # (P * K,) contact candidates of each particle (collect_candidates)
    candidate_count: wp.array(dtype=wp.int32),  # (P,) how many of its K slots are used
    max_candidates: int,  # K
    collision_distance: float,
    self_friction: float,  # 0: no friction (x is not read)
    activation: float,  # a pair closer than this is pushed apart to the collision distance (<= collision_distance)
) -> wp.vec3:
    # ---- self-collision against the non-neighbouring particles of the same episode found at the last grid
    # rebuild (a Verlet list: rest neighbours are already filtered out), Jacobi: this particle's share of the pushes
    w = inv_mass[p]
    ccorr = wp.vec3(0.0)
    ccount = wp.float32(0.0)
    # Most candidates are not in contact: a squared-distance test against a bound a hair above the activation
    # distance spares their square roots, and the exact test below decides (so the result is the same bits).
    reach_sq = activation * activation * 1.0001
    for k in range(candidate_count[p]):
        other = candidates[p * max_candidates + k]
        xo = x_pos[other]
        d = xp - xo
        length_sq = wp.dot(d, d)
        if length_sq >= reach_sq:
            continue
        length = wp.sqrt(length_sq)
        if length < activation and length > 1.0e-9:
            n = d / length
            w_other = inv_mass[other]
            if xo[1] <= ON_GROUND and n[1] > 0.0:
                # The other particle rests on the ground, which takes its half of the push (the clamp below undoes
                # it): this one takes the whole push, or a layer sags into the one lying on the floor.
                w_other = 0.0
            share = w / (w + w_other)
            push = n * ((collision_distance - length) * share)
            if self_friction > 0.0:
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
        # Jacobi over the contacts with over-relaxation (Macklin et al. 2014): the summed pushes scaled by
        # omega / n, never beyond one push's own size (omega = 1.5). Plain averaging (1 / n) left a particle
        # pressed by several others short of the collision distance (0.6 of it in folds).
        ccorr = ccorr * (CONTACT_OMEGA / wp.max(ccount, CONTACT_OMEGA))
    return ccorr


@wp.func
def contact_particle(
    p: int,
    x: wp.array(dtype=wp.vec3),  # (P,) positions at the start of the substep
    x_pred: wp.array(dtype=wp.vec3),  # (P,) positions after the distance constraints
    inv_mass: wp.array(dtype=wp.float32),  # (P,)
    candidates: wp.array(dtype=wp.int32),  # (P * K,) contact candidates of each particle (collect_candidates)
    candidate_count: wp.array(dtype=wp.int32),  # (P,) how many of its K slots are used
    max_candidates: int,  # K
    collision_distance: float,
    self_friction: float,
    inv_dt: float,
    x_out: wp.array(dtype=wp.vec3),  # (P,) solved positions
    v_out: wp.array(dtype=wp.vec3),  # (P,) (x_out - x) / dt
):
    xp = x_pred[p]
    w = inv_mass[p]
    if w == 0.0:
        x_out[p] = xp
        v_out[p] = (xp - x[p]) * inv_dt
        return

    finish_at(p, xp + contact_correction(p, xp, x, x_pred, inv_mass, candidates, candidate_count, max_candidates,
                                         collision_distance, self_friction, collision_distance),
              x, inv_dt, x_out, v_out)


@wp.func
def separate_particle(
    p: int,
    x: wp.array(dtype=wp.vec3),  # (P,) positions
    inv_mass: wp.array(dtype=wp.float32),
    candidates: wp.array(dtype=wp.int32), candidate_count: wp.array(dtype=wp.int32), max_candidates: int,
    collision_distance: float,
    activation: float,  # pairs closer than this are pushed to the collision distance
    x_out: wp.array(dtype=wp.vec3),  # (P,) out: x pushed out of contact (Jacobi), no friction
) -> int:
    # The settle iterations' contact pass (positions only); 1 if the particle was pushed.
    xp = x[p]
    x_out[p] = xp
    if inv_mass[p] == 0.0:
        return 0
    ccorr = contact_correction(p, xp, x, x, inv_mass, candidates, candidate_count, max_candidates,
                               collision_distance, 0.0, activation)
    x_out[p] = xp + ccorr
    if ccorr[0] == 0.0 and ccorr[1] == 0.0 and ccorr[2] == 0.0:
        return 0
    return 1
