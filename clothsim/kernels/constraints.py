"""The constraint projections, Gauss-Seidel over colour classes: the bilateral XPBD distance constraints (stretch,
shear, bend), the unilateral long-range limits (vertices 2-8 edges apart never farther than their material
distance) and the strain band (Provot 1995: an edge outside +-strain_limit projected back onto the band, or past
its edge into it when over-relaxed), with the serial schedule's sweep over an episode's edges."""

from __future__ import annotations

import warp as wp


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
