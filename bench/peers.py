"""clothsim beside NVIDIA Newton: the same cloth, pinch paths and control step on both engines, timed in one run.

    pip install -e '.[peers]'                                  # brings newton (never needed by `make test`)
    python bench/peers.py --device cpu                         # batch 1 and 8 -> results/bench-peers.md
    python bench/peers.py --device cuda --batch 1 1024 4096 --budget-s 420

The problem (`Problem`, from clothsim's own config, template and task scripts): the 40 x 40 cloth at 0.00625 m, the
scripted episodes of the three tasks (episode i runs task i % 3, seed 0, as `clothsim.bench` and dataset generation
run them), each control step 0.08 s of 40 substeps, the grasped vertices driven kinematically along the script.
Newton gets the same lumped particle masses, gravity, ground friction, particle radius = half clothsim's collision
distance, its distance constraints where the solver has them (XPBD springs are exactly clothsim's 9,126 pairs), and
the pinch: grasped particles have mass 0 and the ACTIVE flag cleared, and a small kernel writes their position at
every substep (anchor + action x (k + 1) / substeps, clothsim's own float32 path), as Newton's cloth_twist example
drives its kinematic vertices. Newton is z-up: positions map by swapping y and z (a reflection, so lengths, heights
and distances are the same) and are lifted by the particle radius (Newton's particles touch the ground at one radius;
clothsim's at their centre), and mapped back before any metric.

Every row runs whole episodes, recording the frames of its first `--quality-episodes` episodes (a device copy per
control step, on both engines alike), and reports from that same run: env-steps/s (median over `--repeats`: each row
timed once as soon as it is built, the later repeats interleaved row by row so shared-CPU noise hits all alike), the
worst and the 99th-percentile edge strain |l - L| / L over every edge and frame, the closest pair that clothsim's
self-collision must space (material distance >= 2 collision distances) in collision distances, the ground penetration (m
below the ground) and the pinch error (m between a grasped vertex and its scripted position), and the fold drift (in a
fold episode, how far the vertex farthest in material from the pick moved by the end, in cloth sides). A row is valid by
clothsim's own checks and the task's (`verdict`): worst strain < 10 %, closest pair >= 0.75 collision distances,
penetration <= SimConfig.max_penetration, pinch error <= PINCH_TOLERANCE, finite, and each fold's far side left in place
(drift <= MAX_FOLD_DRIFT: a cloth that the pinch drags or flips over whole stretches nothing and passes the rest). Setup
(model build, solver construction, kernel compile, graph capture) is timed apart from stepping.

The results file is rewritten after every build and every timed repeat. SIGTERM (`timeout` at a device call's limit)
during a timed repeat stops it after its current step and writes the row over the steps it did (exit 143); during a
build it exits at once. A Style3D step at CPU batch 8 takes ~100 s: give `timeout -k` that margin.
"""

import argparse
import os
import signal
import statistics
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import warp as wp

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.provenance import write_results  # noqa: E402
from clothsim.config import SimConfig  # noqa: E402
from clothsim.simulate import episode_actions, reset_to_plans  # noqa: E402
from clothsim.solver import ClothSolver, constraint_pairs, lumped_masses  # noqa: E402
from clothsim.tasks import TASK_NAMES, EpisodePlan, plan_episode  # noqa: E402
from clothsim.template import Template, grid_template  # noqa: E402
from clothsim.validity import closest_colliding_distance, edge_strain  # noqa: E402

MAX_STRAIN = 0.10  # issue #2's target, what results/sim-quality.md checks
MIN_CLOSEST = 0.75  # closest colliding pair, in collision distances (results/sim-quality.md)
# A fold leaves the side it folds onto where it lay: the vertex farthest (in material) from the pick may drift at
# most this fraction of the cloth's side by the episode's end (clothsim: 0.008-0.030 over episodes 0-7, Newton VBD
# <= 0.005). A cloth dragged or flipped over whole by the pinch passes every other check but did not fold.
MAX_FOLD_DRIFT = 0.1
PINCH_TOLERANCE = 1e-4  # m: a grasped vertex off its scripted path by more than this is not following the script
SWAP = np.array([0, 2, 1])  # clothsim (x, y up, z) <-> Newton (x, y, z up): swap y and z
WORLD_PITCH = 0.75  # m between Newton worlds (XPBD's particle grid spans every world: cloths must lie apart)
TITLE = "# clothsim beside NVIDIA Newton"


# ------------------------------------------------------------------------------------------------
#                                      The problem, engine-neutral
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Problem:
    """A batch of clothsim's scripted episodes: what both engines simulate."""

    template: Template
    config: SimConfig
    plans: tuple[EpisodePlan, ...]
    tasks: tuple[int, ...]  # each plan's task id (TASK_NAMES)

    @classmethod
    def scripted(cls, batch: int, template: Template | None = None, config: SimConfig = SimConfig(),
                 seed: int = 0) -> "Problem":
        """Episodes 0 .. batch - 1, task i % 3 (what clothsim.bench.episode_solver and dataset generation run)."""
        if batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")
        template = grid_template() if template is None else template
        config.validate()
        tasks = tuple(i % 3 for i in range(batch))
        return cls(template, config, tuple(plan_episode(template, config, seed, i, t) for i, t in enumerate(tasks)),
                   tasks)

    @property
    def batch(self) -> int:
        return len(self.plans)

    @property
    def steps(self) -> int:
        return self.config.num_actions

    def masses(self) -> np.ndarray:
        """(N,) clothsim's lumped particle masses (kg): a third of each adjacent triangle's area x areal density."""
        return lumped_masses(self.template, self.config.areal_density)

    def initial_positions(self) -> np.ndarray:
        return np.stack([p.initial_positions for p in self.plans])  # (B, N, 3)

    def grasp_mask(self) -> np.ndarray:
        return np.stack([p.grasp_mask for p in self.plans])  # (B, N)

    def actions(self) -> np.ndarray:
        return np.stack([p.actions for p in self.plans])  # (B, T-1, 3)

    def pinch_path(self) -> np.ndarray:
        """(B, T, 3) the gripper's displacement from its start at every frame (the grasped vertices move with it)."""
        a = self.actions().astype(np.float64)
        return np.concatenate([np.zeros_like(a[:, :1]), np.cumsum(a, axis=1)], axis=1)


def to_newton(points: np.ndarray, radius: float) -> np.ndarray:
    """clothsim positions (..., 3), y up, centres on the ground -> Newton's, z up, lifted by the particle radius."""
    out = np.asarray(points, np.float64)[..., SWAP].copy()
    out[..., 2] += radius
    return out


def from_newton(points: np.ndarray, radius: float) -> np.ndarray:
    """The inverse of `to_newton`."""
    out = np.asarray(points, np.float64).copy()
    out[..., 2] -= radius
    return out[..., SWAP]


# ------------------------------------------------------------------------------------------------
#                                      Metrics and verdict
# ------------------------------------------------------------------------------------------------

def fold_drift(frames: np.ndarray, plan: EpisodePlan, template: Template) -> float:
    """How far the vertex farthest in material from the pick moved from its start by the last frame (T, N, 3), in
    the cloth's (longer) side."""
    rest = template.rest_positions
    far = int(np.argmax(np.linalg.norm(rest - rest[plan.pick_vertex], axis=1)))
    return float(np.linalg.norm(frames[-1, far] - frames[0, far]) / np.ptp(rest, axis=0).max())


def episode_metrics(frames: np.ndarray, plan: EpisodePlan, template: Template, config: SimConfig,
                    task: int) -> dict:
    """One episode's figures from its frames (T, N, 3), clothsim coordinates; `task` its id (TASK_NAMES): a fold's
    figures include `fold_drift`, a lift's do not (the whole cloth leaves the ground)."""
    frames = np.asarray(frames, np.float64)
    folds = TASK_NAMES[task].endswith("fold")
    if not np.isfinite(frames).all():
        return {"finite": False, "max_strain": np.inf, "p99_strain": np.inf, "closest": 0.0,
                "penetration": np.inf, "pinch_error": np.inf, "fold_drift": np.inf if folds else None}
    strain = edge_strain(frames, template)  # (T, E)
    steps = len(frames) - 1
    path = np.concatenate([[np.zeros(3)], np.cumsum(plan.actions[:steps].astype(np.float64), axis=0)])  # (T, 3)
    held = np.flatnonzero(plan.grasp_mask)
    target = plan.initial_positions[held][None].astype(np.float64) + path[:, None]  # (T, G, 3)
    return {"finite": True, "max_strain": float(strain.max()), "p99_strain": float(np.quantile(strain, 0.99)),
            "closest": closest_colliding_distance(frames, template, config) / config.collision_distance,
            "penetration": max(0.0, float(-frames[..., 1].min())),
            "pinch_error": float(np.linalg.norm(frames[:, held] - target, axis=-1).max()),
            "fold_drift": fold_drift(frames, plan, template) if folds else None}


def batch_metrics(frames: np.ndarray, problem: Problem) -> dict:
    """Episodes' frames (Q, T, N, 3) -> the worst of each figure over them; p99 over all their edges and frames."""
    rows = [episode_metrics(f, problem.plans[q], problem.template, problem.config, problem.tasks[q])
            for q, f in enumerate(frames)]
    drifts = [r["fold_drift"] for r in rows if r["fold_drift"] is not None]
    if not all(r["finite"] for r in rows):
        p99 = np.inf
    else:
        p99 = float(np.quantile(edge_strain(np.asarray(frames, np.float64), problem.template), 0.99))
    return {"episodes": len(rows), "tasks": [TASK_NAMES[t] for t in sorted(set(problem.tasks[: len(rows)]))],
            "finite": all(r["finite"] for r in rows), "max_strain": max(r["max_strain"] for r in rows), "p99_strain": p99,
            "closest": min(r["closest"] for r in rows), "penetration": max(r["penetration"] for r in rows),
            "pinch_error": max(r["pinch_error"] for r in rows), "fold_drift": max(drifts) if drifts else None}


def verdict(metrics: dict, config: SimConfig) -> str:
    """"" when the cloth passes clothsim's own checks, else what failed (one line)."""
    if not metrics["finite"]:
        return "non-finite (diverged)"
    failed = []
    if metrics["max_strain"] >= MAX_STRAIN:
        failed.append(f"strain {metrics['max_strain']:.3g} >= {MAX_STRAIN}")
    if metrics["closest"] < MIN_CLOSEST:
        failed.append(f"closest {metrics['closest']:.2f} < {MIN_CLOSEST}")
    if metrics["penetration"] > config.max_penetration:
        failed.append(f"penetration {metrics['penetration']:.2g} m > {config.max_penetration}")
    if metrics["pinch_error"] > PINCH_TOLERANCE:
        failed.append(f"pinch error {metrics['pinch_error']:.2g} m > {PINCH_TOLERANCE}")
    if (metrics["fold_drift"] or 0.0) > MAX_FOLD_DRIFT:
        failed.append(f"fold drift {metrics['fold_drift']:.2f} > {MAX_FOLD_DRIFT} sides (the cloth did not fold)")
    return "; ".join(failed)


def shortfall(metrics: dict, config: SimConfig) -> float:
    """How far a cloth is from passing `verdict`: each failed check's excess over its limit, relative to the limit,
    added up (0 when valid, inf when non-finite). Ranks the rows that fail, so 'closest to valid' is not just the
    least stretched (a cloth that fell through the ground stretches little)."""
    if not metrics["finite"]:
        return np.inf
    return (max(0.0, metrics["max_strain"] / MAX_STRAIN - 1.0) + max(0.0, 1.0 - metrics["closest"] / MIN_CLOSEST)
            + max(0.0, metrics["penetration"] / config.max_penetration - 1.0)
            + max(0.0, metrics["pinch_error"] / PINCH_TOLERANCE - 1.0)
            + max(0.0, (metrics["fold_drift"] or 0.0) / MAX_FOLD_DRIFT - 1.0))


# ------------------------------------------------------------------------------------------------
#                                      Engines
# ------------------------------------------------------------------------------------------------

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


def newton_mapping(config: SimConfig) -> dict:
    """clothsim's parameters and what each becomes in Newton (the table in results/bench-peers.md)."""
    ground = NewtonSetup.contact_ke
    rows_by_ke: dict[float, list[str]] = {}  # each stiffer ground once, with every row that uses it
    for i, s in enumerate(newton_setups()):
        if s.solver != "xpbd" and s.contact_ke != ground:
            rows_by_ke.setdefault(s.contact_ke, []).append(str(i))
    other = "; ".join(f"{ke:.0e} in row{'s' * (len(rows) > 1)} {', '.join(rows)}" for ke, rows in rows_by_ke.items())
    return {
        "cloth": "40 x 40 `add_cloth_grid` at 0.00625 m (same vertex order and quad diagonals as clothsim's grid)",
        "mass": f"clothsim's lumped masses, {config.areal_density} kg/m^2 (add_cloth_grid's uniform mass overwritten)",
        "gravity": f"{config.gravity} m/s^2 along -z",
        "ground friction": f"{config.ground_friction} (ground shape mu and model.soft_contact_mu)",
        "self friction": f"{config.self_friction} (model.particle_mu, XPBD); VBD/Style3D: one mu for all contacts",
        "collision distance": f"{config.collision_distance} m: particle radius {config.collision_distance / 2} "
                              "(XPBD pairs), VBD self-contact margin = collision distance, gap = clothsim's skin, "
                              "Style3D's own contact thickness (2 x its default 3 mm radius, not set)",
        "ground contact": "Newton's soft contacts; VBD/Style3D: model.soft_contact_ke = the row's contact ke "
                          f"({ground:.0e} N/m; {other}), XPBD: positional (no stiffness)",
        "stretch / shear / bend": f"1 / compliance = {1 / config.stretch_compliance:.3g} / "
                                  f"{1 / config.shear_compliance:.3g} / {1 / config.bend_compliance:.3g} N/m",
        "control step": f"{config.frame_dt} s; the pinch written every substep",
    }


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


# ------------------------------------------------------------------------------------------------
#                                      Timing
# ------------------------------------------------------------------------------------------------

class StepPacer:
    """Keeps the host at most one control step ahead of a CUDA device, so a time limit checked on the host measures
    finished work: a captured step is queued in microseconds, and without this a row's whole episode is queued
    before the first check (Style3D at batch 1,024 ran 117 s past a 45 s limit on an H200 at 4661df5). The step
    before the latest one is waited for, so the device is never idle on the host. Once a step takes `serial_after_s`
    or more, the step just queued is waited for instead: nothing is left queued when the host looks, so a limit or
    SIGTERM is acted on as the running step ends, not one step later (Style3D at 4,096 cloths: ~87 s a step), at a
    cost of the host's turnaround between steps (~0.1 ms against >= 1 s). On the CPU launches are synchronous and
    this does nothing. bench/peers.py paces every timed repeat since 41471e7 (SIGTERM and the progress lines need
    finished steps too)."""

    def __init__(self, device, serial_after_s: float = 1.0, clock=time.perf_counter):
        self.cuda = wp.get_device(device).is_cuda
        self.device, self.serial_after_s, self.clock = device, serial_after_s, clock
        self.previous: wp.Event | None = None
        self.serial = False
        self.finished_at = clock()  # made as the first step is queued

    @property
    def lag(self) -> int:
        """Steps queued that may not have finished when `stepped` returns (0 or 1)."""
        return int(self.previous is not None)

    def _finished(self) -> None:
        now = self.clock()
        self.serial |= now - self.finished_at >= self.serial_after_s  # one step's time: the device never idled
        self.finished_at = now

    def stepped(self) -> None:
        """Call after queueing a step: returns once every step before it (every step, once they are slow) has
        finished."""
        if not self.cuda:
            return
        event = wp.get_stream(self.device).record_event(wp.Event(self.device))
        if self.previous is not None:
            wp.synchronize_event(self.previous)
            self._finished()
        if self.serial:  # (it may have become so just above, from the step before this one)
            wp.synchronize_event(event)
            self._finished()
        self.previous = None if self.serial else event


class StepLog:
    """A timed repeat's progress for `Row.time_episodes(on_step=...)`: at most one line every `every_s` seconds
    with the steps finished, env-steps/s and seconds a step so far (a slow row's rate reads 0.04 at two decimals)
    and the time left (a Style3D row at CPU batch 8 takes ~100 s a step, an hour a repeat)."""

    def __init__(self, label: str, steps: int, batch: int, log=print, every_s: float = 60.0):
        self.label, self.steps, self.batch, self.log, self.every_s = label, steps, batch, log, every_s
        self.last = 0.0

    def __call__(self, done: int, seconds: float) -> None:
        if done == 0 or seconds - self.last < self.every_s:
            return
        self.last = seconds
        eta = seconds / done * (self.steps - done)
        self.log(f"    {self.label}: step {done}/{self.steps}, {done * self.batch / seconds:,.2f} env-steps/s, "
                 f"{seconds / done:.2f} s a step, {eta / 60:.1f} min left")


class Row:
    """One engine configuration at one batch: the batch split over `threads` runs stepping in parallel."""

    def __init__(self, make, problem: Problem, threads: int, record: int):
        timer = time.perf_counter()
        parts = np.array_split(np.arange(problem.batch), threads)
        # the quality episodes are the batch's first `record`, whichever parts hold them
        self.runs = [make(rows, int(np.clip(record - rows[0], 0, len(rows)))) for rows in parts]
        self.setup_seconds = time.perf_counter() - timer
        self.problem, self.times, self.rates, self.steps_done = problem, [], [], []
        self.measured: dict | None = None  # result() of the repeats so far (its metrics take ~1.6 s: 3 episodes)
        for run, rows in zip(self.runs, parts, strict=True):
            run.recorder_rows = len(rows)  # cloths this run steps
        self.pool = ThreadPoolExecutor(threads) if threads > 1 else None
        self.label = self.runs[0].label
        self.threads = threads

    def time_episodes(self, steps: int, limit_s: float | None = None, stop: "StopOnTerm | None" = None,
                      on_step=None) -> float:
        """Reset, then time `steps` control steps of every run; a run past `limit_s`, or once SIGTERM is requested
        (`stop`, deferred for the timing), stops after its current step (the rate counts the steps done, the
        metrics cover the recorded ones); `on_step(steps done, seconds)` after each finished step of the first run
        (a `StepLog`). Returns env-steps/s."""

        def go(run) -> int:
            paced = limit_s is not None or stop is not None or on_step is not None
            pacer = StepPacer(run.device) if paced else None
            for t in range(steps):
                run.step(t)
                if pacer is not None and t + 1 < steps:
                    pacer.stepped()  # the clock then counts finished steps (a GPU's queue hides them otherwise)
                    if on_step is not None and run is self.runs[0]:  # finished steps: the CPU's launches block
                        on_step(t + 1 - pacer.lag, time.perf_counter() - start)
                    late = limit_s is not None and time.perf_counter() - start > limit_s
                    if late or (stop is not None and stop.requested.is_set()):
                        wp.synchronize_device(run.device)
                        return t + 1
            wp.synchronize_device(run.device)
            return steps

        with stop.deferred() if stop is not None else nullcontext():
            for run in self.runs:
                run.reset()
            for run in self.runs:
                wp.synchronize_device(run.device)
            start = time.perf_counter()
            done = [go(self.runs[0])] if self.pool is None else list(self.pool.map(go, self.runs))
        seconds = time.perf_counter() - start
        env_steps = sum(d * run.recorder_rows for d, run in zip(done, self.runs, strict=True))
        self.times.append(seconds)
        self.rates.append(env_steps / seconds)
        self.steps_done.append(done[0])
        return env_steps / seconds

    def result(self) -> dict:
        """Rates and quality of the repeats so far (computed once per repeat: progress reports ask after each)."""
        if self.measured is not None and self.measured["repeats"] == len(self.times):
            return self.measured
        steps = min(self.steps_done)
        frames = np.concatenate([run.frames() for run in self.runs if run.recorder.shape[1]])[:, : steps + 1]
        metrics = batch_metrics(frames, self.problem)
        out = {"engine": self.label, "batch": self.problem.batch, "threads": self.threads, "steps": steps,
               "episode_steps": self.problem.steps, "repeats": len(self.times),
               "env_steps_per_s": statistics.median(self.rates), "best_env_steps_per_s": max(self.rates),
               "setup_seconds": self.setup_seconds, **metrics}
        out["verdict"] = verdict(metrics, self.problem.config) or "valid"
        out["shortfall"] = shortfall(metrics, self.problem.config)
        if hasattr(self.runs[0], "build_seconds"):
            out["build_seconds"] = sum(r.build_seconds for r in self.runs)
            out["solver_seconds"] = sum(r.solver_seconds for r in self.runs)
        self.measured = out
        return out

    def untimed(self) -> dict:
        """What a row built but not yet timed reports (the run may end before its first repeat)."""
        return {"engine": self.label, "batch": self.problem.batch,
                "verdict": f"built in {self.setup_seconds:.1f} s, not timed yet"}

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown()


def newton_setups() -> list[NewtonSetup]:
    """The Newton rows: clothsim's stiffness as mapped, then tuned as a user would (results/bench-peers.md says how
    each tuning was found). `--only` picks rows by index into this list."""
    return [
        NewtonSetup("xpbd", True, name="mapped"),  # 0: diverges (Jacobi sum of ~12 full corrections per particle)
        NewtonSetup("xpbd", True, stretch_ke=10.0, shear_ke=10.0, bend_ke=10.0, name="tuned"),  # 1: stiffest stable
        NewtonSetup("xpbd", False, stretch_ke=10.0, shear_ke=10.0, bend_ke=10.0, name="tuned"),  # 2
        # 3: 10 x the substeps buys ~100 x the stiffness (the Jacobi limit goes as 1 / dt^2)
        NewtonSetup("xpbd", True, substeps=400, stretch_ke=1000.0, shear_ke=1000.0, bend_ke=100.0, name="tuned"),
        NewtonSetup("vbd", False, iterations=10, stretch_ke=1e8, shear_ke=1e8, bend_ke=0.4, name="mapped"),  # 4
        NewtonSetup("vbd", False, iterations=5, stretch_ke=1e4, shear_ke=1e4, bend_ke=0.4, contact_ke=1e5,
                    name="tuned"),  # 5
        NewtonSetup("vbd", True, iterations=5, stretch_ke=1e4, shear_ke=1e4, bend_ke=0.4, contact_ke=1e5,
                    name="tuned"),  # 6
        NewtonSetup("style3d", True, iterations=4, stretch_ke=1e4, shear_ke=1e3, bend_ke=0.4, name="tuned"),  # 7
        # 8: 32 x the substeps, 1,000 x the stiffness: on the CPU the fold and the lift pass clothsim's checks, the
        # diagonal fold reaches 0.17 strain; 2,560 substeps at 4e4 N/m let the diagonal fold through itself (0.39)
        NewtonSetup("xpbd", True, substeps=1280, stretch_ke=1e4, shear_ke=1e4, bend_ke=1e3, name="tuned"),
        # 9: Style3D with 10 x the membrane, twice the iterations and row 5's ground contact (1e5 N/m): on the CPU
        # episodes 0-2 pass clothsim's checks (worst edge 0.050, penetration 0.08 mm) but the pinch flips the whole
        # cloth over in both folds (fold drift 1.22 / 1.40; bending 1e-3 .. 0.04 or ground 1e3 N/m drag it too);
        # at 1e6 / 1e5 N/m and 4 iterations the fold stretches 0.12, at 1e5 N/m and 4 iterations 0.19
        NewtonSetup("style3d", True, iterations=8, stretch_ke=1e5, shear_ke=1e4, bend_ke=0.4, contact_ke=1e5,
                    name="tuned"),
        # 10: Style3D that folds: a softer membrane (1e4 N/m, shear as stiff), bending 1e-3 (its Bergou bending scales
        # by 3 / rest area: 0.4 is ~400 x clothsim's at a fold) and 16 iterations; on the CPU both folds pass every
        # check, in place (drift 0.03 / 0.05), but the lift stretches 0.131 (0.103 at 32 iterations); at 8 iterations
        # the fold stretches 0.13, with shear 1e3 the diagonal fold 0.61 (0.27 at 16), at 3e4 N/m it drags (0.36)
        NewtonSetup("style3d", True, iterations=16, stretch_ke=1e4, shear_ke=1e4, bend_ke=1e-3, contact_ke=1e5,
                    name="soft"),
        # 11: row 10 converged further: at 64 iterations the lift holds (CPU, 2c20e0b: worst edge 0.091) and both folds
        # (0.044 / 0.040, drift 0.019 / 0.039): valid over episodes 0-53 on the CPU (batch 8 at 34e2329, 8-53 by
        # bench/peers_tune.py), 0-2 on an H100 and an H200
        NewtonSetup("style3d", True, iterations=64, stretch_ke=1e4, shear_ke=1e4, bend_ke=1e-3, contact_ke=1e5,
                    name="soft"),
    ]


class Terminated(BaseException):
    """SIGTERM outside a timed repeat (a BaseException, so a build's `except Exception` lets it through)."""


class StopOnTerm:
    """What SIGTERM (`timeout`'s signal at a call's limit) does to a run: during a timed repeat or a write it asks
    the repeat to stop after its current step, as `--max-row-s` does, so the row is written with the steps it did
    and nothing starts after it; at any other time (a build: minutes at 4,096 worlds) it raises `Terminated` at
    once, the rows before it already written (an H200 call at 122cbe2 lost a row 145 s into its timing)."""

    def __init__(self):
        self.requested = threading.Event()
        self.deferring = 0

    @contextmanager
    def deferred(self):
        self.deferring += 1
        try:
            yield
        finally:
            self.deferring -= 1

    def handle(self, signum, frame) -> None:
        self.requested.set()
        if not self.deferring:
            raise Terminated


def until_sigterm(work, in_build: str, in_step: str) -> int | None:
    """`work(stop)` with SIGTERM handled by a `StopOnTerm` (the handler put back after): None if it ran through,
    else 143 with one line on stderr, `in_build` where SIGTERM cut a build, `in_step` where it ended a timed repeat
    after its step."""
    stop = StopOnTerm()
    previous = signal.signal(signal.SIGTERM, stop.handle)
    try:
        work(stop)
    except Terminated:
        print(f"stopped by SIGTERM {in_build}", file=sys.stderr)
        return 143
    finally:
        signal.signal(signal.SIGTERM, previous)
    if stop.requested.is_set():
        print(f"stopped by SIGTERM: {in_step}", file=sys.stderr)
        return 143
    return None


def run_rows(batch: int, setups: list[NewtonSetup], device: str, threads: int, repeats: int, record: int,
             steps: int | None = None, budget_s: float | None = None, clock: float | None = None,
             config: SimConfig = SimConfig(), row_budget_s: float | None = None, max_row_s: float | None = None,
             log=print, on_progress=None, stop: StopOnTerm | None = None) -> list[dict]:
    """clothsim and each Newton setup at one batch. Each row is timed once as soon as it is built, before the next
    is built, so a build that runs past the call's limit (a 1,280-substep graph of 4,096 worlds took over 345 s on an
    H200) costs no row before it its rate; the later repeats are interleaved: each times every row once (a row whose
    timings already add up to `row_budget_s` is not repeated; nothing starts after `budget_s` since `clock`; a repeat
    stops after `max_row_s`, with the steps it did). `on_progress(results so far)` is called after every build and
    every timed repeat, so a caller can write what a killed run had measured (on a fresh GPU machine the builds
    compile Newton's kernels: minutes); once `stop` is requested no row is built or timed after the current one."""
    problem = Problem.scripted(batch, config=config)
    steps = problem.steps if steps is None else steps
    clock = time.perf_counter() if clock is None else clock
    makers = [("clothsim", lambda rows, rec: ClothsimRun(problem, rows, device, rec))]
    makers += [(s.label, lambda rows, rec, s=s: NewtonRun(problem, rows, device, rec, s)) for s in setups]
    rows, results = [], []
    deferred = stop.deferred if stop is not None else nullcontext

    def stopped() -> bool:
        return stop is not None and stop.requested.is_set()

    def progress() -> None:
        if on_progress is not None:
            with deferred():
                on_progress(results + [row.result() if row.times else row.untimed() for row in rows])

    def time_repeat(row: Row, r: int) -> None:
        rate = row.time_episodes(steps, max_row_s, stop, StepLog(row.label, steps, row.problem.batch, log))
        log(f"  repeat {r + 1}/{repeats} {row.label}: {rate:,.2f} env-steps/s over {row.steps_done[-1]} steps"
            + (" (stopped: SIGTERM)" if stopped() else ""))
        progress()

    for label, make in makers:
        if stopped():
            break
        if budget_s is not None and time.perf_counter() - clock > budget_s:
            results.append({"engine": label, "batch": batch, "verdict": "not run: time budget spent"})
            continue
        try:
            rows.append(Row(make, problem, threads, record))
            log(f"  built {label} at batch {batch} in {rows[-1].setup_seconds:.1f} s")
        except Exception as exc:  # a configuration Newton refuses (or runs out of memory) is reported, not fatal
            results.append({"engine": label, "batch": batch, "verdict": f"failed: {type(exc).__name__}: {exc}"[:200]})
            log(f"  {label}: {results[-1]['verdict']}")
            progress()
            continue
        progress()
        if repeats > 0 and not stopped():
            time_repeat(rows[-1], 0)
    for r in range(1, repeats):
        for row in rows:
            if stopped():
                break
            if budget_s is not None and time.perf_counter() - clock > budget_s:
                continue
            if row_budget_s is not None and sum(row.times) > row_budget_s:
                continue
            time_repeat(row, r)
    for row in rows:
        results.append(row.result())
        row.close()
    return results


# ------------------------------------------------------------------------------------------------
#                                      Results file
# ------------------------------------------------------------------------------------------------

def fmt(value, spec: str) -> str:
    return "-" if value is None or (isinstance(value, float) and not np.isfinite(value)) else format(value, spec)


def render(results: list[dict]) -> str:
    """The section's body under bench/provenance.py's title and provenance lines (newton's version among them)."""
    lines = [f"- load average (1, 5, 15 min): {', '.join(f'{x:.2f}' for x in os.getloadavg())}", "",
             "| engine, configuration | batch | threads | steps | env-steps/s median (best) | x clothsim | max strain | "
             "p99 strain | closest pair (cd) | penetration (m) | pinch error (m) | fold drift (sides) | "
             "setup s (build / solver) | checks |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    base = {r["batch"]: r["env_steps_per_s"] for r in results if r["engine"] == "clothsim" and "env_steps_per_s" in r}
    for r in results:
        if "env_steps_per_s" not in r:
            lines.append(f"| {r['engine']} | {r['batch']} | | | | | | | | | | | | {r['verdict']} |")
            continue
        ratio = r["env_steps_per_s"] / base[r["batch"]] if r["batch"] in base else None
        setup = f"{r['setup_seconds']:.1f}"
        if "build_seconds" in r:
            setup += f" ({r['build_seconds']:.1f} / {r['solver_seconds']:.1f})"
        lines.append(
            f"| {r['engine']} | {r['batch']} | {r['threads']} | {r['steps']} | {fmt(r['env_steps_per_s'], ',.2f')} "
            f"({fmt(r['best_env_steps_per_s'], ',.2f')}) | {fmt(ratio, '.3f')} | {fmt(r['max_strain'], '.3f')} | "
            f"{fmt(r['p99_strain'], '.3f')} | {fmt(r['closest'], '.2f')} | {fmt(r['penetration'], '.1e')} | "
            f"{fmt(r['pinch_error'], '.1e')} | {fmt(r['fold_drift'], '.3f')} | {setup} | {r['verdict']} |")
    episodes = sorted({r["episodes"] for r in results if "episodes" in r})
    lines += ["", f"Quality figures over the first {', '.join(map(str, episodes))} episode(s) of each batch and the "
              "row's control steps (all 37 unless a repeat was cut short: `--max-row-s` or SIGTERM); 'x clothsim' is "
              "the row's rate over clothsim's at the same batch; setup: model build, solver, kernel load, graph "
              "capture."]
    lines += ["", ratio_line(results)]
    return "\n".join(lines)


def episodes_covered(row: dict) -> str:
    """Which episodes a row's checks cover: the first `episodes` of the batch, of the tasks `batch_metrics` listed."""
    q, tasks = row["episodes"], row["tasks"]
    if len(tasks) == len(TASK_NAMES):
        return f"{q} episodes, all three tasks"
    return f"{q} episode{'s' if q > 1 else ''}: {', '.join(tasks)} only"


def whole_episodes(row: dict) -> bool:
    """Whether a row's steps are its episodes' all (not a repeat cut short, nor fewer asked by `--steps`)."""
    return row["steps"] == row["episode_steps"]


def cut_short(row: dict) -> str:
    return "" if whole_episodes(row) else f"; over {row['steps']} of {row['episode_steps']} steps"


def ratio_line(results: list[dict]) -> str:
    """Per batch: clothsim over the fastest valid Newton row; where none is valid, over the fastest Newton row at
    all and over the closest to valid (`shortfall`) among the rows that ran whole episodes."""
    out = []
    for batch in sorted({r["batch"] for r in results}):
        here = [r for r in results if r["batch"] == batch and "env_steps_per_s" in r]
        base = next((r for r in here if r["engine"] == "clothsim"), None)
        peers = [r for r in here if r["engine"] != "clothsim"]
        if base is None or not peers:
            continue
        rate = base["env_steps_per_s"]
        whole = [r for r in peers if r["finite"] and whole_episodes(r)]
        valid = [r for r in whole if r["verdict"] == "valid"]  # a repeat cut short has not shown a valid episode
        if valid:
            best = max(valid, key=lambda r: r["env_steps_per_s"])
            out.append(f"batch {batch}: clothsim {rate / best['env_steps_per_s']:.1f}x the fastest valid Newton row "
                       f"({best['engine']}; its checks cover {episodes_covered(best)})")
            continue
        fastest = max(peers, key=lambda r: r["env_steps_per_s"])
        line = (f"batch {batch}: no Newton row passes clothsim's checks over whole episodes; clothsim "
                f"{rate / fastest['env_steps_per_s']:.1f}x the fastest Newton row ({fastest['engine']}: "
                f"{fastest['verdict']}{cut_short(fastest)})")
        if whole:
            close = min(whole, key=lambda r: r["shortfall"])
            line += (f", {rate / close['env_steps_per_s']:.1f}x the closest to valid over whole episodes "
                     f"({close['engine']}: {close['verdict']})")
        if not whole_episodes(base):  # `--steps` or a cut: clothsim's rate is over its first steps too
            line += f" (clothsim{cut_short(base)})"
        out.append(line)
    return "Ratio: " + ("; ".join(out) if out else "no batch has both engines") + "."


def newton_version() -> str:
    try:
        import newton

        return newton.__version__
    except ImportError:
        return "not installed"


FAIRNESS = f"""Where the comparison favours one side:
- clothsim (quality): it carries machinery built for exactly this problem, which no Newton solver has: long-range
  limits 2/4/8 edges apart, tethers to the pinch, a strain band before and after the contacts and the settle
  iterations at every control step's end. Its rate pays for them; Newton's rows are its solvers as shipped.
- clothsim (CPU rate): its CPU path is one launch per control step per thread (`kernels.control_step_serial`);
  Newton runs its GPU launch sequence on the CPU, where every Warp launch is a serial loop (hundreds per substep). On
  the GPU both are parallel launch sequences in a captured graph.
- Newton (stiffness): XPBD's springs are a Jacobi sum of full corrections (~12 per particle), which diverges above
  ~10-30 N/m at a 2 ms substep (clothsim: 1e8 N/m, coloured Gauss-Seidel), so its tuned rows are far softer
  cloths; VBD/Style3D's membrane is StVK, not clothsim's springs, and their bending is dihedral (energy-matched to
  clothsim's bend springs at a 90 degree fold, 0.4 N/rad; clothsim's distance-based bending has no linear term at
  small angles), so the same numbers are not the same cloth.
- Newton (self-contact): XPBD tests every particle pair within two radii, mesh neighbours included (no topological
  filter, rest spacing 0.00625 against a 0.006 contact distance); VBD tests vertex-triangle and edge-edge pairs
  (stronger than clothsim's particle pairs: its quality for its cost) and skips pairs closer in the rest shape
  than clothsim's rule (2 collision distances), not its default Python-built topological filter (~1.5 s a cloth).
- Neither: the ground is a position clamp in clothsim and soft contacts in Newton (a particle's sphere touches the
  ground; penetration is measured for the sphere); Newton has no air drag (clothsim 0.3 /s) nor clothsim's internal
  damping; VBD/Style3D use one friction for the ground and the cloth (0.75; clothsim 0.75 / 0.3); XPBD's particle
  grid spans every world, so Newton's worlds lie 0.75 m apart; both engines split a CPU batch over the same threads,
  one solver each, and copy every control step's positions of the quality episodes.
Metrics and verdict are clothsim's own (`clothsim.validity`), applied to both engines' frames alike, and the fold's: a
fold leaves its far side where it lay (fold drift: how far the vertex farthest in material from the pick moved by the
episode's end, in cloth sides, at most {MAX_FOLD_DRIFT}; clothsim's move 0.01-0.03, Newton VBD's <= 0.005)."""


def preamble(config: SimConfig) -> str:
    mapping = "\n".join(f"| {k} | {v} |" for k, v in newton_mapping(config).items())
    return f"""{TITLE}

`bench/peers.py` (see its docstring for the method): the same 40 x 40 cloth, scripted episodes and 0.08 s control
step on clothsim and on Newton, timed in one run (each row once as it is built, later repeats interleaved); each
row's quality figures come from the same run.

| clothsim | Newton |
|---|---|
{mapping}

{FAIRNESS}"""


# ------------------------------------------------------------------------------------------------
#                                      Main
# ------------------------------------------------------------------------------------------------

def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    parser.add_argument("--batch", type=int, nargs="+", default=None, help="default: 1 8 (cpu), 1 1024 4096 (cuda)")
    parser.add_argument("--repeats", type=int, default=3, help="timings per row; the median is reported")
    parser.add_argument("--steps", type=int, default=None, help="control steps per episode (default: all 37)")
    parser.add_argument("--threads", type=int, default=None, help="CPU threads per row (default: all cores)")
    parser.add_argument("--quality-episodes", type=int, default=8, help="episodes per row the metrics cover")
    parser.add_argument("--only", nargs="+", default=None,
                        help="Newton setups by index into the list (default: all of them)")
    parser.add_argument("--budget-s", type=float, default=None, help="skip what would start after this many seconds")
    parser.add_argument("--row-budget-s", type=float, default=None,
                        help="repeat a row only while its timings add up to less than this (slow rows: fewer repeats)")
    parser.add_argument("--max-row-s", type=float, default=None,
                        help="stop a row's repeat after this many seconds (its rate and metrics cover the steps done)")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "bench-peers.md")
    args = parser.parse_args(argv)
    cuda = args.device != "cpu"
    args.batch = args.batch or ([1, 1024, 4096] if cuda else [1, 8])
    args.threads = args.threads or (1 if cuda else os.cpu_count() or 1)
    if min(args.batch) < 1 or args.repeats < 1 or args.threads < 1 or args.quality_episodes < 1:
        parser.error("--batch, --repeats, --threads and --quality-episodes must be positive")
    if args.steps is not None and not 1 <= args.steps <= SimConfig().num_actions:
        parser.error(f"--steps must be in 1..{SimConfig().num_actions}")
    if cuda and args.threads > 1:
        parser.error("--threads splits a batch over CPU cores; on cuda raise --batch instead")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if newton_version() == "not installed":
        print("error: newton is not installed: pip install -e '.[peers]'", file=sys.stderr)
        return 2
    wp.config.quiet = True
    wp.init()
    device = "cpu" if args.device == "cpu" else args.device
    if device != "cpu" and wp.get_cuda_device_count() == 0:
        print(f"error: device '{args.device}' does not exist: no CUDA device visible", file=sys.stderr)
        return 2
    setups = newton_setups()
    if args.only is not None:
        try:
            setups = [setups[int(i)] for i in args.only]
        except (ValueError, IndexError):
            print(f"error: --only takes indices 0..{len(setups) - 1}", file=sys.stderr)
            return 2
    batches = f"batch {' / '.join(map(str, args.batch))}"
    if args.only is not None:  # a call for other rows at the same batch is another section, not a replacement
        batches += f", rows {' '.join(args.only)}"
    clock, results, body = time.perf_counter(), [], ""

    def write(rows: list[dict]) -> str:  # after every build and timed repeat: a killed run keeps what it measured
        body = render(rows)
        write_results(args.out, preamble(SimConfig()), device, [batches], body, argv)
        return body

    def measure(stop: StopOnTerm) -> None:
        nonlocal results, body
        for batch in args.batch:
            if stop.requested.is_set():
                break
            print(f"batch {batch}", flush=True)
            done = list(results)  # the batches before this one
            results += run_rows(batch, setups, device, min(args.threads, batch), args.repeats,
                                args.quality_episodes, args.steps, args.budget_s, clock, row_budget_s=args.row_budget_s,
                                max_row_s=args.max_row_s, log=lambda m: print(m, flush=True),
                                on_progress=lambda rows, done=done: write(done + rows), stop=stop)
            with stop.deferred():
                body = write(results)

    stopped = until_sigterm(measure, f"before the next row was timed: {args.out} holds the rows measured",
                            f"wrote {args.out} (the last row timed over the steps it did)")
    if stopped is not None:
        return stopped
    print(body)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
