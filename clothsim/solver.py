"""Batched XPBD cloth solver on Warp: B cloths of one template advanced together, one control step at a time.

The model: XPBD distance constraints (Macklin et al. 2016) for stretch, shear and bend, derived from the triangle
topology so any template works, solved with many substeps of one Gauss-Seidel sweep each ("small steps", Macklin et
al. 2019) over a greedy colouring (no two constraints of a colour share a vertex: no atomics, deterministic). XPBD
rather than explicit springs: cloth is nearly inextensible, and the compliance is a stiffness independent of the
step. Because a sweep carries a pull only a few edges, long-range limits keep the cloth from over-stretching:
max-distance limits 2, 4 and 8 edges apart (hierarchical PBD, Mueller 2008) and tethers to every grasped vertex
(long-range attachments, Kim et al. 2012); a strain band (Provot 1995) projects edges outside +-10 % back, before
and after the contacts. Contacts are position based: Coulomb friction against the ground y = 0, and self-collision
between particles of one episode at least `rest_skip_factor` collision distances apart in material, found in
Verlet lists rebuilt only once an episode's displacements span the skin (so no contact is missed and trajectories
equal lists rebuilt every pass). Each control step ends with position-only settle iterations (contacts, the
over-relaxed band, the ground) until nothing moves.

Grasped vertices have inverse mass 0 and sit on the commanded path: at substep k of n at anchor + action * (k / n),
so a control step ends exactly at anchor + action in float32. On CUDA the whole control step is captured once as a
CUDA graph (`kernels/parallel.py`; candidates on a counting-sorted cell table, `kernels/counting_grid.py`, or one
`wp.HashGrid` with `batch_grid="hash"`); on the CPU it is one launch, one thread per episode, visiting the same
order (`kernels/serial.py`), bit-identical alone or in any batch.

Limitations: edges within 1-3 of a rigid pinch jam at the band's edge (the settle iterations resolve them; an
episode that still breaks the validity checks is rejected, not written); the ground is a clamp, not a contact
model; friction between layers is one coefficient; a cloth's candidate lists are bounded
(`max_contact_candidates`, overflow rejects the episode).

Quality is measured in results/sim-quality.md and results/sim-quality-heldout.md (`bench/quality/sim.py`), speed in
results/bench-sim.md; docs/simulator.md describes the model stage by stage and the designs tried and not kept.
"""

from __future__ import annotations

import warnings

import numpy as np
import warp as wp

from clothsim.config import SimConfig
from clothsim.kernels import candidates, counting_grid, parallel, serial, tethers
from clothsim.template import Template

# Most cells per axis of a per-episode grid: per axis, cell = max(query radius, bounding-box extent / 32), so a
# 12 mm query keeps 12 mm cells while the cloth spans less than 0.38 m that way, and coarser ones only beyond.
EPISODE_GRID_DIM = 32
# Metres taken off each particle's tether reach (tethers.tether_bounds) for float32 rounding of the positions and of
# the pinch's per-vertex sums of actions (~1e-7 m over an episode).
TETHER_REACH_MARGIN = 1e-5
# Threads per episode bounding the displacements since the last rebuild in the parallel schedule.
DISPLACEMENT_LANES = 32
# The parallel schedule's candidate grids (ClothSolver batch_grid): one wp.HashGrid over the batch, or the
# counting-sorted cell table of the due episodes (kernels.counting_grid), the default: it sorts only the particles
# due (~1 episode in 8 per contact pass) and tests each pair once; bench/profile/query.py times both.
BATCH_GRIDS = ("hash", "counting")
DEFAULT_BATCH_GRID = "counting"
# The kernel modules a parallel control step launches from (what a CUDA graph capture must find loaded).
CAPTURED_MODULES = (parallel, candidates, counting_grid)
# The settle iterations' strain band, as a fraction of SimConfig.strain_limit: 1 % inside it, so that a step that
# reaches the iteration cap with a jam not quite open still reads under the limit (at 0.999 x, a held-out CUDA lift
# ended at 0.1003), and float rounding of a length on the band's edge never does.
SETTLE_BAND = 0.99
# The settle iterations leave alone what is this close to done, so that they stop (instead of trading ever smaller
# moves between the contacts and the band until the cap): edges within SETTLE_STRAIN_TOLERANCE of strain beyond the
# band, pairs within this fraction of the collision distance short of it.
SETTLE_STRAIN_TOLERANCE = 0.0005
SETTLE_CONTACT_TOLERANCE = 0.01

# ------------------------------------------------------------------------------------------------
#                                      Device
# ------------------------------------------------------------------------------------------------

def resolve_device(device: str) -> str:
    """Validate 'cpu' / 'cuda' / 'cuda:N'; ValueError if that device does not exist here."""
    wp.init()
    name = str(device).strip().lower()
    if name == "cpu":
        return "cpu"
    if name == "cuda" or (name.startswith("cuda:") and name[5:].isdigit()):
        count = wp.get_cuda_device_count()
        index = 0 if name == "cuda" else int(name[5:])
        if index >= count:
            raise ValueError(f"device '{device}' does not exist: {count} CUDA device(s) visible")
        return f"cuda:{index}"
    raise ValueError(f"unknown device '{device}'; use cpu, cuda or cuda:N")


def check_cpu_threads(threads: int, device: str) -> int:
    """`threads` for splitting a batch over CPU cores: a positive integer, and 1 off the CPU; ValueError otherwise."""
    if not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be a positive integer, got {threads!r}")
    if threads > 1 and str(device).strip().lower() != "cpu":
        raise ValueError(f"threads > 1 splits the batch over CPU cores; on {device} raise the batch instead")
    return threads


# ------------------------------------------------------------------------------------------------
#                                      Template-derived constants
# ------------------------------------------------------------------------------------------------

def constraint_pairs(template: Template) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected constraint pairs (C, 2) and their kind (C,) 0 stretch, 1 shear, 2 bend."""
    faces = template.faces.astype(np.int64)
    rest = template.rest_positions.astype(np.float64)
    # Each face's three edges with the opposite vertex; interior edges appear twice.
    tri_edges = np.concatenate([faces[:, [0, 1, 2]], faces[:, [1, 2, 0]], faces[:, [2, 0, 1]]])  # (3F, 3) a b opp
    a, b = np.minimum(tri_edges[:, 0], tri_edges[:, 1]), np.maximum(tri_edges[:, 0], tri_edges[:, 1])
    opp = tri_edges[:, 2]
    face_of = np.tile(np.arange(len(faces)), 3)
    edge_len = np.linalg.norm(rest[a] - rest[b], axis=1)
    face_edge_len = np.linalg.norm(rest[faces[:, [1, 2, 0]]] - rest[faces], axis=2)  # (F, 3)
    longest = edge_len >= face_edge_len.max(1)[face_of] * (1 - 1e-6)
    order = np.lexsort((opp, b, a))
    a, b, opp, longest = a[order], b[order], opp[order], longest[order]
    same = (a[1:] == a[:-1]) & (b[1:] == b[:-1])  # consecutive rows sharing an edge: an interior edge
    o1, o2 = opp[:-1][same], opp[1:][same]
    cross_kind = np.where(longest[:-1][same] & longest[1:][same], 1, 2)
    stretch = template.edges.astype(np.int64)
    cross = np.stack([np.minimum(o1, o2), np.maximum(o1, o2)], 1)
    pairs = np.concatenate([stretch, cross])
    kinds = np.concatenate([np.zeros(len(stretch), np.int64), cross_kind])
    _, first = np.unique(pairs, axis=0, return_index=True)  # a cross pair that is also an edge stays a stretch
    first = np.sort(first)
    return pairs[first], kinds[first]


def pair_distances(points: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """(M,) distance between the two points of each pair: points (N, D) (rest positions or material coordinates,
    float64), pairs (M, 2) vertex indices."""
    return np.linalg.norm(points[pairs[:, 1]] - points[pairs[:, 0]], axis=1)


def colour_constraints(pairs: np.ndarray, num_vertices: int) -> np.ndarray:
    """Greedy colouring: (C, 2) pairs -> (C,) colour such that no two constraints of one colour share a vertex."""
    used = [set() for _ in range(num_vertices)]
    colour = np.empty(len(pairs), np.int64)
    for c, (i, j) in enumerate(pairs.tolist()):
        taken = used[i] | used[j]
        k = 0
        while k in taken:
            k += 1
        colour[c] = k
        used[i].add(k)
        used[j].add(k)
    return colour


def colour_order(pairs: np.ndarray, num_vertices: int) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Constraints regrouped colour by colour: the permutation (stable inside a colour) and (first, count) of each
    colour in the permuted order, one launch range per colour."""
    colour = colour_constraints(pairs, num_vertices)
    order = np.argsort(colour, kind="stable")
    counts = np.bincount(colour)
    return order, [(int(a), int(c)) for a, c in zip(np.cumsum(counts) - counts, counts, strict=True)]


def long_range_pairs(template: Template, hops: tuple[int, ...]) -> np.ndarray:
    """(L, 2) vertex pairs about h edges apart (h in hops) along 4 material directions, for unilateral max-distance
    limits (hierarchical position-based dynamics). For a grid these are the straight 2-, 4-, 8-apart neighbours; for
    any mesh the vertex nearest each target point in material space, kept when within half an edge of it."""
    uv = template.uv.astype(np.float64)
    edge = float(np.median(template.rest_lengths))
    directions = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [1.0, -1.0]])
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    # Bucket vertices on a uv grid of cell = one edge for nearest-target lookups.
    cell = np.floor((uv - uv.min(0)) / edge).astype(np.int64)
    buckets: dict[tuple[int, int], list[int]] = {}
    for v, (cx, cy) in enumerate(cell.tolist()):
        buckets.setdefault((cx, cy), []).append(v)
    pairs = set()
    for h in hops:
        for d in directions:
            targets = uv + d * (h * edge)
            tc = np.floor((targets - uv.min(0)) / edge).astype(np.int64)
            for i in range(len(uv)):
                best, best_d = -1, 0.5 * edge
                for dx in (-1, 0, 1):
                    for dy in (-1, 0, 1):
                        for j in buckets.get((int(tc[i, 0]) + dx, int(tc[i, 1]) + dy), ()):
                            dist = float(np.linalg.norm(uv[j] - targets[i]))
                            if dist < best_d:
                                best, best_d = j, dist
                if best >= 0 and best != i:
                    pairs.add((min(i, best), max(i, best)))
    return np.array(sorted(pairs), np.int64).reshape(-1, 2)


_LONG_RANGE_PAIRS: dict[tuple[str, tuple[int, ...]], np.ndarray] = {}


def template_long_range_pairs(template: Template, hops: tuple[int, ...]) -> np.ndarray:
    """`long_range_pairs`, computed once per template and hops in a process (~1.5 s of Python loops for the 40 x 40
    cloth: a generation run builds a solver for every batch size it meets)."""
    key = (template.template_hash(), hops)
    if key not in _LONG_RANGE_PAIRS:
        _LONG_RANGE_PAIRS[key] = long_range_pairs(template, hops)
    return _LONG_RANGE_PAIRS[key].copy()


def lumped_masses(template: Template, areal_density: float) -> np.ndarray:
    """(N,) vertex masses: a third of each adjacent triangle's area times the areal density."""
    p = template.rest_positions.astype(np.float64)
    f = template.faces
    area = 0.5 * np.linalg.norm(np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]]), axis=1)
    mass = np.zeros(template.num_vertices)
    np.add.at(mass, f.ravel(), np.repeat(area / 3.0, 3))
    return mass * areal_density


def hash_grid_dims(batch: int, cuda: bool) -> int:
    """Cells per axis of the batch's periodic hash grid (`wp.HashGrid`, cubic): at least 4096 cells per cloth on
    CUDA (64^3 up to batch 64, 128^3 up to 512, 256^3 beyond), 64^3 on the CPU.

    With the cloths spread over it (`grid_cloth_offsets`), a query meets other cloths' points in its 27 cells about
    in proportion to batch / cells, and the ungrouped query (`candidates.collect_candidates`) walks past each of them
    (one index read). bench/profile/sim.py --query-work, the scripted episodes of the 40 x 40 cloth (64 of them tiled
    to the batch), per query against 51 own points: 18.5 other points at batch 1024 in 128^3 cells, 1.3 in 256^3;
    77 and 8.5 at batch 4096. Clearing the two cell tables moves 8 bytes per cell per build (134 MB at 256^3, ~5.5 GB
    per control step: an estimated ~2 ms on an H100, ~3 % of a step at batch 1024), less than those other points
    cost at 128^3. The CPU, whose default schedule uses no hash grid, keeps the 2 MB table."""
    if not cuda or batch <= 64:
        return 64
    return 128 if batch <= 512 else 256


def grid_cloth_offsets(batch: int, cell: float, dims: tuple[int, int, int]) -> np.ndarray:
    """(B, 3) float32 shifts of each cloth inside the periodic hash grid, whole cells, spread evenly over its period.

    Without them all B cloths occupy the same cells (they start from the same rest shape), so each visited cell holds
    ~B x its own points, all of which the query (ungrouped, `candidates.collect_candidates`) walks past in every one
    of its 27 cells. Shifted by a 3-D low-discrepancy sequence (the R3
    sequence, Roberts 2018), cloths land in different buckets and a cell holds ~B x (cells per cloth) / (grid cells)
    cloths. Whole-cell shifts keep every cloth's own cell layout, and the contact test uses true positions, so the
    contacts found are the same (and, the candidate lists being sorted, summed in the same order).
    """
    g = 1.2207440846057596  # the plastic number: R3 uses 1/g, 1/g^2, 1/g^3
    alpha = np.array([1 / g, 1 / g**2, 1 / g**3])
    frac = np.mod(0.5 + np.arange(batch)[:, None] * alpha[None, :], 1.0)  # (B, 3) in [0, 1)
    cells = np.floor(frac * np.asarray(dims)[None, :])
    cells[0] = 0  # cloth 0 stays in place: a batch of one is the unshifted grid
    return (cells * cell).astype(np.float32)


def grasp_table(grasp_mask: np.ndarray) -> np.ndarray:
    """(B, N) bool -> (B, G) int32 flat particle indices of each episode's grasped vertices in vertex order, padded
    with -1 (G = the largest pinch in the batch; kernels stop at the first -1, so padding never changes a result)."""
    b, n = grasp_mask.shape
    width = max(1, int(grasp_mask.sum(1).max()))
    table = np.full((b, width), -1, np.int32)
    for k in range(b):
        held = np.flatnonzero(grasp_mask[k])
        table[k, : held.size] = held + k * n
    return table


# ------------------------------------------------------------------------------------------------
#                                      Solver
# ------------------------------------------------------------------------------------------------

class ClothSolver:
    """State and launches for B episodes of one template. Allocates once; `step` allocates nothing."""

    def __init__(self, template: Template, config: SimConfig, batch: int, device: str = "cpu",
                 spread_grid: bool | None = None, episode_grids: bool | None = None,
                 batch_grid: str | None = None):
        """episode_grids: each episode sorts its own particles into a dense grid, one thread per episode
        (`candidates.collect_candidates_serial`), instead of one `wp.HashGrid` for the batch; default on the
        CPU (~30 % cheaper than the hash grid there, and an episode is bit-identical whichever batch slot it runs in),
        off on CUDA (where one thread per episode would leave the GPU idle).
        spread_grid (one hash grid only): shift each cloth to its own region of the grid (`grid_cloth_offsets`);
        default on CUDA. Without it every cloth sits in the same cells and each query walks the whole batch's points
        there (correct, as the query skips other episodes' points, but only fit for a small batch).
        batch_grid (without episode grids; default "counting"): "counting", a counting-sorted cell table of the due
        episodes' particles only, each pair tested once (`counting_grid`); or "hash", one `wp.HashGrid` over the
        batch, built before every contact pass, each particle querying its 3 x 3 x 3 block
        (`candidates.collect_candidates`). Both find the same lists (sorted: bit-identical trajectories)."""
        config.validate()
        if batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")
        self.template, self.config, self.batch = template, config, int(batch)
        self.device = resolve_device(device)
        self.num_vertices = template.num_vertices
        self.num_particles = self.num_vertices * self.batch
        rest = template.rest_positions.astype(np.float64)
        rest_len, kinds = self._init_constraints(rest)
        self._init_damping(rest_len, kinds)
        self._init_long_range_limits()
        self._init_strain_band(rest)
        self._init_state()
        cuda = wp.get_device(self.device).is_cuda
        self._choose_grid(cuda, spread_grid, episode_grids, batch_grid)
        if self.episode_grids:
            self._init_episode_grids()
        elif self.batch_grid == "counting":
            self._init_counting_grid()
        else:
            self._init_hash_grid(cuda)
        self._init_candidate_lists()
        self._graph = None
        self._launches: dict = {}
        # CPU: one launch per control step (serial.control_step_serial, dense per-episode grids); CUDA (or one
        # grouped hash grid): parallel launches per stage and colour.
        self.serial = not cuda and self.episode_grids

    def _array(self, values: np.ndarray, dtype) -> wp.array:
        return wp.array(values, dtype=dtype, device=self.device)

    def _init_constraints(self, rest: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The XPBD distance constraints in colour order; returns their rest lengths and kinds."""
        config = self.config
        pairs, kinds = constraint_pairs(self.template)
        order, self.colour_ranges = colour_order(pairs, self.num_vertices)
        pairs, kinds = pairs[order], kinds[order]
        rest_len = pair_distances(rest, pairs)
        compliance = np.array([config.stretch_compliance, config.shear_compliance, config.bend_compliance])[kinds]
        self.constraint_kinds = kinds
        self.constraint_pairs = pairs
        self.pair_i = self._array(pairs[:, 0].astype(np.int32), wp.int32)
        self.pair_j = self._array(pairs[:, 1].astype(np.int32), wp.int32)
        self.pair_rest = self._array(rest_len.astype(np.float32), wp.float32)
        self.pair_alpha = self._array((compliance / config.substep_dt**2).astype(np.float32), wp.float32)
        return rest_len, kinds

    def _init_damping(self, rest_len: np.ndarray, kinds: np.ndarray) -> None:
        """Mesh-edge adjacency (CSR over template vertices, both directions) for the internal damping: the stretch
        edges span every in-plane direction; adding the shear and bend pairs doubled the cost for the same strain.
        Per entry 1 / rest length^2, per vertex the damping over its edge count (integrate.predict_particle)."""
        edge_pairs = self.constraint_pairs[kinds == 0]
        src = np.concatenate([edge_pairs[:, 0], edge_pairs[:, 1]])
        dst = np.concatenate([edge_pairs[:, 1], edge_pairs[:, 0]])
        csr = np.lexsort((dst, src))
        offsets = np.zeros(self.num_vertices + 1, np.int64)
        np.add.at(offsets, src + 1, 1)
        self.nbr_offsets = self._array(np.cumsum(offsets).astype(np.int32), wp.int32)
        self.nbr_index = self._array(dst[csr].astype(np.int32), wp.int32)
        edge_rest = rest_len[kinds == 0]
        self.nbr_inv_rest_sq = self._array((1.0 / np.concatenate([edge_rest, edge_rest])[csr] ** 2).astype(np.float32),
                                           wp.float32)
        degree = offsets[1:]  # edges per vertex
        share = np.where(degree > 0, self.config.internal_damping / np.maximum(degree, 1), 0.0)
        self.damping_share = self._array(share.astype(np.float32), wp.float32)

    def _init_long_range_limits(self) -> None:
        """Max-distance limits between vertices `long_range_hops` edges apart, at most their material distance."""
        template = self.template
        self.uv = self._array(template.uv, wp.vec2)
        long_pairs = template_long_range_pairs(template, tuple(self.config.long_range_hops))
        long_order, self.long_ranges = colour_order(long_pairs, self.num_vertices)
        long_pairs = long_pairs[long_order]
        self.long_i = self._array(long_pairs[:, 0].astype(np.int32), wp.int32)
        self.long_j = self._array(long_pairs[:, 1].astype(np.int32), wp.int32)
        self.long_max = self._array(pair_distances(template.uv.astype(np.float64), long_pairs).astype(np.float32),
                                    wp.float32)

    def _init_strain_band(self, rest: np.ndarray) -> None:
        """Strain limiting (Provot 1995): the mesh edges again, coloured on their own, projected back to the band."""
        edges = self.template.edges.astype(np.int64)
        edge_order, self.edge_ranges = colour_order(edges, self.num_vertices)
        edges = edges[edge_order]
        self.edge_i = self._array(edges[:, 0].astype(np.int32), wp.int32)
        self.edge_j = self._array(edges[:, 1].astype(np.int32), wp.int32)
        self.edge_rest = self._array(pair_distances(rest, edges).astype(np.float32), wp.float32)
        self.vertex_inv_mass = (1.0 / lumped_masses(self.template, self.config.areal_density)).astype(np.float32)

    def _init_state(self) -> None:
        """Per-particle and per-episode state: positions, velocities, the pinch, the action."""
        p, b, dev = self.num_particles, self.batch, self.device
        self.x = self._array(np.zeros((p, 3), np.float32), wp.vec3)
        self.x_tmp = wp.zeros_like(self.x)
        self.x_pred = wp.zeros_like(self.x)
        self.v = wp.zeros_like(self.x)
        self.anchor = wp.zeros_like(self.x)
        self.inv_mass = wp.zeros(p, dtype=wp.float32, device=dev)
        self.grasp_index = wp.full(b, -1, dtype=wp.int32, device=dev)
        self.max_grasped = 1
        self.pinch_offset = wp.zeros(b, dtype=wp.vec3, device=dev)  # tethers.tether_bounds, at reset
        self.tether_reach = wp.zeros(p, dtype=wp.float32, device=dev)
        self.action = wp.zeros(b, dtype=wp.vec3, device=dev)

    def _choose_grid(self, cuda: bool, spread_grid: bool | None, episode_grids: bool | None,
                     batch_grid: str | None) -> None:
        """Where a rebuild finds the candidates (see __init__'s options and their defaults)."""
        self.cell_size = self.config.collision_distance + self.config.collision_skin
        self.grid = None
        self.episode_grids = (not cuda) if episode_grids is None else bool(episode_grids)
        self.batch_grid = DEFAULT_BATCH_GRID if batch_grid is None else batch_grid
        if self.batch_grid not in BATCH_GRIDS:
            raise ValueError(f"batch_grid must be one of {', '.join(BATCH_GRIDS)}, got {self.batch_grid!r}")
        if self.episode_grids:
            self.batch_grid = "none"
        self.spread_grid = (cuda if spread_grid is None else bool(spread_grid)) and not self.episode_grids

    def _init_episode_grids(self) -> None:
        """Dense per-episode grids sorted by one thread per episode (candidates.collect_candidates_serial); each
        rebuild clears only the cells its bounding box needs, at most D^3 per episode."""
        p, dev = self.num_particles, self.device
        cells = EPISODE_GRID_DIM**3
        self.cell_start = wp.zeros(self.batch * (cells + 1), dtype=wp.int32, device=dev)
        self.cell_fill = wp.zeros(self.batch * cells, dtype=wp.int32, device=dev)
        self.sorted_particle = wp.zeros(p, dtype=wp.int32, device=dev)
        self.particle_cell = wp.zeros(p, dtype=wp.int32, device=dev)
        self.grid_cells = cells * self.batch  # an upper bound for the traffic model

    def _init_counting_grid(self) -> None:
        """Per episode a power of two >= its particles of slots (>= ~3 per occupied cell: few cells share one)."""
        p, dev = self.num_particles, self.device
        self.episode_slots = 1 << max(4, (self.num_vertices - 1).bit_length())
        self.slot_mask = self.episode_slots - 1
        slots = self.episode_slots * self.batch
        self.grid_cells = slots
        self.cell_count = wp.zeros(slots, dtype=wp.int32, device=dev)  # zero between rebuilds
        self.cell_start = wp.zeros(slots, dtype=wp.int32, device=dev)
        self.particle_slot = wp.zeros(p, dtype=wp.int32, device=dev)
        self.particle_rank = wp.zeros(p, dtype=wp.int32, device=dev)
        self.sorted_particle = wp.zeros(p, dtype=wp.int32, device=dev)
        self.sorted_x = wp.zeros(p, dtype=wp.vec3, device=dev)
        self.sorted_uv = wp.zeros(p, dtype=wp.vec2, device=dev)
        self.episode_fill = wp.zeros(self.batch, dtype=wp.int32, device=dev)  # zero between rebuilds
        # serial.control_step_serial's dense-grid scratch, unused here
        self.cell_fill = self.particle_cell = wp.zeros(1, dtype=wp.int32, device=dev)

    def _init_hash_grid(self, cuda: bool) -> None:
        """One `wp.HashGrid` over the batch, each cloth shifted to its own cells where `spread_grid`."""
        dev = self.device
        dim = hash_grid_dims(self.batch, cuda)
        self.grid = wp.HashGrid(dim, dim, dim, device=dev)
        self.grid.reserve(self.num_particles)
        self.grid_cells = dim**3
        self.grid_points = wp.zeros_like(self.x)  # x + cloth_offset, what the grid is built from
        # serial.control_step_serial's dense-grid scratch, unused here (the hash grid rebuilds on the host)
        self.cell_start = self.cell_fill = self.sorted_particle = self.particle_cell = wp.zeros(
            1, dtype=wp.int32, device=dev)
        offsets = (grid_cloth_offsets(self.batch, self.cell_size, (dim, dim, dim)) if self.spread_grid
                   else np.zeros((self.batch, 3), np.float32))
        self.cloth_offset = self._array(offsets, wp.vec3)

    def _init_candidate_lists(self) -> None:
        """The Verlet lists, their rebuild bookkeeping and the settle iterations' state."""
        config, p, b, dev = self.config, self.num_particles, self.batch, self.device
        k = config.max_contact_candidates
        self.candidates = wp.zeros(p * k, dtype=wp.int32, device=dev)  # (P, K) flat
        self.candidate_count = wp.zeros(p, dtype=wp.int32, device=dev)
        self.candidate_overflow = wp.zeros(p, dtype=wp.int32, device=dev)  # sticky until reset
        # The settle iterations' band and contact activation (SETTLE_*), derived once for both schedules.
        self.settle_strain_limit = config.strain_limit * SETTLE_BAND
        self.settle_contact_activation = config.collision_distance * (1.0 - SETTLE_CONTACT_TOLERANCE)
        self.x_ref = wp.zeros_like(self.x)  # the positions each episode's lists were built from
        self.stale = wp.ones(b, dtype=wp.int32, device=dev)  # lists predating the episode: rebuild first
        self.rebuild_count = wp.zeros(b, dtype=wp.int32, device=dev)
        self.rebuild_flag = wp.zeros(b, dtype=wp.int32, device=dev)  # parallel schedule: rebuild now
        self.settling = wp.ones(b, dtype=wp.int32, device=dev)  # parallel settle: not yet at rest
        self.settle_moved = wp.zeros(b, dtype=wp.int32, device=dev)  # ... moved in this iteration
        self.bound_lo = wp.zeros(b * DISPLACEMENT_LANES, dtype=wp.vec3, device=dev)
        self.bound_hi = wp.zeros_like(self.bound_lo)

    # --------------------------------------------------------------------------------------------

    def reset(self, positions: np.ndarray, grasp_mask: np.ndarray, velocities: np.ndarray | None = None) -> None:
        """positions (B, N, 3) float32 m; grasp_mask (B, N) bool; velocities (B, N, 3) m/s, None: at rest.

        With the positions and `velocities()` of a running solver this starts a batch from that mid-episode state
        (what a planner's candidates branch from): the rest of the solver's state is derived from those two, the
        contact lists rebuilt before the first step, and the pinch's tether bounds recomputed (it only translates
        after the grasp, so they are the episode start's within float rounding, which their margin covers)."""
        b, n = self.batch, self.num_vertices
        positions = np.asarray(positions, np.float32).reshape(b * n, 3)
        mask = np.asarray(grasp_mask, bool).reshape(b, n)
        inv_mass = np.where(mask, 0.0, self.vertex_inv_mass[None, :]).astype(np.float32).ravel()
        self.x.assign(positions)
        if velocities is None:
            self.v.zero_()
        else:
            self.v.assign(np.asarray(velocities, np.float32).reshape(b * n, 3))
        self.inv_mass.assign(inv_mass)
        self.candidate_overflow.zero_()
        self.stale.fill_(1)
        self.rebuild_count.zero_()
        table = grasp_table(mask) if self.config.tethers else np.full((mask.shape[0], 1), -1, np.int32)
        if table.shape[1] == self.max_grasped and self.grasp_index.shape[0] == table.size:
            self.grasp_index.assign(table.ravel())  # in place: the captured graph and recorded launches stay valid
        else:
            self.grasp_index = wp.array(table.ravel(), dtype=wp.int32, device=self.device)
            self.max_grasped = table.shape[1]
            self._graph = None  # the captured graph holds the old grasp table
            self._launches = {}  # so do the recorded launches
        wp.launch(tethers.tether_bounds, dim=self.num_particles, device=self.device,
                  inputs=[self.x, self.uv, self.grasp_index, self.max_grasped, n, TETHER_REACH_MARGIN],
                  outputs=[self.pinch_offset, self.tether_reach])

    def contact_overflow(self) -> np.ndarray:
        """(B,) bool: an episode had a particle with more than `max_contact_candidates` candidates at some rebuild
        since `reset` (its extra contacts were not resolved)."""
        return self.candidate_overflow.numpy().reshape(self.batch, self.num_vertices).any(axis=1)

    def rebuild_counts(self) -> np.ndarray:
        """(B,) candidate-list rebuilds of each episode since `reset`."""
        return self.rebuild_count.numpy().copy()

    def set_action(self, action: wp.array, offset: int = 0) -> None:
        """Copy this control step's (B,) vec3 gripper displacement from `action[offset : offset + B]`."""
        wp.copy(self.action, action, dest_offset=0, src_offset=offset, count=self.batch)

    def step(self) -> None:
        """Advance one control step (config.frame_dt) with the action set by `set_action`."""
        if wp.get_device(self.device).is_cuda:
            if self._graph is None:
                try:
                    # Load exactly the modules the step launches: force_module_load would load every Warp module
                    # the process has imported, e.g. all of Newton's beside bench/peers/ (minutes of compiling).
                    for module in CAPTURED_MODULES:
                        wp.load_module(module, device=self.device)
                    with wp.ScopedCapture(device=self.device, force_module_load=False) as capture:
                        self._control_step()
                    self._graph = capture.graph
                except Exception as exc:  # a driver/toolkit without graph support: same launches, uncaptured
                    warnings.warn(f"CUDA graph capture failed ({exc}); launching the substeps eagerly", stacklevel=2)
                    self._graph = False
            if self._graph is False:
                self._control_step()
                return
            wp.capture_launch(self._graph)
        else:
            self._control_step()

    def _record(self, key, kernel, dim, inputs, outputs=()) -> wp.Launch:
        """A launch recorded once and replayed (CPU): packing ~40 arguments anew every substep cost as much as the
        whole substep of a small cloth. Dropped by `reset`, which replaces the grasp table."""
        launch = self._launches.get(key)
        if launch is None:
            launch = wp.launch(kernel, dim=dim, device=self.device, inputs=list(inputs), outputs=list(outputs),
                               record_cmd=True)
            self._launches[key] = launch
        return launch

    def _rebuild_candidates(self, positions: wp.array, scheduled: int, skip: float) -> None:
        """Parallel schedule, before a contact pass on `positions`: flag the episodes whose lists are due
        (`candidates.rebuild_due`; `scheduled`: on the fixed cadence) and rebuild theirs from `positions`."""
        cfg, dev, p = self.config, self.device, self.num_particles
        moved = int(cfg.rebuild_when_moved)
        if moved:
            wp.launch(candidates.displacement_partials, dim=(self.batch, DISPLACEMENT_LANES), device=dev,
                      inputs=[positions, self.x_ref, self.num_vertices, DISPLACEMENT_LANES],
                      outputs=[self.bound_lo, self.bound_hi])
        elif not scheduled:
            return
        wp.launch(candidates.flag_rebuilds, dim=self.batch, device=dev,
                  inputs=[self.bound_lo, self.bound_hi, DISPLACEMENT_LANES, moved, scheduled, cfg.collision_skin,
                          self.stale], outputs=[self.rebuild_flag, self.rebuild_count])
        outputs = [self.x_ref, self.candidates, self.candidate_count, self.candidate_overflow]
        if self.episode_grids:
            wp.launch(candidates.collect_candidates_serial, dim=self.batch, device=dev,
                      inputs=[positions, self.inv_mass, self.uv, self.num_vertices, self.cell_size, skip,
                              cfg.max_contact_candidates, EPISODE_GRID_DIM, self.cell_start, self.cell_fill,
                              self.sorted_particle, self.particle_cell, self.rebuild_flag], outputs=outputs)
            return
        if self.batch_grid == "counting":
            self.rebuild_counting_grid(positions, skip)
            return
        # One grid for the batch, built whenever any episode may need it (on a GPU a fraction of a rebuild's query).
        self.build_batch_grid(positions)
        wp.launch(candidates.collect_candidates, dim=p, device=dev,
                  inputs=[positions, self.inv_mass, self.uv, self.grid.id, self.cloth_offset, self.num_vertices,
                          self.cell_size, skip, cfg.max_contact_candidates, self.rebuild_flag], outputs=outputs)

    def build_batch_grid(self, positions: wp.array) -> None:
        """Build the batch's hash grid (one-grid schedule) from `positions`, each cloth shifted by its
        cloth_offset; ungrouped: collect_candidates skips other episodes' points."""
        wp.launch(parallel.offset_grid_points, dim=self.num_particles, device=self.device,
                  inputs=[positions, self.cloth_offset, self.num_vertices], outputs=[self.grid_points])
        self.grid.build(self.grid_points, self.cell_size)

    def rebuild_counting_grid(self, positions: wp.array, skip: float) -> None:
        """Rebuild the flagged episodes' lists from `positions` through the counting-sorted cell table
        (`counting_grid`, batch_grid="counting"): five launches over the particles, the unflagged returning at once."""
        cfg, dev, p, n = self.config, self.device, self.num_particles, self.num_vertices
        inv_cell = 1.0 / self.cell_size
        slots = (self.episode_slots, self.slot_mask)
        wp.launch(counting_grid.count_cells, dim=p, device=dev,
                  inputs=[positions, n, inv_cell, *slots, self.rebuild_flag],
                  outputs=[self.x_ref, self.candidate_count, self.particle_slot, self.particle_rank, self.cell_count])
        wp.launch(counting_grid.place_cells, dim=p, device=dev,
                  inputs=[n, self.rebuild_flag, self.particle_slot, self.particle_rank, self.cell_count],
                  outputs=[self.cell_start, self.episode_fill])
        wp.launch(counting_grid.scatter_cells, dim=p, device=dev,
                  inputs=[positions, self.uv, n, self.rebuild_flag, self.particle_slot, self.particle_rank,
                          self.cell_start], outputs=[self.sorted_particle, self.sorted_x, self.sorted_uv])
        wp.launch(counting_grid.query_cells, dim=p, device=dev,
                  inputs=[self.sorted_particle, self.sorted_x, self.sorted_uv, self.inv_mass, n, inv_cell, *slots,
                          self.cell_size, skip, cfg.max_contact_candidates, self.rebuild_flag, self.cell_count,
                          self.cell_start],
                  outputs=[self.candidates, self.candidate_count, self.candidate_overflow])
        wp.launch(counting_grid.finish_lists, dim=p, device=dev,
                  inputs=[n, cfg.max_contact_candidates, self.rebuild_flag, self.particle_slot, self.candidates,
                          self.candidate_count, self.cell_count, self.episode_fill])

    def _serial_step(self, skip: float) -> None:
        """The control step through serial.control_step_serial: one launch, candidate rebuilds inside it."""
        cfg, dt = self.config, self.config.substep_dt
        self._record("control_step", serial.control_step_serial, self.batch, [
            self.x, self.v, self.inv_mass, self.anchor, self.action, self.nbr_offsets, self.nbr_index,
            self.nbr_inv_rest_sq, self.damping_share, self.num_vertices, cfg.substeps, dt, cfg.gravity,
            1.0 / (1.0 + cfg.air_drag * dt), cfg.ground_friction, self.x_pred, self.pair_i, self.pair_j,
            self.pair_rest, self.pair_alpha, self.pair_i.shape[0], self.long_i, self.long_j, self.long_max,
            self.long_i.shape[0], cfg.iterations, self.uv, self.candidates, self.candidate_count,
            cfg.max_contact_candidates, cfg.collision_distance, cfg.self_friction, self.grasp_index, self.max_grasped,
            self.pinch_offset, self.tether_reach, self.edge_i, self.edge_j, self.edge_rest, self.edge_i.shape[0], cfg.strain_limit, cfg.strain_limit_passes,
            cfg.strain_limit_post_passes, cfg.long_range_every, 1.0 / dt, self.x_tmp, int(cfg.rebuild_when_moved),
            cfg.grid_rebuild_every, cfg.collision_skin, self.cell_size, skip, EPISODE_GRID_DIM, self.cell_start,
            self.cell_fill, self.sorted_particle, self.particle_cell, self.x_ref, self.stale, self.rebuild_count,
            self.candidate_overflow, cfg.settle_iterations, cfg.settle_contact_iterations,
            self.settle_strain_limit, cfg.settle_omega, SETTLE_STRAIN_TOLERANCE,
            self.settle_contact_activation]).launch()

    def _control_step(self) -> None:
        cfg = self.config
        n_sub, dt = cfg.substeps, cfg.substep_dt
        dev, p = self.device, self.num_particles
        skip = cfg.rest_skip_factor * cfg.collision_distance
        if self.serial:
            if not self.episode_grids:
                raise ValueError("the serial CPU schedule rebuilds its candidate lists on per-episode grids: "
                                 "episode_grids=False needs the parallel schedule")
            self._serial_step(skip)
            return
        wp.copy(self.anchor, self.x)
        drag = 1.0 / (1.0 + cfg.air_drag * dt)
        x_a, x_b = self.x, self.x_tmp
        for k in range(n_sub):
            frac = float(k + 1) / float(n_sub)
            wp.launch(parallel.predict_positions, dim=p, device=dev,
                      inputs=[x_a, self.v, self.inv_mass, self.anchor, self.action, self.nbr_offsets,
                              self.nbr_index, self.nbr_inv_rest_sq, self.damping_share, self.num_vertices, frac, dt,
                              cfg.gravity, drag, cfg.ground_friction],
                      outputs=[self.x_pred])
            for _ in range(cfg.iterations):
                for first, count in self.colour_ranges:
                    wp.launch(parallel.solve_distance_color, dim=(self.batch, count), device=dev,
                              inputs=[self.x_pred, self.inv_mass, self.pair_i, self.pair_j, self.pair_rest,
                                      self.pair_alpha, first, self.num_vertices])
                long_ranges = self.long_ranges if k % cfg.long_range_every == 0 else ()
                for first, count in long_ranges:
                    wp.launch(parallel.solve_limit_color, dim=(self.batch, count), device=dev,
                              inputs=[self.x_pred, self.inv_mass, self.long_i, self.long_j, self.long_max, first,
                                      self.num_vertices])
            wp.launch(parallel.resolve_tethers, dim=p, device=dev,
                      inputs=[self.x_pred, self.inv_mass, self.uv, self.num_vertices, self.grasp_index,
                              self.max_grasped, self.pinch_offset, self.tether_reach])
            for _ in range(cfg.strain_limit_passes):
                for first, count in self.edge_ranges:
                    wp.launch(parallel.limit_strain_color, dim=(self.batch, count), device=dev,
                              inputs=[self.x_pred, self.inv_mass, self.edge_i, self.edge_j, self.edge_rest,
                                      cfg.strain_limit, 1.0, 0.0, first, self.num_vertices])
            self._rebuild_candidates(self.x_pred, int(k % cfg.grid_rebuild_every == 0), skip)
            wp.launch(parallel.resolve_contacts, dim=p, device=dev,
                      inputs=[x_a, self.x_pred, self.inv_mass, self.candidates, self.candidate_count,
                              cfg.max_contact_candidates, cfg.collision_distance, cfg.self_friction, 1.0 / dt],
                      outputs=[x_b, self.v])
            if cfg.strain_limit_post_passes > 0:
                for _ in range(cfg.strain_limit_post_passes):
                    for first, count in self.edge_ranges:
                        wp.launch(parallel.limit_strain_color, dim=(self.batch, count), device=dev,
                                  inputs=[x_b, self.inv_mass, self.edge_i, self.edge_j, self.edge_rest,
                                          cfg.strain_limit, 1.0, 0.0, first, self.num_vertices])
                wp.launch(parallel.finish_substep, dim=p, device=dev,
                          inputs=[x_a, x_b, self.inv_mass, 1.0 / dt], outputs=[self.v])
            x_a, x_b = x_b, x_a
        if x_a is not self.x:
            wp.copy(self.x, x_a)
        self._settle(skip)

    def _settle(self, skip: float) -> None:
        """Parallel schedule: the settle iterations on self.x, each episode's until one moves nothing (launched all
        40 times, an episode at rest returning at once: the serial schedule's early stop, bit for bit)."""
        cfg, dev, p = self.config, self.device, self.num_particles
        if cfg.settle_iterations == 0:
            return
        self._rebuild_candidates(self.x, 0, skip)
        n = self.num_vertices
        wp.launch(parallel.settle_begin, dim=self.batch, device=dev, inputs=[self.settling, self.settle_moved])
        for r in range(cfg.settle_iterations):
            if r < cfg.settle_contact_iterations:
                wp.launch(parallel.settle_separate, dim=p, device=dev,
                          inputs=[self.x, self.inv_mass, self.candidates, self.candidate_count,
                                  cfg.max_contact_candidates, cfg.collision_distance,
                                  self.settle_contact_activation, n, self.settling, self.settle_moved],
                          outputs=[self.x_tmp])
                wp.launch(parallel.settle_commit, dim=p, device=dev, inputs=[self.x_tmp, n, self.settling],
                          outputs=[self.x])
            for first, count in self.edge_ranges:
                wp.launch(parallel.settle_strain_color, dim=(self.batch, count), device=dev,
                          inputs=[self.x, self.inv_mass, self.edge_i, self.edge_j, self.edge_rest,
                                  self.settle_strain_limit, cfg.settle_omega, SETTLE_STRAIN_TOLERANCE, first, n,
                                  self.settling, self.settle_moved])
            wp.launch(parallel.settle_clamp, dim=p, device=dev, inputs=[self.x, self.inv_mass, n, self.settling])
            wp.launch(parallel.settle_progress, dim=self.batch, device=dev, inputs=[self.settling, self.settle_moved])

    def positions(self) -> np.ndarray:
        return self.x.numpy().reshape(self.batch, self.num_vertices, 3).copy()  # numpy() aliases CPU memory

    def velocities(self) -> np.ndarray:
        """(B, N, 3) m/s at the end of the last control step (the settle iterations move positions only)."""
        return self.v.numpy().reshape(self.batch, self.num_vertices, 3).copy()
