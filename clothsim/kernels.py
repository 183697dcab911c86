"""Warp kernels of the XPBD cloth solver. Per substep: predict, Gauss-Seidel over the constraint colours, tethers,
strain limiting, the candidate-list rebuilds that are due, contacts, strain limiting again; per control step, after
the last substep, the settle iterations (positions only: contacts, the strain band over-relaxed, the ground).

The physics lives in three `wp.func`s (`predict_particle`, `project_pair`, `contact_particle`) that two schedules
share. On CUDA, one launch per stage and colour parallelises over B x (particles or constraints of a colour). On
the CPU, where Warp runs a launch's threads one after another, the launch overhead of ~30 colour launches per substep
dominated; `control_step_serial` runs one episode's substeps in one thread, visiting particles and constraints in
the same order, so it computes the same numbers, with all of a control step's substeps and candidate rebuilds in
one launch (on per-episode dense grids; a grouped hash grid, whose build is a host call, runs the parallel schedule).
Both take their self-collision candidates from Verlet lists rebuilt when an episode has moved by the skin
(`rebuild_due`): `collect_candidates` from one grouped hash grid (CUDA), `collect_episode_candidates` from a dense
grid per episode (CPU).

All particle arrays are flat over the batch: particle p = b * N + i for episode b, template vertex i. Template
data (constraint adjacency, material coordinates) is shared by every episode and indexed by i.

Every thread writes only particles it owns (its own, or the two of a constraint in a colour class where no two
constraints share a vertex), reading others from the previous buffer. There are no atomics, so results are
identical run to run on any device and do not depend on how many other episodes share the launch.
"""

from __future__ import annotations

import warp as wp

# No kernel here is differentiated: without the adjoint code a cold compile takes ~5 s instead of ~15 s on the CPU.
# -O3 on the CPU too (Warp's default there is -O2; CUDA builds use -O3): ~4 % off a CPU control step.
wp.set_module_options({"enable_backward": False, "optimization_level": 3})

CONTACT_OMEGA = wp.constant(1.5)  # over-relaxation of the Jacobi contact pass (see contact_particle)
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
def project_to_band(
    x_pred: wp.array(dtype=wp.vec3),  # (P,) updated in place
    inv_mass: wp.array(dtype=wp.float32),  # (P,)
    b: int,
    num_vertices: int,
    vi: int,  # template vertices of the pair in episode b
    vj: int,
    lo: float,  # the pair's distance is moved into [lo, hi] (a hard projection: the strain band)
    hi: float,
    omega: float,  # relaxation: 1 projects onto the band's edge, > 1 past it into the band (SOR)
    dead: float,  # the pair is left alone within [lo - dead, hi + dead] (a tolerance; 0: none)
) -> int:
    # 1 if the pair was moved, else 0.
    i = b * num_vertices + vi
    j = b * num_vertices + vj
    d = x_pred[i] - x_pred[j]
    length_sq = wp.dot(d, d)
    if length_sq <= (hi + dead) * (hi + dead) and length_sq >= (lo - dead) * (lo - dead):
        return 0  # inside the band (an inactive limit): no square root, no masses read
    wi = inv_mass[i]
    wj = inv_mass[j]
    if wi + wj == 0.0:
        return 0
    length = wp.sqrt(length_sq)
    if length < 1.0e-9:
        return 0
    # x_i += n wi dlambda with n = d / length, dlambda = -(length - target) / (wi + wj): one division
    scale = omega * (wp.clamp(length, lo, hi) - length) / (length * (wi + wj))
    x_pred[i] = x_pred[i] + d * (wi * scale)
    x_pred[j] = x_pred[j] - d * (wj * scale)
    return 1


@wp.func
def project_distance(
    x_pred: wp.array(dtype=wp.vec3),  # (P,) updated in place
    inv_mass: wp.array(dtype=wp.float32),  # (P,)
    i: int,  # the pair's particles
    j: int,
    rest: float,
    alpha: float,  # XPBD compliance / dt^2
):
    # A bilateral XPBD distance constraint, always active (~half of a CPU substep is these): no band test and no
    # clamp, unlike `project_to_band`.
    d = x_pred[i] - x_pred[j]
    wi = inv_mass[i]
    wj = inv_mass[j]
    w = wi + wj
    if w == 0.0:
        return
    length = wp.sqrt(wp.dot(d, d))
    if length < 1.0e-9:
        return
    scale = (rest - length) / (length * (w + alpha))
    x_pred[i] = x_pred[i] + d * (wi * scale)
    x_pred[j] = x_pred[j] - d * (wj * scale)


@wp.func
def project_pair(
    b: int,
    c: int,
    x_pred: wp.array(dtype=wp.vec3),  # (P,) updated in place
    inv_mass: wp.array(dtype=wp.float32),  # (P,)
    pair_i: wp.array(dtype=wp.int32),  # (C,) template vertex, constraints sorted by colour
    pair_j: wp.array(dtype=wp.int32),  # (C,)
    rest: wp.array(dtype=wp.float32),  # (C,) rest distance
    alpha: wp.array(dtype=wp.float32),  # (C,) compliance / dt^2 (XPBD alpha tilde)
    num_vertices: int,
):
    # One colour = constraints sharing no vertex, so each thread owns both of its particles: Gauss-Seidel across
    # colours, race-free within one, and deterministic.
    base = b * num_vertices
    project_distance(x_pred, inv_mass, base + pair_i[c], base + pair_j[c], rest[c], alpha[c])


@wp.func
def project_limit(
    b: int,
    c: int,
    x_pred: wp.array(dtype=wp.vec3),  # (P,) updated in place
    inv_mass: wp.array(dtype=wp.float32),  # (P,)
    pair_i: wp.array(dtype=wp.int32),  # (L,) template vertex, limits sorted by colour
    pair_j: wp.array(dtype=wp.int32),  # (L,)
    max_distance: wp.array(dtype=wp.float32),  # (L,) the material distance
    num_vertices: int,
):
    # A hard unilateral limit |x_i - x_j| <= max_distance (the long-range limits between vertices 2-8 edges apart,
    # which move a pull several edges per sweep and keep the cloth from over-stretching at few iterations):
    # one comparison for an inactive limit, an active one projected onto the limit without compliance.
    base = b * num_vertices
    i = base + pair_i[c]
    j = base + pair_j[c]
    d = x_pred[i] - x_pred[j]
    hi = max_distance[c]
    if wp.dot(d, d) > hi * hi:
        project_distance(x_pred, inv_mass, i, j, hi, 0.0)


@wp.func
def tether_particle(
    p: int,
    b: int,  # p's episode
    x_pred: wp.array(dtype=wp.vec3),  # (P,) updated in place (grasped vertices, the only ones read, never move)
    inv_mass: wp.array(dtype=wp.float32),  # (P,)
    uv: wp.array(dtype=wp.vec2),  # (N,) material coordinates
    num_vertices: int,
    grasp_index: wp.array(dtype=wp.int32),  # (B * G,) particle index of each grasped vertex, -1 pads the row
    max_grasped: int,  # G
    pinch_offset: wp.array(dtype=wp.vec3),  # (B,) the pinch's centre minus its first vertex (it moves rigidly)
    tether_reach: wp.array(dtype=wp.float32),  # (P,) squared distance from the pinch centre within which all slack
):
    if inv_mass[p] == 0.0:
        return
    first = grasp_index[b * max_grasped]
    if first < 0:
        return  # nothing grasped
    xp = x_pred[p]
    # Every tether of p is slack while p is nearer the pinch centre than its reach (`tether_reach`: the material
    # distance to the nearest pinch vertex less the pinch's radius, by the triangle inequality): one distance instead
    # of G, and the same result (nothing below would move p).
    from_centre = xp - (x_pred[first] + pinch_offset[b])
    if wp.dot(from_centre, from_centre) < tether_reach[p]:
        return
    base = b * num_vertices
    ui = uv[p - base]
    # ---- long-range attachments (Kim et al. 2012) to EVERY grasped vertex: never farther from a pinch vertex than
    # the material distance. One tether to the nearest pinch vertex leaves the first rings around the pinch free to
    # stretch (they carry the whole cloth's weight and one Gauss-Seidel pass per substep cannot transmit it); the
    # full set pins them between the pinch vertices, like the cloth's real geodesic limit.
    for g in range(max_grasped):
        a = grasp_index[b * max_grasped + g]
        if a < 0:
            break
        du = uv[a - base] - ui
        d = xp - x_pred[a]
        length_sq = wp.dot(d, d)
        limit_sq = wp.dot(du, du)
        if length_sq > limit_sq:  # squared: the square root only for a taut tether
            xp = x_pred[a] + d * wp.sqrt(limit_sq / length_sq)
    x_pred[p] = xp


@wp.kernel
def tether_bounds(
    x: wp.array(dtype=wp.vec3),  # (P,) positions at the grasp (the pinch only translates after it)
    uv: wp.array(dtype=wp.vec2),  # (N,)
    grasp_index: wp.array(dtype=wp.int32),  # (B * G,) as tether_particle's
    max_grasped: int,
    num_vertices: int,
    margin: float,  # metres off each reach: float32 rounding of positions and of the pinch's summed actions
    pinch_offset: wp.array(dtype=wp.vec3),  # (B,) out: the pinch centre minus its first vertex
    tether_reach: wp.array(dtype=wp.float32),  # (P,) out: squared reach (0: never skipped)
):
    # What lets tether_particle skip a particle whose tethers are all slack: its material distance to the nearest
    # pinch vertex less the pinch's radius about its centre (and the margin). A particle nearer the centre than that
    # is nearer every pinch vertex than their material distance (triangle inequality): no tether of it is taut.
    p = wp.tid()
    b = p // num_vertices
    base = b * num_vertices
    tether_reach[p] = 0.0
    first = grasp_index[b * max_grasped]
    if first < 0:  # nothing grasped (or no tethers)
        if p == base:
            pinch_offset[b] = wp.vec3(0.0)
        return
    centre = wp.vec3(0.0)
    count = wp.float32(0.0)  # dynamic loop variable
    for g in range(max_grasped):
        a = grasp_index[b * max_grasped + g]
        if a < 0:
            break
        centre = centre + x[a]
        count += 1.0
    centre = centre / count
    if p == base:
        pinch_offset[b] = centre - x[first]
    ui = uv[p - base]
    radius = wp.float32(0.0)  # dynamic loop variable
    nearest_sq = wp.float32(1.0e30)  # dynamic loop variable
    for g in range(max_grasped):
        a = grasp_index[b * max_grasped + g]
        if a < 0:
            break
        radius = wp.max(radius, wp.length(x[a] - centre))
        du = uv[a - base] - ui
        nearest_sq = wp.min(nearest_sq, wp.dot(du, du))
    slack = wp.sqrt(nearest_sq) - radius - margin
    if slack > 0.0:
        tether_reach[p] = slack * slack


@wp.func
def limit_strain_pair(
    b: int,
    c: int,
    x_pred: wp.array(dtype=wp.vec3),  # (P,) updated in place
    inv_mass: wp.array(dtype=wp.float32),  # (P,)
    pair_i: wp.array(dtype=wp.int32),  # (E,) template vertex, mesh edges sorted by colour
    pair_j: wp.array(dtype=wp.int32),  # (E,)
    rest: wp.array(dtype=wp.float32),  # (E,) rest length
    strain_limit: float,  # |l - L| / L allowed before the edge is projected back to the band's edge
    omega: float,  # 1: onto the band's edge; > 1: over-relaxed, into the band
    tolerance: float,  # strain beyond the band left alone (0: none)
    num_vertices: int,
) -> int:
    return project_to_band(x_pred, inv_mass, b, num_vertices, pair_i[c], pair_j[c], rest[c] * (1.0 - strain_limit),
                           rest[c] * (1.0 + strain_limit), omega, rest[c] * tolerance)


@wp.func
def strain_sweep(
    b: int, x: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=wp.float32), edge_i: wp.array(dtype=wp.int32),
    edge_j: wp.array(dtype=wp.int32), edge_rest: wp.array(dtype=wp.float32), num_edges: int, strain_limit: float,
    omega: float, tolerance: float, num_vertices: int,
) -> int:
    """The serial schedule's Gauss-Seidel sweep of `limit_strain_pair` over an episode's edges (in colour order);
    how many edges it moved. A sweep that moved none left every edge in the band: another would move none either."""
    moved = wp.int32(0)  # dynamic loop variable
    for c in range(num_edges):
        moved += limit_strain_pair(b, c, x, inv_mass, edge_i, edge_j, edge_rest, strain_limit, omega, tolerance,
                                   num_vertices)
    return moved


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


# ------------------------------------------------------------------------------------------------
#                                      Contact candidates (both schedules, at each grid rebuild)
# ------------------------------------------------------------------------------------------------

@wp.func
def in_contact_range(xi: wp.vec3, xj: wp.vec3, ui: wp.vec2, uj: wp.vec2, radius_sq: float, rest_skip_sq: float) -> bool:
    """A candidate pair: far apart on the cloth (rest neighbours are the constraints' business) and within the query
    radius in space (a grid query returns whole cells, not a sphere). Squared distances: no square roots; one select,
    not two branches (most pairs tested are rest neighbours, whose rejection a branch per test mispredicts)."""
    du = uj - ui
    dx = xj - xi
    return wp.where(wp.dot(du, du) >= rest_skip_sq, wp.dot(dx, dx) < radius_sq, False)


@wp.func
def store_candidate(p: int, other: int, max_candidates: int, count: int, candidates: wp.array(dtype=wp.int32),
                    overflow: wp.array(dtype=wp.int32)) -> int:
    """Append `other` to p's candidate list (or flag the overflow); the new count."""
    if count < max_candidates:
        candidates[p * max_candidates + count] = other
    else:
        overflow[p] = 1
    return count + 1


@wp.func
def sort_candidates(p: int, count: int, max_candidates: int, candidates: wp.array(dtype=wp.int32)):
    """Insertion sort of p's list (a handful of entries): the contact pass then sums a particle's contacts in one
    order whichever grid found them, so every grid layout gives bit-identical trajectories."""
    first = p * max_candidates
    for a in range(1, count):
        value = candidates[first + a]
        k = a - 1
        while k >= 0 and candidates[first + k] > value:
            candidates[first + k + 1] = candidates[first + k]
            k -= 1
        candidates[first + k + 1] = value


@wp.kernel
def collect_candidates(
    x: wp.array(dtype=wp.vec3),  # (P,) positions at the rebuild (what the grid holds, before the cloth offset)
    inv_mass: wp.array(dtype=wp.float32),  # (P,)
    uv: wp.array(dtype=wp.vec2),  # (N,)
    grid: wp.uint64,  # one grid over all particles, group = episode
    cloth_offset: wp.array(dtype=wp.vec3),  # (B,)
    num_vertices: int,
    query_radius: float,  # collision distance + skin
    rest_skip: float,
    max_candidates: int,  # K
    rebuild_flag: wp.array(dtype=wp.int32),  # (B,) 1: this episode's lists are rebuilt now (flag_rebuilds)
    x_ref: wp.array(dtype=wp.vec3),  # (P,) out: the positions the lists were built from
    candidates: wp.array(dtype=wp.int32),  # (P * K,) out
    candidate_count: wp.array(dtype=wp.int32),  # (P,) out
    overflow: wp.array(dtype=wp.int32),  # (P,) set to 1 (never cleared here) when more than K were in range
):
    # The grouped hash-grid query (group = episode) is the expensive part of contact handling; it runs once per
    # rebuild, and the substeps in between only test the particles it found within collision distance + skin.
    p = wp.tid()
    b = p // num_vertices
    if rebuild_flag[b] == 0:
        return  # this episode keeps its lists
    base = b * num_vertices
    x_ref[p] = x[p]
    count = wp.int32(0)  # dynamic loop variable
    if inv_mass[p] > 0.0:  # grasped vertices are kinematic and never pushed
        xp = x[p]
        ui = uv[p - base]
        radius_sq = query_radius * query_radius
        skip_sq = rest_skip * rest_skip
        query = wp.hash_grid_query(grid, xp + cloth_offset[b], query_radius, b)
        other = wp.int32(0)
        while wp.hash_grid_query_next(query, other):
            if other != p and in_contact_range(xp, x[other], ui, uv[other - base], radius_sq, skip_sq):
                count = store_candidate(p, other, max_candidates, count, candidates, overflow)
    count = wp.min(count, max_candidates)
    sort_candidates(p, count, max_candidates, candidates)
    candidate_count[p] = count


@wp.func
def cell_gap(offset: int, home: int, rel: float, size: float) -> float:
    """Along one axis, the distance from a particle at `rel` (in cell units) of cell `home` to cell home + offset
    (offset -1, 0 or 1; 0 for its own cell)."""
    if offset == 1:
        return (float(home + 1) - rel) * size
    if offset == -1:
        return (rel - float(home)) * size
    return 0.0


@wp.func
def collect_episode_candidates(
    b: int,  # the episode
    x: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=wp.float32), uv: wp.array(dtype=wp.vec2),
    num_vertices: int, query_radius: float, rest_skip: float, max_candidates: int,
    grid_dim: int,  # D: at most D cells per axis over the episode's bounding box
    cell_start: wp.array(dtype=wp.int32),  # (B * (D^3 + 1),) scratch: first sorted slot of each cell
    cell_fill: wp.array(dtype=wp.int32),  # (B * D^3,) scratch: next free slot of each cell while sorting
    sorted_particle: wp.array(dtype=wp.int32),  # (P,) scratch: the episode's vertices ordered by cell
    particle_cell: wp.array(dtype=wp.int32),  # (P,) scratch
    x_ref: wp.array(dtype=wp.vec3),  # (P,) out: the positions the lists were built from
    candidates: wp.array(dtype=wp.int32), candidate_count: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
):
    # The CPU's variant: one thread per episode counting-sorts its particles into a dense grid over its own bounding
    # box (cells >= query radius, so a query spans at most 3 per axis; as many per axis as the box needs, so a flat
    # cloth sorts into ~21 x 1 x 21 cells, not D^3) and scans the neighbour cells as plain array ranges.
    n = num_vertices
    base = b * n
    lo = x[base]
    hi = x[base]
    for i in range(n):
        lo = wp.min(lo, x[base + i])
        hi = wp.max(hi, x[base + i])
    ext = hi - lo
    d = float(grid_dim)
    cell = wp.vec3(wp.max(query_radius, ext[0] / d * 1.0001), wp.max(query_radius, ext[1] / d * 1.0001),
                   wp.max(query_radius, ext[2] / d * 1.0001))
    inv_cell = wp.cw_div(wp.vec3(1.0), cell)
    nx = wp.min(grid_dim, int(ext[0] * inv_cell[0]) + 1)
    ny = wp.min(grid_dim, int(ext[1] * inv_cell[1]) + 1)
    nz = wp.min(grid_dim, int(ext[2] * inv_cell[2]) + 1)
    cells = nx * ny * nz
    cs = b * (grid_dim * grid_dim * grid_dim + 1)
    cf = b * grid_dim * grid_dim * grid_dim
    for c in range(cells + 1):
        cell_start[cs + c] = 0
    for i in range(n):
        r = wp.cw_mul(x[base + i] - lo, inv_cell)
        c = (wp.min(int(r[0]), nx - 1) * ny + wp.min(int(r[1]), ny - 1)) * nz + wp.min(int(r[2]), nz - 1)
        particle_cell[base + i] = c
        cell_start[cs + c + 1] = cell_start[cs + c + 1] + 1
    for c in range(cells):
        cell_start[cs + c + 1] = cell_start[cs + c + 1] + cell_start[cs + c]
        cell_fill[cf + c] = cell_start[cs + c]
    for i in range(n):  # in vertex order: each cell lists its vertices ascending
        c = particle_cell[base + i]
        sorted_particle[base + cell_fill[cf + c]] = i
        cell_fill[cf + c] = cell_fill[cf + c] + 1

    # Each pair once, stored in the list of each of its free particles: a particle scans its own cell for later
    # vertices (a cell lists its vertices ascending) and, of its neighbour cells, only the 13 "forward" ones
    # (lexicographically greater offsets); a pair in two cells is then met from the lower cell only. Cells are
    # numbered z fastest, so the (up to) 3 cells of a neighbour row along z are one range of sorted slots: 5 ranges
    # per particle, not 14 cells (an inner loop over a cell of ~4 vertices cost more in its exit than in its tests).
    # A row, and a row's end cell along z, is skipped when it lies farther than the query radius from the particle
    # (its gap per axis, summed in squares).
    radius_sq = query_radius * query_radius
    skip_sq = rest_skip * rest_skip
    for i in range(n):
        candidate_count[base + i] = 0
        x_ref[base + i] = x[base + i]
    for ka in range(n):  # in sorted order: the own cell's later vertices are the slots after ka
        i = sorted_particle[base + ka]
        p = base + i
        xp = x[p]
        ui = uv[i]
        free_i = inv_mass[p] > 0.0
        count_i = candidate_count[p]  # in a register while p scans: no other pair appends to p's list meanwhile
        c0 = particle_cell[p]
        cz0 = c0 % nz
        cy0 = (c0 // nz) % ny
        cx0 = c0 // (ny * nz)
        rel = wp.cw_mul(xp - lo, inv_cell)  # the particle in cell units
        gz_lo = cell_gap(-1, cz0, rel[2], cell[2])
        gz_hi = cell_gap(1, cz0, rel[2], cell[2])
        for dx in range(0, 2):
            cx = cx0 + dx
            gx = cell_gap(dx, cx0, rel[0], cell[0])
            if cx < nx and gx * gx < radius_sq:
                for dy in range(-1, 2):
                    cy = cy0 + dy
                    gy = cell_gap(dy, cy0, rel[1], cell[1])
                    gxy = gx * gx + gy * gy
                    if (dx > 0 or dy >= 0) and cy >= 0 and cy < ny and gxy < radius_sq:
                        row = cs + (cx * ny + cy) * nz  # cell_start of the row's cell z = 0
                        z_hi = cz0
                        if cz0 + 1 < nz and gxy + gz_hi * gz_hi < radius_sq:
                            z_hi = cz0 + 1
                        k_first = ka + 1  # the own row: the own cell's later slots, then z + 1 (forward)
                        if dx > 0 or dy > 0:
                            z_lo = cz0
                            if cz0 > 0 and gxy + gz_lo * gz_lo < radius_sq:
                                z_lo = cz0 - 1
                            k_first = cell_start[row + z_lo]
                        for kb in range(k_first, cell_start[row + z_hi + 1]):
                            j = sorted_particle[base + kb]
                            if in_contact_range(xp, x[base + j], ui, uv[j], radius_sq, skip_sq):
                                q = base + j
                                if free_i:
                                    count_i = store_candidate(p, q, max_candidates, count_i, candidates, overflow)
                                if inv_mass[q] > 0.0:
                                    candidate_count[q] = store_candidate(q, p, max_candidates, candidate_count[q],
                                                                         candidates, overflow)
        candidate_count[p] = count_i
    for i in range(n):
        count = wp.min(candidate_count[base + i], max_candidates)
        sort_candidates(base + i, count, max_candidates, candidates)
        candidate_count[base + i] = count


@wp.kernel
def collect_candidates_serial(
    x: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=wp.float32), uv: wp.array(dtype=wp.vec2),
    num_vertices: int, query_radius: float, rest_skip: float, max_candidates: int, grid_dim: int,
    cell_start: wp.array(dtype=wp.int32), cell_fill: wp.array(dtype=wp.int32),
    sorted_particle: wp.array(dtype=wp.int32), particle_cell: wp.array(dtype=wp.int32),
    rebuild_flag: wp.array(dtype=wp.int32), x_ref: wp.array(dtype=wp.vec3),
    candidates: wp.array(dtype=wp.int32), candidate_count: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
):
    b = wp.tid()
    if rebuild_flag[b] == 1:
        collect_episode_candidates(b, x, inv_mass, uv, num_vertices, query_radius, rest_skip, max_candidates,
                                   grid_dim, cell_start, cell_fill, sorted_particle, particle_cell, x_ref,
                                   candidates, candidate_count, overflow)


# ------------------------------------------------------------------------------------------------
#                                      When to rebuild (both schedules, before each contact pass)
# ------------------------------------------------------------------------------------------------

@wp.func
def displacement_bounds(x: wp.array(dtype=wp.vec3), x_ref: wp.array(dtype=wp.vec3), first: int, stop: int,
                        stride: int):
    """Per-axis min and max of x - x_ref over particles first, first + stride, ... < stop."""
    lo = wp.vec3(1.0e30)
    hi = wp.vec3(-1.0e30)
    for p in range(first, stop, stride):
        d = x[p] - x_ref[p]
        lo = wp.min(lo, d)
        hi = wp.max(hi, d)
    return lo, hi


@wp.func
def rebuild_due(moved: int, scheduled: int, stale: int, lo: wp.vec3, hi: wp.vec3, skin: float) -> int:
    """1 if an episode's candidate lists must be rebuilt before this contact pass, else 0.

    moved = 1 (SimConfig.rebuild_when_moved): when the displacements since the last rebuild span more than the skin
    (|max - min| per axis, as a vector), or the lists predate the episode (stale, set by reset). Any two particles'
    relative displacement is at most that span, so a pair now closer than the collision distance was within
    collision distance + skin at the last rebuild: the lists hold every contact, and, sorted, sum them in the same
    order as lists rebuilt this substep would (bit-identical trajectories, with far fewer rebuilds in still or rigidly
    carried phases). moved = 0: when `scheduled` (every grid_rebuild_every substeps)."""
    if moved == 0:
        return scheduled
    span = hi - lo
    if stale == 1 or wp.dot(span, span) > skin * skin:
        return 1
    return 0


@wp.func
def rebuild_episode_if_due(
    b: int, positions: wp.array(dtype=wp.vec3), moved: int, scheduled: int, skin: float,
    inv_mass: wp.array(dtype=wp.float32), uv: wp.array(dtype=wp.vec2), num_vertices: int, query_radius: float,
    rest_skip: float, max_candidates: int, grid_dim: int, cell_start: wp.array(dtype=wp.int32),
    cell_fill: wp.array(dtype=wp.int32), sorted_particle: wp.array(dtype=wp.int32),
    particle_cell: wp.array(dtype=wp.int32), x_ref: wp.array(dtype=wp.vec3), stale: wp.array(dtype=wp.int32),
    rebuild_count: wp.array(dtype=wp.int32), candidates: wp.array(dtype=wp.int32),
    candidate_count: wp.array(dtype=wp.int32), overflow: wp.array(dtype=wp.int32),
):
    # The serial schedule's rebuild (one thread per episode): the decision of `rebuild_due` on `positions`, then the
    # dense-grid rebuild from them.
    first = b * num_vertices
    lo = wp.vec3(0.0)
    hi = wp.vec3(0.0)
    if moved == 1:
        lo, hi = displacement_bounds(positions, x_ref, first, first + num_vertices, 1)
    if rebuild_due(moved, scheduled, stale[b], lo, hi, skin) == 1:
        collect_episode_candidates(b, positions, inv_mass, uv, num_vertices, query_radius, rest_skip, max_candidates,
                                   grid_dim, cell_start, cell_fill, sorted_particle, particle_cell, x_ref, candidates,
                                   candidate_count, overflow)
        stale[b] = 0
        rebuild_count[b] = rebuild_count[b] + 1


@wp.kernel
def displacement_partials(x: wp.array(dtype=wp.vec3), x_ref: wp.array(dtype=wp.vec3), num_vertices: int,
                          lanes: int, lo_out: wp.array(dtype=wp.vec3), hi_out: wp.array(dtype=wp.vec3)):
    # (B, lanes) threads: lane s of episode b bounds its particles s, s + lanes, ... (coalesced on a GPU).
    b, s = wp.tid()
    first = b * num_vertices
    lo, hi = displacement_bounds(x, x_ref, first + s, first + num_vertices, lanes)
    lo_out[b * lanes + s] = lo
    hi_out[b * lanes + s] = hi


@wp.kernel
def flag_rebuilds(lo_part: wp.array(dtype=wp.vec3), hi_part: wp.array(dtype=wp.vec3), lanes: int, moved: int,
                  scheduled: int, skin: float, stale: wp.array(dtype=wp.int32), rebuild_flag: wp.array(dtype=wp.int32),
                  rebuild_count: wp.array(dtype=wp.int32)):
    # One thread per episode: min / max are exact, so the lanes' bounds combine to the serial schedule's bits.
    b = wp.tid()
    lo = wp.vec3(1.0e30)
    hi = wp.vec3(-1.0e30)
    if moved == 1:
        for s in range(lanes):
            lo = wp.min(lo, lo_part[b * lanes + s])
            hi = wp.max(hi, hi_part[b * lanes + s])
    due = rebuild_due(moved, scheduled, stale[b], lo, hi, skin)
    rebuild_flag[b] = due
    if due == 1:
        stale[b] = 0
        rebuild_count[b] = rebuild_count[b] + 1


# ------------------------------------------------------------------------------------------------
#                                      Parallel schedule (CUDA)
# ------------------------------------------------------------------------------------------------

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


@wp.kernel
def separate_particles(
    x: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=wp.float32), candidates: wp.array(dtype=wp.int32),
    candidate_count: wp.array(dtype=wp.int32), max_candidates: int, collision_distance: float, activation: float,
    x_out: wp.array(dtype=wp.vec3),
):
    separate_particle(wp.tid(), x, inv_mass, candidates, candidate_count, max_candidates, collision_distance,
                      activation, x_out)


@wp.kernel
def clamp_particles_to_ground(x: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=wp.float32)):
    clamp_to_ground(wp.tid(), x, inv_mass)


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


# ------------------------------------------------------------------------------------------------
#                                      Serial schedule (CPU)
# ------------------------------------------------------------------------------------------------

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
