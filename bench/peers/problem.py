"""The problem both engines simulate (clothsim's scripted episodes), the coordinate mapping, and the metrics
and verdict applied to either engine's frames alike."""

from dataclasses import dataclass

import numpy as np

from clothsim.config import SimConfig
from clothsim.solver import lumped_masses
from clothsim.tasks import TASK_NAMES, EpisodePlan, plan_episode
from clothsim.template import Template, grid_template
from clothsim.validity import closest_colliding_distance, edge_strain

MAX_STRAIN = 0.10  # issue #2's target, what results/sim-quality.md checks
MIN_CLOSEST = 0.75  # closest colliding pair, in collision distances (results/sim-quality.md)
# A fold leaves the side it folds onto where it lay: the vertex farthest (in material) from the pick may drift at
# most this fraction of the cloth's side by the episode's end. A cloth dragged or flipped over whole by the pinch
# passes every other check but did not fold.
MAX_FOLD_DRIFT = 0.1
PINCH_TOLERANCE = 1e-4  # m: a grasped vertex off its scripted path by more than this is not following the script
SWAP = np.array([0, 2, 1])  # clothsim (x, y up, z) <-> Newton (x, y, z up): swap y and z
WORLD_PITCH = 0.75  # m between Newton worlds (XPBD's particle grid spans every world: cloths must lie apart)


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

