"""`simulate`: plan, run and check a batch of scripted episodes (the one entry point dataset generation uses)."""

from __future__ import annotations

from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from clothsim import kernels
from clothsim.config import SimConfig
from clothsim.solver import ClothSolver, check_cpu_threads
from clothsim.tasks import check_task_ids, plan_episode
from clothsim.template import Template, grid_template
from clothsim.validity import reject_reason


@dataclass
class EpisodeBatch:
    positions: np.ndarray  # (B, T, N, 3) float32
    actions: np.ndarray  # (B, T-1, 3) float32
    grasp_mask: np.ndarray  # (B, N) bool
    task: np.ndarray  # (B,) int64
    episode_id: np.ndarray  # (B,) int64
    valid: np.ndarray  # (B,) bool
    reject_reason: list[str] = field(default_factory=list)  # "" where valid
    seed: int = 0

    def __len__(self) -> int:
        return int(self.positions.shape[0])

    def select(self, rows) -> EpisodeBatch:
        rows = np.asarray(rows)
        if rows.dtype == bool:
            rows = np.flatnonzero(rows)
        return EpisodeBatch(self.positions[rows], self.actions[rows], self.grasp_mask[rows], self.task[rows],
                            self.episode_id[rows], self.valid[rows], [self.reject_reason[i] for i in rows], self.seed)


def reset_to_plans(solver: ClothSolver, plans: list) -> None:
    """Put the solver's cloths at the plans' start (in place where it can: a captured CUDA graph stays valid)."""
    solver.reset(np.stack([pl.initial_positions for pl in plans]), np.stack([pl.grasp_mask for pl in plans]))


def episode_actions(plans: list, device) -> wp.array:
    """The plans' actions (B, T-1, 3) as one device array in (T-1, B) order: control step t's B actions are rows
    t * B ... (t + 1) * B - 1, what `ClothSolver.set_action(actions, offset=t * B)` takes."""
    actions = np.stack([pl.actions for pl in plans]).transpose(1, 0, 2)
    return wp.array(np.ascontiguousarray(actions).reshape(-1, 3), dtype=wp.vec3, device=device)


def _run_episodes(plans: list, template: Template, config: SimConfig, device: str) -> tuple[np.ndarray, np.ndarray]:
    """Step one solver through the planned episodes -> positions (B, T, N, 3), contact-list overflow (B,)."""
    b, n, t_frames = len(plans), template.num_vertices, config.episode_frames
    solver = ClothSolver(template, config, b, device)
    reset_to_plans(solver, plans)
    dev = solver.device
    actions_tb = episode_actions(plans, dev)
    record = wp.empty(t_frames * b * n, dtype=wp.vec3, device=dev)  # (T, B, N) on device: one copy back at the end
    p = b * n
    wp.copy(record, solver.x, dest_offset=0, count=p)
    for t in range(t_frames - 1):
        solver.set_action(actions_tb, offset=t * b)
        solver.step()
        wp.copy(record, solver.x, dest_offset=(t + 1) * p, count=p)
    positions = record.numpy().reshape(t_frames, b, n, 3).transpose(1, 0, 2, 3).copy()  # (B, T, N, 3)
    return positions, solver.contact_overflow()


def simulate(
    episode_ids: Sequence[int],
    seed: int,
    template: Template | None = None,
    config: SimConfig = SimConfig(),
    device: str = "cpu",
    tasks: Sequence[int] | int | None = None,
    threads: int = 1,
) -> EpisodeBatch:
    """Simulate the scripted episodes `episode_ids` (task per episode: `tasks`, default episode_id % 3) together.

    Episode b depends only on (seed, episode_ids[b], tasks[b], config, template). threads > 1 (CPU only) splits the
    batch over that many solvers stepping in parallel threads.
    """
    config.validate()
    template = grid_template() if template is None else template
    ids = np.asarray(list(episode_ids) if not isinstance(episode_ids, np.ndarray) else episode_ids)
    if ids.ndim != 1 or ids.size == 0:
        raise ValueError("simulate needs a non-empty 1-D list of episode ids")
    if not np.issubdtype(ids.dtype, np.integer) or ids.min() < 0:
        raise ValueError(f"episode ids must be non-negative integers, got {ids[:5].tolist()}...")
    if int(seed) != seed or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    ids = ids.astype(np.int64)
    if tasks is None:
        task_arr = ids % 3
    elif np.ndim(tasks) == 0:
        task_arr = np.full(ids.shape, tasks)
    else:
        task_arr = np.asarray(tasks)
        if task_arr.shape != ids.shape:
            raise ValueError(f"tasks has {task_arr.size} entries for {ids.size} episodes")
    task_arr = check_task_ids(task_arr)
    check_cpu_threads(threads, device)

    plans = [plan_episode(template, config, int(seed), int(i), int(t)) for i, t in zip(ids, task_arr, strict=True)]
    mask = np.stack([pl.grasp_mask for pl in plans])  # (B, N)
    actions = np.stack([pl.actions for pl in plans])  # (B, T-1, 3)
    chunks = np.array_split(np.arange(len(plans)), min(threads, len(plans)))
    if len(chunks) == 1:
        positions, overflow = _run_episodes(plans, template, config, device)
    else:
        # Warp's CPU launches release the GIL, so each thread's solver runs on its own core. On the CPU an episode
        # is bit-identical whatever batch it runs in, so the split does not change the result. The kernels are
        # loaded here first so that no two threads compile or load the module at once.
        wp.load_module(kernels, device="cpu")
        with ThreadPoolExecutor(len(chunks)) as pool:
            parts = list(pool.map(lambda rows: _run_episodes([plans[r] for r in rows], template, config, device),
                                  chunks))
        positions = np.concatenate([q for q, _ in parts])
        overflow = np.concatenate([o for _, o in parts])

    reasons = [f"more than {config.max_contact_candidates} self-contact candidates for one particle "
               "(raise max_contact_candidates)" if overflow[k] else reject_reason(positions[k], template, config)
               for k in range(len(plans))]
    return EpisodeBatch(
        positions=positions, actions=actions, grasp_mask=mask, task=task_arr, episode_id=ids,
        valid=np.array([r == "" for r in reasons]), reject_reason=reasons, seed=int(seed),
    )
