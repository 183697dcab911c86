"""Contact candidates from a counting-sorted cell table (the parallel schedule's alternative to one `wp.HashGrid`
over the batch): only the particles of the episodes due for a rebuild are sorted, into cells keyed by (episode,
cell), and each pair of them is tested once.

Why: with `wp.HashGrid` the parallel schedule rebuilt the whole batch's grid (a radix sort of every particle) before
every contact pass although ~1 in 8 episodes is due at a time, and each particle's query walked all 27 cells of its
3 x 3 x 3 block, other episodes' points included, and tested every pair twice (once from each end). Here, per rebuild:

    count_cells    each due particle's cell slot (its episode's slots, its cell hashed onto them) and its rank in
                   the slot (an atomic count)
    place_cells    each occupied slot a block of the episode's sorted range (the slot's first particle claims it)
    scatter_cells  each due particle's id, position and uv into its slot's block
    query_cells    per sorted particle (neighbouring threads, neighbouring cells): its own cell's later particles and
                   the 13 "forward" cells of its block (lexicographically greater offsets), each skipped when it lies
                   farther than the query radius; every pair in range appended to the list of each free end
                   (a pair only from the visit of its own cells: a slot may hold several cells)
    finish_lists   sort each list (every layout then sums the same contacts in the same order), empty the table

Each episode owns a power of two >= N slots and the sorted range [b * N, (b + 1) * N). Cells sharing a slot share its
block, so a visit may meet another cell's points: a point in range counts only if it lies in the cell visited (tested
after the distance, so only for the few in range), or a pair met from two visits would be appended twice, and its list
could overflow with fewer than K in range (dropping repeats after the sort would be too late for the overflow flag).
Appends are atomic, so a list's order before its sort, and which candidates an
overflowing list keeps, depend on the thread order; sorted, a list that did not overflow is the same set in the same
order as `candidates.collect_candidates` finds (an overflow flags the episode invalid). Counters are per episode and
each list is sorted in thread-local memory: one counter for the whole batch's blocks and insertion sorts in global
memory were a fifth of a batch-1,024 control step on an H100 (results/profile-sim.md).
"""

from __future__ import annotations

import warp as wp

from clothsim.kernels import MODULE_OPTIONS
from clothsim.kernels.candidates import cell_gap, in_contact_range, sort_candidates

wp.set_module_options(MODULE_OPTIONS)

CULL_SLACK = 1.0e-4  # relative: a cell is skipped only when clearly beyond the radius (float rounding of the gaps)


# ------------------------------------------------------------------------------------------------
#                                      Cells and slots
# ------------------------------------------------------------------------------------------------

@wp.func
def cell_of(x: wp.vec3, inv_cell: float) -> wp.vec3i:
    """The cell holding x (cells of width 1 / inv_cell, unbounded in every direction)."""
    return wp.vec3i(int(wp.floor(x[0] * inv_cell)), int(wp.floor(x[1] * inv_cell)), int(wp.floor(x[2] * inv_cell)))


@wp.func
def in_cell(x: wp.vec3, inv_cell: float, c: wp.vec3i) -> bool:
    """Whether x lies in cell c (the cell `cell_of` gives it: the same arithmetic, so the same answer)."""
    home = cell_of(x, inv_cell)
    return home[0] == c[0] and home[1] == c[1] and home[2] == c[2]


@wp.func
def cell_slot(b: int, c: wp.vec3i, episode_slots: int, slot_mask: int) -> int:
    """The table slot of episode b's cell c: episode b owns slots [b * episode_slots, (b + 1) * episode_slots), its
    cells hashed onto them (a multiplicative hash; unsigned, so it wraps)."""
    h = (wp.uint32(c[0]) * wp.uint32(73856093)) ^ (wp.uint32(c[1]) * wp.uint32(19349663))
    h = h ^ (wp.uint32(c[2]) * wp.uint32(83492791))
    return b * episode_slots + int(h & wp.uint32(slot_mask))


@wp.func
def append_candidate(p: int, other: int, max_candidates: int, candidates: wp.array(dtype=wp.int32),
                     candidate_count: wp.array(dtype=wp.int32), overflow: wp.array(dtype=wp.int32)):
    """Append `other` to p's list from any thread (or flag the overflow)."""
    k = wp.atomic_add(candidate_count, p, 1)
    if k < max_candidates:
        candidates[p * max_candidates + k] = other
    else:
        overflow[p] = 1


LOCAL_SORT = 32  # lists up to this long are sorted in a thread-local vector (registers / L1), longer ones in place
LocalList = wp.types.vector(length=LOCAL_SORT, dtype=wp.int32)


@wp.func
def sort_list(p: int, count: int, max_candidates: int, candidates: wp.array(dtype=wp.int32)):
    """Sort p's list ascending. The appends came in thread order, so an insertion sort moves ~count^2 / 4 entries:
    in global memory every move is a store to L2, hence the local copy for the usual short list."""
    if count > LOCAL_SORT:
        sort_candidates(p, count, max_candidates, candidates)
        return
    first = p * max_candidates
    v = LocalList()
    for a in range(count):
        value = candidates[first + a]
        k = a - 1
        while k >= 0 and v[k] > value:
            v[k + 1] = v[k]
            k -= 1
        v[k + 1] = value
    for a in range(count):
        candidates[first + a] = v[a]


# ------------------------------------------------------------------------------------------------
#                                      The rebuild, launch by launch
# ------------------------------------------------------------------------------------------------

@wp.kernel
def count_cells(
    x: wp.array(dtype=wp.vec3),  # (P,) positions at the rebuild
    num_vertices: int,
    inv_cell: float,  # 1 / cell width (the cell width is the query radius)
    episode_slots: int,  # slots per episode (a power of two)
    slot_mask: int,  # episode_slots - 1, or fewer (a smaller table: tests)
    rebuild_flag: wp.array(dtype=wp.int32),  # (B,) 1: this episode's lists are rebuilt now
    x_ref: wp.array(dtype=wp.vec3),  # (P,) out: the positions the lists are built from
    candidate_count: wp.array(dtype=wp.int32),  # (P,) out: emptied, for the query's appends
    particle_slot: wp.array(dtype=wp.int32),  # (P,) out
    particle_rank: wp.array(dtype=wp.int32),  # (P,) out: the particle's place in its slot's block
    cell_count: wp.array(dtype=wp.int32),  # (B * episode_slots,) in/out: particles per slot (zero between rebuilds)
):
    p = wp.tid()
    b = p // num_vertices
    if rebuild_flag[b] == 0:
        return
    xp = x[p]
    x_ref[p] = xp
    candidate_count[p] = 0
    slot = cell_slot(b, cell_of(xp, inv_cell), episode_slots, slot_mask)
    particle_slot[p] = slot
    particle_rank[p] = wp.atomic_add(cell_count, slot, 1)


@wp.kernel
def place_cells(
    num_vertices: int, rebuild_flag: wp.array(dtype=wp.int32), particle_slot: wp.array(dtype=wp.int32),
    particle_rank: wp.array(dtype=wp.int32), cell_count: wp.array(dtype=wp.int32),
    cell_start: wp.array(dtype=wp.int32),  # (B * episode_slots,) out: first sorted index of each occupied slot
    episode_fill: wp.array(dtype=wp.int32),  # (B,) in/out: sorted indices handed out in the episode (0 before)
):
    # Episode b's particles fill sorted indices [b * N, (b + 1) * N) (its slots hold only its own cells): one counter
    # per episode, so the blocks' claims spread over B addresses instead of queueing on one.
    p = wp.tid()
    b = p // num_vertices
    if rebuild_flag[b] == 0 or particle_rank[p] != 0:
        return
    slot = particle_slot[p]
    cell_start[slot] = b * num_vertices + wp.atomic_add(episode_fill, b, cell_count[slot])


@wp.kernel
def scatter_cells(
    x: wp.array(dtype=wp.vec3), uv: wp.array(dtype=wp.vec2), num_vertices: int,
    rebuild_flag: wp.array(dtype=wp.int32), particle_slot: wp.array(dtype=wp.int32),
    particle_rank: wp.array(dtype=wp.int32), cell_start: wp.array(dtype=wp.int32),
    sorted_id: wp.array(dtype=wp.int32),  # (P,) out: the due episodes' particles, block by block
    sorted_x: wp.array(dtype=wp.vec3),  # (P,) out: their positions (read contiguously by the query)
    sorted_uv: wp.array(dtype=wp.vec2),  # (P,) out: their material coordinates
):
    p = wp.tid()
    b = p // num_vertices
    if rebuild_flag[b] == 0:
        return
    s = cell_start[particle_slot[p]] + particle_rank[p]
    sorted_id[s] = p
    sorted_x[s] = x[p]
    sorted_uv[s] = uv[p - b * num_vertices]


@wp.kernel
def query_cells(
    sorted_id: wp.array(dtype=wp.int32), sorted_x: wp.array(dtype=wp.vec3), sorted_uv: wp.array(dtype=wp.vec2),
    inv_mass: wp.array(dtype=wp.float32),  # (P,)
    num_vertices: int, inv_cell: float, episode_slots: int, slot_mask: int,
    query_radius: float,  # collision distance + skin
    rest_skip: float,
    max_candidates: int,  # K
    rebuild_flag: wp.array(dtype=wp.int32),
    cell_count: wp.array(dtype=wp.int32), cell_start: wp.array(dtype=wp.int32),
    candidates: wp.array(dtype=wp.int32),  # (P * K,) out
    candidate_count: wp.array(dtype=wp.int32),  # (P,) in/out: appended to atomically
    overflow: wp.array(dtype=wp.int32),  # (P,) set to 1 (never cleared here) when more than K were in range
):
    s = wp.tid()  # a sorted index: neighbouring threads query neighbouring cells
    b = s // num_vertices
    if rebuild_flag[b] == 0:
        return
    p = sorted_id[s]
    xp = sorted_x[s]
    up = sorted_uv[s]
    free_p = inv_mass[p] > 0.0
    radius_sq = query_radius * query_radius
    skip_sq = rest_skip * rest_skip
    reach = query_radius * inv_cell
    reach_sq = reach * reach * (1.0 + CULL_SLACK) + CULL_SLACK
    rel = xp * inv_cell
    home = cell_of(xp, inv_cell)
    for dx in range(-1, 2):
        gx = cell_gap(dx, home[0], rel[0], 1.0)  # in cell units
        for dy in range(-1, 2):
            gy = cell_gap(dy, home[1], rel[1], 1.0)
            for dz in range(-1, 2):
                # forward offsets only (and the own cell): a pair in two cells is met from one of them
                forward = dx > 0 or (dx == 0 and (dy > 0 or (dy == 0 and dz >= 0)))
                gz = cell_gap(dz, home[2], rel[2], 1.0)
                if forward and gx * gx + gy * gy + gz * gz <= reach_sq:
                    own = dx == 0 and dy == 0 and dz == 0
                    cell = wp.vec3i(home[0] + dx, home[1] + dy, home[2] + dz)
                    slot = cell_slot(b, cell, episode_slots, slot_mask)
                    first = cell_start[slot]
                    for k in range(first, first + cell_count[slot]):
                        q = sorted_id[k]
                        if not own or q > p:
                            xq = sorted_x[k]
                            # the slot may hold other cells' points too: only this cell's count here (met from
                            # their own cell's visit, a pair would be appended twice, inflating the list)
                            if in_contact_range(xp, xq, up, sorted_uv[k], radius_sq, skip_sq) and in_cell(
                                    xq, inv_cell, cell):
                                if free_p:
                                    append_candidate(p, q, max_candidates, candidates, candidate_count, overflow)
                                if inv_mass[q] > 0.0:
                                    append_candidate(q, p, max_candidates, candidates, candidate_count, overflow)


@wp.kernel
def finish_lists(
    num_vertices: int, max_candidates: int, rebuild_flag: wp.array(dtype=wp.int32),
    particle_slot: wp.array(dtype=wp.int32), candidates: wp.array(dtype=wp.int32),
    candidate_count: wp.array(dtype=wp.int32), cell_count: wp.array(dtype=wp.int32),
    episode_fill: wp.array(dtype=wp.int32),
):
    p = wp.tid()
    b = p // num_vertices
    if rebuild_flag[b] == 0:
        return
    if p == b * num_vertices:
        episode_fill[b] = 0  # the next rebuild hands out the episode's sorted indices from its start again
    count = wp.min(candidate_count[p], max_candidates)
    candidate_count[p] = count
    sort_list(p, count, max_candidates, candidates)
    cell_count[particle_slot[p]] = 0  # every slot empty again (several particles may clear one: same value)
