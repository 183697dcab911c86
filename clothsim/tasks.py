"""Scripted expert episodes for the three tasks, randomized from each episode's own random stream.

An episode's plan depends only on (seed, episode_id, task, config, template): its generator is seeded with
`SeedSequence([seed, episode_id, task])`, so it never depends on which batch it is simulated in.

Task geometry is defined in material coordinates (uv), so it works for any template, not only the grid:
corners are the vertices nearest to the corners of the uv bounding box, sides are its edges.
- corner-to-side-fold: a corner is carried in an arc over the cloth to a point on the opposite side.
- diagonal-fold: a corner is carried in an arc onto the opposite corner.
- vertical-lift: a corner or edge midpoint is lifted straight up until the cloth hangs.
The gripper path follows a minimum-jerk profile; the episode ends with a hold so the cloth settles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from clothsim.config import SimConfig
from clothsim.template import Template

TASK_NAMES: tuple[str, ...] = ("corner-to-side-fold", "diagonal-fold", "vertical-lift")
UP = np.array([0.0, 1.0, 0.0])


def task_id(name: str) -> int:
    """Task name -> id (0, 1, 2); ValueError listing the valid names."""
    if name not in TASK_NAMES:
        raise ValueError(f"unknown task '{name}'; valid tasks: {', '.join(TASK_NAMES)}")
    return TASK_NAMES.index(name)


def check_task_ids(tasks) -> np.ndarray:
    tasks = np.asarray(tasks)
    if tasks.size and (not np.issubdtype(tasks.dtype, np.integer) or tasks.min() < 0 or tasks.max() >= len(TASK_NAMES)):
        raise ValueError(f"unknown task id in {np.unique(tasks).tolist()}; valid ids: 0..{len(TASK_NAMES) - 1} "
                         f"({', '.join(TASK_NAMES)})")
    return tasks.astype(np.int64)


# ------------------------------------------------------------------------------------------------
#                                      Episode plan
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class EpisodePlan:
    initial_positions: np.ndarray  # (N, 3) float32, the cloth flat on the ground, rotated and shifted
    grasp_mask: np.ndarray  # (N,) bool
    actions: np.ndarray  # (T-1, 3) float32 gripper displacement per control step
    pick_vertex: int
    target: np.ndarray  # (3,) float64 world target of the pick vertex


def episode_rng(seed: int, episode_id: int, task: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(episode_id), int(task)]))


ANCHOR_SIGNS = ((-1, -1), (1, -1), (1, 1), (-1, 1), (0, -1), (1, 0), (0, 1), (-1, 0))  # corners, edge midpoints


class TaskGeometry:
    """What every plan reads off the template, computed once for a batch of plans (it was ~4/5 of a plan's time):
    the material frame, the rest shape about its centre, the vertices at the corners and edge midpoints of the uv
    box, and each such pick vertex's pinch. Plans made with it are bit-identical to plans made without."""

    def __init__(self, template: Template, grasp_radius: float) -> None:
        self.uv = template.uv.astype(np.float64)
        uv_lo, uv_hi = self.uv.min(0), self.uv.max(0)
        self.uv_mid, self.uv_half = (uv_lo + uv_hi) / 2, (uv_hi - uv_lo) / 2
        rest = template.rest_positions.astype(np.float64)
        self.rest_centred = rest - (rest.min(0) + rest.max(0)) / 2
        self.grasp_radius = grasp_radius
        self._anchors = {signs: self.nearest_vertex(self.uv_mid + np.array(signs) * self.uv_half)
                         for signs in ANCHOR_SIGNS}
        self._pinches: dict[int, np.ndarray] = {}

    def nearest_vertex(self, point_uv: np.ndarray) -> int:
        return int(np.argmin(((self.uv - point_uv) ** 2).sum(1)))

    def vertex_at(self, sign_u: float, sign_v: float) -> int:
        return self._anchors[(int(sign_u), int(sign_v))]

    def pinch(self, pick: int) -> np.ndarray:
        """(N,) bool: the vertices within the grasp radius of `pick` in material space (a fresh array)."""
        if pick not in self._pinches:
            grasp = np.sqrt(((self.uv - self.uv[pick]) ** 2).sum(1)) <= self.grasp_radius
            grasp[pick] = True
            self._pinches[pick] = grasp
        return self._pinches[pick].copy()


def plan_episodes(template: Template, config: SimConfig, seed: int, episode_ids, tasks) -> list[EpisodePlan]:
    """The plans of episodes `episode_ids` with tasks `tasks` (one each), sharing one TaskGeometry."""
    geometry = TaskGeometry(template, config.grasp_radius)
    return [plan_episode(template, config, seed, int(i), int(t), geometry)
            for i, t in zip(episode_ids, tasks, strict=True)]


def plan_episode(template: Template, config: SimConfig, seed: int, episode_id: int, task: int,
                 geometry: TaskGeometry | None = None) -> EpisodePlan:
    geometry = TaskGeometry(template, config.grasp_radius) if geometry is None else geometry
    rng = episode_rng(seed, episode_id, task)
    r = config.tasks
    uv_mid, uv_half = geometry.uv_mid, geometry.uv_half

    # Placement: in-plane rotation about the cloth centre, then a shift; resting on the ground.
    theta = rng.uniform(*r.rotation)
    offset = rng.uniform(-r.offset, r.offset, size=2)
    c, s = math.cos(theta), math.sin(theta)
    rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    placed = geometry.rest_centred @ rot.T + np.array([offset[0], 0.0, offset[1]])
    placed[:, 1] -= placed[:, 1].min()
    initial = placed.astype(np.float32)

    vertex_at = geometry.vertex_at
    corner = np.array([(-1, -1), (1, -1), (1, 1), (-1, 1)][rng.integers(4)], dtype=np.float64)
    lift = 0.0
    if task == 0:  # corner-to-side-fold: land on the side opposite along one axis, somewhere along it
        axis = int(rng.integers(2))
        frac = rng.uniform(*r.side_fraction)
        tgt = corner.copy()
        tgt[axis] = -corner[axis]
        tgt[1 - axis] = corner[1 - axis] * (1 - 2 * frac)
        pick = vertex_at(*corner)
        target_uv = uv_mid + tgt * uv_half
        target_vertex = geometry.nearest_vertex(target_uv)
    elif task == 1:  # diagonal-fold: onto the opposite corner
        pick = vertex_at(*corner)
        target_vertex = vertex_at(*(-corner))
    elif task == 2:  # vertical-lift: a corner or an edge midpoint straight up
        pick = vertex_at(*ANCHOR_SIGNS[rng.integers(len(ANCHOR_SIGNS))])
        target_vertex = pick
        lift = rng.uniform(*r.lift_height)
    else:
        raise ValueError(f"unknown task id {task}; valid ids: 0..{len(TASK_NAMES) - 1}")

    start = initial[pick].astype(np.float64)
    if task == 2:
        target = start + UP * (lift - start[1])
        arc = 0.0
    else:
        jitter = rng.uniform(-r.target_jitter, r.target_jitter, size=2)
        # Land above the lower layer with room for the ring of cloth that hangs just below the pinch: landing at one
        # collision distance left it none, so the kinematic pinch drove that ring through the lower layer (worst
        # edge ~50 %, layers 0.28 collision distances apart on the 40 x 40 cloth).
        target = initial[target_vertex].astype(np.float64) + np.array(
            [jitter[0], r.land_clearance * config.collision_distance, jitter[1]])
        arc = rng.uniform(*r.arc_height)
    move = int(rng.integers(r.move_steps[0], r.move_steps[1] + 1))
    delay = int(rng.integers(r.start_delay[0], r.start_delay[1] + 1))

    # Short episodes (tests, smoke) compress the script rather than fail: keep a hold at the end.
    n_act = config.num_actions
    hold = min(r.min_hold, n_act // 4)
    delay = min(delay, n_act // 8)
    move = max(1, min(move, n_act - delay - hold))

    frames = np.arange(n_act + 1, dtype=np.float64)
    u = np.clip((frames - delay) / move, 0.0, 1.0)
    s_profile = u ** 3 * (10 - 15 * u + 6 * u ** 2)  # minimum jerk: zero velocity and acceleration at both ends
    path = start + s_profile[:, None] * (target - start) + (4 * arc * s_profile * (1 - s_profile))[:, None] * UP
    actions = np.diff(path, axis=0).astype(np.float32)  # (T-1, 3)

    return EpisodePlan(initial, geometry.pinch(pick), actions, pick, target)
