"""The tethers: every free particle kept within its material distance of every grasped vertex (long-range
attachments, Kim et al. 2012), and the reach within which all of a particle's tethers are slack (computed at the
grasp, so the pass skips those particles)."""

from __future__ import annotations

import warp as wp

from clothsim.kernels import MODULE_OPTIONS

wp.set_module_options(MODULE_OPTIONS)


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
