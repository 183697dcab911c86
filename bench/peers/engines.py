"""The two engines on a `Problem`: clothsim's solver, and Newton (XPBD, VBD, Style3D) built from the same cloth,
masses, pinch and control step."""

import time
from dataclasses import dataclass

import numpy as np
import warp as wp

from bench.peers.problem import SWAP, WORLD_PITCH, Problem, from_newton, to_newton
from clothsim.simulate import episode_actions, reset_to_plans
from clothsim.solver import ClothSolver, constraint_pairs
from clothsim.template import Template


class Recorder:
    """Frames of the first `episodes` cloths of a particle array (B * N, vec3), one device copy per control step."""

    def __init__(self, episodes: int, steps: int, num_vertices: int, device):
        self.count = episodes * num_vertices
        self.shape = (steps + 1, episodes, num_vertices, 3)
        self.buffer = wp.zeros(max(1, (steps + 1) * self.count), dtype=wp.vec3, device=device)

    def take(self, x: wp.array, frame: int) -> None:
        if self.count:
            wp.copy(self.buffer, x, dest_offset=frame * self.count, src_offset=0, count=self.count)

    def frames(self) -> np.ndarray:
        """(Q, T, N, 3) in the engine's own coordinates."""
        t, q, n, _ = self.shape
        return self.buffer.numpy()[: t * q * n].reshape(t, q, n, 3).transpose(1, 0, 2, 3).copy()


class ClothsimRun:
    """clothsim's solver on the problem's episodes `rows` (one part of the batch: threads split it)."""

    label = "clothsim"

    def __init__(self, problem: Problem, rows: np.ndarray, device: str, record: int):
        self.problem, self.plans = problem, [problem.plans[r] for r in rows]
        self.solver = ClothSolver(problem.template, problem.config, len(self.plans), device)
        self.actions = episode_actions(self.plans, self.solver.device)
        self.recorder = Recorder(min(record, len(self.plans)), problem.steps, problem.template.num_vertices,
                                 self.solver.device)
        self.device = self.solver.device
        self.reset()
        self.step(0)  # warm-up: kernel load (and CUDA graph capture)
        wp.synchronize_device(self.device)

    def reset(self) -> None:
        reset_to_plans(self.solver, self.plans)
        self.recorder.take(self.solver.x, 0)

    def step(self, t: int) -> None:
        self.solver.set_action(self.actions, offset=t * self.solver.batch)
        self.solver.step()
        self.recorder.take(self.solver.x, t + 1)

    def frames(self) -> np.ndarray:
        return self.recorder.frames()  # clothsim's own coordinates


@dataclass(frozen=True)
class NewtonSetup:
    """One Newton configuration. Stiffnesses in Newton's units (see `newton_mapping` for what they map from)."""

    solver: str  # xpbd | vbd | style3d
    self_contact: bool
    substeps: int = 40
    iterations: int = 1
    stretch_ke: float = 1e8  # XPBD: springs on the mesh edges (N/m); VBD/Style3D: membrane (StVK) stiffness (N/m)
    shear_ke: float = 1e6  # XPBD: springs across the quads' other diagonal (N/m); VBD/Style3D: membrane shear
    bend_ke: float = 500.0  # XPBD: springs across the other interior edges (N/m); VBD/Style3D: dihedral (N/rad)
    contact_ke: float = 1e4  # VBD / Style3D soft contacts (N/m)
    contact_kd: float = 1e-2
    name: str = ""

    @property
    def label(self) -> str:
        contact = "self-contact" if self.self_contact else "no self-contact"
        ks = f"ke {self.stretch_ke:.3g}/{self.shear_ke:.3g}/{self.bend_ke:.3g}"
        return (f"Newton {self.solver.upper() if self.solver != 'style3d' else 'Style3D'} {self.name}, {contact}, "
                f"{self.substeps} substeps x {self.iterations} it, {ks}").replace("  ", " ").replace(" ,", ",")


# XPBD springs: clothsim's constraint kinds (solver.constraint_pairs: 0 stretch, 1 shear, 2 bend) -> stiffness field.
KIND_FIELDS = ("stretch_ke", "shear_ke", "bend_ke")


def spring_kinds(template: Template, springs: np.ndarray) -> np.ndarray:
    """(S,) clothsim's kind of each Newton spring (S, 2); ValueError if the two sets of pairs differ."""
    pairs, kinds = constraint_pairs(template)
    lookup = {(int(i), int(j)): int(k) for (i, j), k in zip(pairs, kinds, strict=True)}
    springs = np.sort(np.asarray(springs, np.int64).reshape(-1, 2), axis=1)
    missing = [tuple(s) for s in springs.tolist() if tuple(s) not in lookup]
    if missing or len(springs) != len(lookup):
        raise ValueError(f"Newton's springs are not clothsim's constraint pairs ({len(springs)} against {len(lookup)}, "
                         f"{len(missing)} unknown)")
    return np.array([lookup[tuple(s)] for s in springs.tolist()], np.int64)



@wp.kernel
def place_pinch(index: wp.array(dtype=wp.int32), anchor: wp.array(dtype=wp.vec3), world: wp.array(dtype=wp.int32),
                action: wp.array(dtype=wp.vec3), frac: float, q0: wp.array(dtype=wp.vec3),
                q1: wp.array(dtype=wp.vec3)):
    """A grasped particle at anchor + action x frac, in both state buffers (Newton leaves inactive particles be)."""
    t = wp.tid()
    p = anchor[t] + action[world[t]] * frac
    q0[index[t]] = p
    q1[index[t]] = p


@wp.kernel
def advance_pinch(anchor: wp.array(dtype=wp.vec3), world: wp.array(dtype=wp.int32), action: wp.array(dtype=wp.vec3)):
    t = wp.tid()
    anchor[t] = anchor[t] + action[world[t]]


class NewtonRun:
    """Newton on the problem's episodes `rows`: one model of replicated worlds, a captured graph per control step."""

    def __init__(self, problem: Problem, rows: np.ndarray, device: str, record: int, setup: NewtonSetup):
        import newton

        self.problem, self.setup, self.rows = problem, setup, np.asarray(rows)
        cfg, tpl = problem.config, problem.template
        self.radius = cfg.collision_distance / 2
        self.device = device
        b, n = len(self.rows), tpl.num_vertices
        timer = time.perf_counter()
        model = self._build(newton, b)
        self.build_seconds = time.perf_counter() - timer
        self.model = model
        timer = time.perf_counter()
        self.solver, self.pipeline, self.contacts = self._solver(newton)
        self.solver_seconds = time.perf_counter() - timer
        self.state_0, self.state_1, self.control = model.state(), model.state(), model.control()
        # the pinch: grasped particle indices, their world, their anchor (position at the control step's start)
        mask = problem.grasp_mask()[self.rows]  # (b, N)
        held = np.flatnonzero(mask.ravel())
        self.pinch_index = wp.array(held.astype(np.int32), dtype=wp.int32, device=device)
        self.pinch_world = wp.array((held // n).astype(np.int32), dtype=wp.int32, device=device)
        self.pinch_anchor = wp.zeros(len(held), dtype=wp.vec3, device=device)
        actions = problem.actions()[self.rows][..., SWAP]  # (b, T-1, 3) Newton axes
        self.actions = wp.array(np.ascontiguousarray(actions.transpose(1, 0, 2)).reshape(-1, 3).astype(np.float32),
                                dtype=wp.vec3, device=device)
        self.action = wp.zeros(b, dtype=wp.vec3, device=device)
        self.recorder = Recorder(min(record, b), problem.steps, n, device)
        self.graph = None
        timer = time.perf_counter()
        self.reset()
        self._capture()
        self.step(0)  # warm-up: kernel compile/load
        wp.synchronize_device(device)
        self.warmup_seconds = time.perf_counter() - timer

    # --------------------------------------------------------------------------------------------

    def _world_offsets(self, count: int) -> np.ndarray:
        side = int(np.ceil(np.sqrt(count)))
        k = np.arange(count)
        return np.stack([(k % side) * WORLD_PITCH, (k // side) * WORLD_PITCH, np.zeros(count)], 1)  # (b, 3)

    def _build(self, newton, count: int):
        cfg, tpl, s = self.problem.config, self.problem.template, self.setup
        spacing = float(np.median(tpl.rest_lengths))
        nx = int(round(np.ptp(tpl.rest_positions[:, 0]) / spacing)) + 1
        cloth = newton.ModelBuilder(gravity=(0.0, 0.0, -cfg.gravity))
        grid = dict(pos=wp.vec3(0.0, 0.0, 0.0), rot=wp.quat_identity(), vel=wp.vec3(0.0, 0.0, 0.0),
                    dim_x=nx - 1, dim_y=tpl.num_vertices // nx - 1, cell_x=spacing, cell_y=spacing, mass=1.0,
                    particle_radius=self.radius)
        if s.solver == "xpbd":
            cloth.add_cloth_grid(**grid, add_springs=True, spring_ke=s.stretch_ke, spring_kd=0.0, tri_ke=0.0,
                                 tri_ka=0.0, tri_kd=0.0, edge_ke=0.0, edge_kd=0.0)
        elif s.solver == "vbd":
            cloth.add_cloth_grid(**grid, tri_ke=s.stretch_ke, tri_ka=s.stretch_ke, tri_kd=1e-6, edge_ke=s.bend_ke,
                                 edge_kd=0.0)
        elif s.solver == "style3d":
            from newton.solvers import SolverStyle3D, style3d

            SolverStyle3D.register_custom_attributes(cloth)
            style3d.add_cloth_grid(cloth, **grid, tri_aniso_ke=wp.vec3(s.stretch_ke, s.stretch_ke, s.shear_ke),
                                   tri_ka=s.stretch_ke, tri_kd=1e-6, edge_aniso_ke=wp.vec3(s.bend_ke, s.bend_ke,
                                                                                             s.bend_ke))
        else:
            raise ValueError(f"unknown Newton solver '{s.solver}'; use xpbd, vbd or style3d")
        # clothsim's lumped masses (add_cloth_grid gives every particle the same mass)
        masses = self.problem.masses()
        for i in range(tpl.num_vertices):
            cloth.particle_mass[i] = float(masses[i])
        builder = newton.ModelBuilder(gravity=(0.0, 0.0, -cfg.gravity))
        if s.solver == "style3d":
            newton.solvers.SolverStyle3D.register_custom_attributes(builder)
        offsets = self._world_offsets(count)
        builder.replicate(cloth, count, xforms=[wp.transform(wp.vec3(*o), wp.quat_identity()) for o in offsets])
        ground = builder.default_shape_cfg.copy()
        ground.mu = cfg.ground_friction
        builder.add_ground_plane(cfg=ground)
        if s.solver == "vbd":  # VBD's particle colouring: one cloth's, repeated per world (replicate drops it)
            cloth.color(include_bending=True)
            n = tpl.num_vertices
            builder.set_coloring([np.concatenate([np.asarray(g) + k * n for k in range(count)])
                                  for g in cloth.particle_color_groups])
        model = builder.finalize(device=self.device)
        # the episodes' placements, pinches (mass 0, ACTIVE cleared)
        self.offsets = offsets
        start = to_newton(self.problem.initial_positions()[self.rows], self.radius) + offsets[:, None]  # (b, N, 3)
        self.start = start.reshape(-1, 3).astype(np.float32)
        model.particle_q.assign(self.start)
        held = self.problem.grasp_mask()[self.rows].ravel()
        flags = model.particle_flags.numpy()
        flags[held] &= ~int(newton.ParticleFlags.ACTIVE)
        model.particle_flags.assign(flags)
        mass = model.particle_mass.numpy()
        mass[held] = 0.0
        model.particle_mass.assign(mass)
        model.particle_inv_mass.assign(np.where(mass > 0, 1.0 / np.maximum(mass, 1e-30), 0.0).astype(np.float32))
        if s.solver == "xpbd":
            springs = model.spring_indices.numpy().reshape(-1, 2)
            kinds = spring_kinds(tpl, springs[: len(springs) // count])
            ke = np.array([getattr(s, f) for f in KIND_FIELDS])[np.tile(kinds, count)]
            model.spring_stiffness.assign(ke.astype(np.float32))
            model.particle_mu = cfg.self_friction
            if not s.self_contact:
                model.particle_grid = None  # no particle-particle contacts (the solver skips them)
                model.particle_max_radius = 0.0
        model.soft_contact_mu = cfg.ground_friction
        model.soft_contact_ke, model.soft_contact_kd = s.contact_ke, s.contact_kd
        return model

    def _solver(self, newton):
        cfg, s, model = self.problem.config, self.setup, self.model
        if s.solver == "xpbd":
            pipeline = newton.CollisionPipeline(model)
            return newton.solvers.SolverXPBD(model, iterations=s.iterations), pipeline, pipeline.contacts()
        if s.solver == "vbd":
            pipeline = newton.CollisionPipeline(model, soft_contact_gap=cfg.collision_skin)
            solver = newton.solvers.SolverVBD(
                model, iterations=s.iterations, particle_enable_self_contact=s.self_contact,
                particle_self_contact_margin=cfg.collision_distance, particle_self_contact_gap=cfg.collision_skin,
                # clothsim's rule (material distance < 2 collision distances never collides) instead of the default
                # topological filter built in Python (~1.5 s per cloth)
                particle_rest_shape_contact_exclusion_radius=cfg.rest_skip_factor * cfg.collision_distance,
                particle_topological_contact_filter_threshold=1, collision_pipeline=pipeline)
            return solver, pipeline, None
        if not s.self_contact:  # solver.collision = None would drop the ground with the self-contact
            raise ValueError("Style3D handles the ground inside its self-collision: it has no mode without it")
        solver = newton.solvers.SolverStyle3D(model, config=newton.solvers.SolverStyle3D.Config(
            iterations=s.iterations))
        pipeline = newton.CollisionPipeline(model)
        return solver, pipeline, pipeline.contacts()

    def _control_step(self) -> None:
        s, dt = self.setup, self.problem.config.frame_dt / self.setup.substeps
        for k in range(s.substeps):
            wp.launch(place_pinch, dim=self.pinch_index.shape[0], device=self.device,
                      inputs=[self.pinch_index, self.pinch_anchor, self.pinch_world, self.action,
                              float(k + 1) / float(s.substeps), self.state_0.particle_q, self.state_1.particle_q])
            self.state_0.clear_forces()
            if self.contacts is not None:
                self.pipeline.collide(self.state_0, self.contacts)
            self.solver.step(self.state_0, self.state_1, self.control, self.contacts, dt)
            self.state_0, self.state_1 = self.state_1, self.state_0
        wp.launch(advance_pinch, dim=self.pinch_index.shape[0], device=self.device,
                  inputs=[self.pinch_anchor, self.pinch_world, self.action])

    def _capture(self) -> None:
        """One control step as a graph where the device and solver allow it (Style3D's host calls do not on the
        CPU, as its examples say); an even substep count keeps the two states' roles across replays."""
        self.graph = None
        if self.setup.solver == "style3d" and not wp.get_device(self.device).is_cuda:
            return
        if self.setup.substeps % 2:
            return
        # One step uncaptured first loads the modules it launches, and only those: force_module_load would compile
        # every Warp module imported (all of Newton's, minutes on a fresh CUDA kernel cache).
        self._control_step()
        self.reset()
        with wp.ScopedCapture(device=self.device, force_module_load=False) as capture:
            self._control_step()
        self.graph = capture.graph
        self.reset()  # a CPU capture may have run the launches

    @property
    def label(self) -> str:
        return self.setup.label

    def reset(self) -> None:
        for state in (self.state_0, self.state_1):
            state.particle_q.assign(self.start)
            state.particle_qd.zero_()
        held = self.pinch_index.numpy()
        self.pinch_anchor.assign(self.start[held])
        if self.setup.solver == "vbd" and self.setup.self_contact:
            self.solver.rebuild_bvh(self.state_0)
        self.recorder.take(self.state_0.particle_q, 0)

    def step(self, t: int) -> None:
        wp.copy(self.action, self.actions, dest_offset=0, src_offset=t * self.action.shape[0],
                count=self.action.shape[0])
        if self.graph is not None:
            wp.capture_launch(self.graph)
        else:
            self._control_step()
        self.recorder.take(self.state_0.particle_q, t + 1)

    def frames(self) -> np.ndarray:
        q = self.recorder.shape[1]
        return from_newton(self.recorder.frames() - self.offsets[:q, None, None], self.radius)

