"""Batched XPBD cloth solver on Warp: B cloths of one template advanced together, one control step at a time.

Why XPBD distance constraints rather than explicit springs: cloth is nearly inextensible (SoftGym users complain
its cloth is too stretchy), and stiff explicit springs need a step far below the 0.08 s control step to stay
stable. XPBD (Macklin et al. 2016) is unconditionally stable, its compliance alpha = 1/k is a physical stiffness
independent of the step, and with many substeps of one iteration each ("small steps", Macklin et al. 2019) it
converges far better than many iterations of one large step. The constraint solve is Gauss-Seidel over a
greedy colouring of the constraints (no two constraints of a colour share a vertex; ~15 colours for the grid), so
each launch parallelises over B x (constraints of a colour) without atomics and is deterministic on CPU and CUDA.
(Averaged Jacobi, tried first, propagates a pull one vertex per iteration and left a lifted 40 x 40 cloth
stretched by > 30% even at 80 substeps.) Collisions, tethers and the ground are then one per-particle Jacobi pass.

Constraints, derived from the triangle topology so any template works:
- stretch: every mesh edge (for the grid: the 1-apart neighbours and one quad diagonal);
- shear: the opposite vertices of two triangles whose shared edge is the longest of both (the other quad diagonal);
- bend: the opposite vertices across every other interior edge (soft, so the cloth folds).
Contact: ground plane y = 0 with Coulomb friction (position based), and particle-particle self-collision through a
grouped `wp.HashGrid` (group = episode, so queries never leave their episode) skipping pairs whose material
distance is below `rest_skip_factor * collision_distance` (rest neighbours, which the constraints already space).
The grid is rebuilt every `grid_rebuild_every` substeps; the query radius carries a skin so a particle moving less
than `collision_skin` since the rebuild is still found (at the default 20 substeps and rebuild every 4, that is
~0.19 m/s of relative speed at the moment of contact; landing folds approach far slower than that).

Grasped vertices have inverse mass 0 and sit on the commanded path: at substep k of n they are at
anchor + action * (k / n), so at the end of the control step they are exactly anchor + action in float32.
On CUDA the whole control step (grid rebuilds included) is captured once in a CUDA graph and replayed.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from clothsim import kernels
from clothsim.config import SimConfig
from clothsim.template import Template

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


def lumped_masses(template: Template, areal_density: float) -> np.ndarray:
    """(N,) vertex masses: a third of each adjacent triangle's area times the areal density."""
    p = template.rest_positions.astype(np.float64)
    f = template.faces
    area = 0.5 * np.linalg.norm(np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]]), axis=1)
    mass = np.zeros(template.num_vertices)
    np.add.at(mass, f.ravel(), np.repeat(area / 3.0, 3))
    return mass * areal_density


def tethers(uv: np.ndarray, grasp_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Long-range attachments: for every particle of every episode the flat index of the grasped vertex nearest in
    material space and that distance; -1 / 0 where the episode grasps nothing. grasp_mask (B, N) -> (B*N,) x 2."""
    b, n = grasp_mask.shape
    anchor = np.full((b, n), -1, np.int32)
    length = np.zeros((b, n), np.float32)
    uv = uv.astype(np.float64)
    for k in range(b):
        held = np.flatnonzero(grasp_mask[k])
        if held.size == 0:
            continue
        dist = np.linalg.norm(uv[:, None, :] - uv[None, held, :], axis=-1)  # (N, G)
        nearest = dist.argmin(1)
        anchor[k] = held[nearest] + k * n
        length[k] = dist[np.arange(n), nearest]
    return anchor.ravel(), length.ravel()


# ------------------------------------------------------------------------------------------------
#                                      Solver
# ------------------------------------------------------------------------------------------------

class ClothSolver:
    """State and launches for B episodes of one template. Allocates once; `step` allocates nothing."""

    def __init__(self, template: Template, config: SimConfig, batch: int, device: str = "cpu"):
        config.validate()
        if batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")
        self.template, self.config, self.batch = template, config, int(batch)
        self.device = resolve_device(device)
        self.num_vertices = n = template.num_vertices
        self.num_particles = p = n * self.batch
        dt = config.substep_dt

        pairs, kinds = constraint_pairs(template)
        colour = colour_constraints(pairs, n)
        order = np.lexsort((np.arange(len(pairs)), colour))  # contiguous colour ranges, stable inside
        pairs, kinds, colour = pairs[order], kinds[order], colour[order]
        rest = template.rest_positions.astype(np.float64)
        rest_len = np.linalg.norm(rest[pairs[:, 1]] - rest[pairs[:, 0]], axis=1)
        compliance = np.array([config.stretch_compliance, config.shear_compliance, config.bend_compliance])[kinds]
        counts = np.bincount(colour)
        self.colour_ranges = [(int(a), int(c)) for a, c in zip(np.cumsum(counts) - counts, counts, strict=True)]
        self.constraint_kinds = kinds
        self.constraint_pairs = pairs

        dev = self.device
        self.pair_i = wp.array(pairs[:, 0].astype(np.int32), dtype=wp.int32, device=dev)
        self.pair_j = wp.array(pairs[:, 1].astype(np.int32), dtype=wp.int32, device=dev)
        self.pair_rest = wp.array(rest_len.astype(np.float32), dtype=wp.float32, device=dev)
        self.is_stretch = wp.array((kinds == 0).astype(np.int32), dtype=wp.int32, device=dev)
        self.pair_alpha = wp.array((compliance / dt**2).astype(np.float32), dtype=wp.float32, device=dev)
        # Constraint adjacency (CSR over template vertices, both directions) for the internal damping.
        src = np.concatenate([pairs[:, 0], pairs[:, 1]])
        dst = np.concatenate([pairs[:, 1], pairs[:, 0]])
        csr = np.lexsort((dst, src))
        offsets = np.zeros(n + 1, np.int64)
        np.add.at(offsets, src + 1, 1)
        self.nbr_offsets = wp.array(np.cumsum(offsets).astype(np.int32), dtype=wp.int32, device=dev)
        self.nbr_index = wp.array(dst[csr].astype(np.int32), dtype=wp.int32, device=dev)
        self.uv = wp.array(template.uv, dtype=wp.vec2, device=dev)
        self.vertex_inv_mass = (1.0 / lumped_masses(template, config.areal_density)).astype(np.float32)

        zeros = np.zeros((p, 3), np.float32)
        self.x = wp.array(zeros, dtype=wp.vec3, device=dev)
        self.x_tmp = wp.zeros_like(self.x)
        self.x_pred = wp.zeros_like(self.x)
        self.v = wp.zeros_like(self.x)
        self.anchor = wp.zeros_like(self.x)
        self.grid_points = wp.zeros_like(self.x)
        self.inv_mass = wp.zeros(p, dtype=wp.float32, device=dev)
        self.tether_anchor = wp.full(p, -1, dtype=wp.int32, device=dev)
        self.tether_length = wp.zeros(p, dtype=wp.float32, device=dev)
        self.sweep_order = wp.array(np.tile(np.arange(len(pairs), dtype=np.int32), self.batch), dtype=wp.int32,
                                    device=dev)
        self.action = wp.zeros(self.batch, dtype=wp.vec3, device=dev)
        self.groups = wp.array(np.repeat(np.arange(self.batch, dtype=np.int32), n), dtype=wp.int32, device=dev)
        self.grid = wp.HashGrid(128, 128, 128, device=dev)
        self.grid.reserve(p, with_groups=True)
        self.cell_size = config.collision_distance + config.collision_skin
        self._graph = None

    # --------------------------------------------------------------------------------------------

    def reset(self, positions: np.ndarray, grasp_mask: np.ndarray) -> None:
        """positions (B, N, 3) float32 at rest; grasp_mask (B, N) bool."""
        b, n = self.batch, self.num_vertices
        positions = np.asarray(positions, np.float32).reshape(b * n, 3)
        mask = np.asarray(grasp_mask, bool).reshape(b, n)
        inv_mass = np.where(mask, 0.0, self.vertex_inv_mass[None, :]).astype(np.float32).ravel()
        self.x.assign(positions)
        self.v.zero_()
        self.inv_mass.assign(inv_mass)
        anchor, length = tethers(self.template.uv, mask)
        dist = length.reshape(b, n)
        pi, pj = self.constraint_pairs[:, 0], self.constraint_pairs[:, 1]
        key = np.minimum(dist[:, pi], dist[:, pj])  # (B, C)
        order = np.argsort(key, axis=1, kind="stable").astype(np.int32)
        self.sweep_order.assign(order.ravel())
        self.tether_anchor.assign(anchor)
        self.tether_length.assign(length)

    def set_action(self, action: wp.array, offset: int = 0) -> None:
        """Copy this control step's (B,) vec3 gripper displacement from `action[offset : offset + B]`."""
        wp.copy(self.action, action, dest_offset=0, src_offset=offset, count=self.batch)

    def step(self) -> None:
        """Advance one control step (config.frame_dt) with the action set by `set_action`."""
        if wp.get_device(self.device).is_cuda:
            if self._graph is None:
                with wp.ScopedCapture(device=self.device, force_module_load=True) as capture:
                    self._control_step()
                self._graph = capture.graph
            wp.capture_launch(self._graph)
        else:
            self._control_step()

    def _control_step(self) -> None:
        cfg = self.config
        n_sub, dt = cfg.substeps, cfg.substep_dt
        dev, p = self.device, self.num_particles
        wp.copy(self.anchor, self.x)
        drag = 1.0 / (1.0 + cfg.air_drag * dt)
        skip = cfg.rest_skip_factor * cfg.collision_distance
        x_a, x_b = self.x, self.x_tmp
        for k in range(n_sub):
            if k % cfg.grid_rebuild_every == 0:
                wp.copy(self.grid_points, x_a)
                self.grid.build(self.grid_points, self.cell_size, groups=self.groups)
            frac = float(k + 1) / float(n_sub)
            wp.launch(kernels.predict_positions, dim=p, device=dev,
                      inputs=[x_a, self.v, self.inv_mass, self.anchor, self.action, self.nbr_offsets,
                              self.nbr_index, self.num_vertices, frac, dt, cfg.gravity, drag, cfg.internal_damping,
                              cfg.ground_friction],
                      outputs=[self.x_pred])
            if cfg.sweep == "ordered":
                wp.launch(kernels.solve_distance_ordered, dim=self.batch, device=dev,
                          inputs=[self.x_pred, self.inv_mass, self.pair_i, self.pair_j, self.pair_rest,
                                  self.pair_alpha, self.sweep_order, self.tether_length, self.is_stretch, cfg.strain_limit,
                                  len(self.constraint_pairs), self.num_vertices])
            else:
                for first, count in self.colour_ranges:
                    wp.launch(kernels.solve_distance_color, dim=(self.batch, count), device=dev,
                              inputs=[self.x_pred, self.inv_mass, self.pair_i, self.pair_j, self.pair_rest,
                                      self.pair_alpha, first, self.num_vertices])
            wp.launch(kernels.resolve_contacts, dim=p, device=dev,
                      inputs=[x_a, self.x_pred, self.inv_mass, self.uv, self.grid.id, self.num_vertices,
                              cfg.collision_distance, self.cell_size, skip, cfg.self_friction,
                              self.tether_anchor, self.tether_length, 1.0 / dt],
                      outputs=[x_b, self.v])
            x_a, x_b = x_b, x_a
        if x_a is not self.x:
            wp.copy(self.x, x_a)

    def positions(self) -> np.ndarray:
        return self.x.numpy().reshape(self.batch, self.num_vertices, 3).copy()  # numpy() aliases CPU memory
