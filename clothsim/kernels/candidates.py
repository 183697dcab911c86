"""Self-collision candidates (Verlet lists): which particles each particle may touch, from one hash grid over the
batch or a dense grid per episode (CPU; CUDA's default is counting_grid.py), each list sorted so that every grid
finds the same contacts in the same order; and when an episode's lists must be rebuilt (its displacements since the
last rebuild span the skin)."""

from __future__ import annotations

import warp as wp

from clothsim.kernels import MODULE_OPTIONS

wp.set_module_options(MODULE_OPTIONS)


# ------------------------------------------------------------------------------------------------
#                                      Which pairs: the candidate lists (both schedules, at each rebuild)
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
    grid: wp.uint64,  # one grid over all particles (built from x + cloth_offset, without groups)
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
    # The hash-grid query is the expensive part of contact handling; it runs once per rebuild, and the substeps in
    # between only test the particles it found within collision distance + skin. The grid holds every episode's
    # points (each cloth shifted to its own cells, grid_cloth_offsets); the query skips other episodes' by index
    # (a grouped grid's query binary-searches each cell's (cell, episode) keys instead: ~2 x log2 reads per cell,
    # more than the few other points a batch-sized grid leaves in a cell, solver.hash_grid_dims). Within a cell the
    # grid lists points in ascending index either way, so the own points are met in the same order (the same first
    # K at an overflow) and the same set is found.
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
        query = wp.hash_grid_query(grid, xp + cloth_offset[b], query_radius)
        other = wp.int32(0)
        while wp.hash_grid_query_next(query, other):
            if other >= base and other < base + num_vertices:  # this episode's (nested: uv is indexed below)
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
