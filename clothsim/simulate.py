"""`simulate`: plan, run and check a batch of scripted episodes (the one entry point dataset generation uses)."""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import warp as wp

from clothsim import validity
from clothsim.config import SimConfig
from clothsim.episodes import EpisodeBatch
from clothsim.kernels import serial, tethers
from clothsim.solver import ClothSolver, check_cpu_threads, resolve_device
from clothsim.tasks import TaskGeometry, check_task_ids, plan_episode
from clothsim.template import Template, grid_template
from clothsim.validity import EpisodeChecker, reject_reasons


def reset_to_plans(solver: ClothSolver, plans: list) -> None:
    """Put the solver's cloths at the plans' start (in place where it can: a captured CUDA graph stays valid)."""
    solver.reset(np.stack([pl.initial_positions for pl in plans]), np.stack([pl.grasp_mask for pl in plans]))


def episode_actions(plans: list, device) -> wp.array:
    """The plans' actions (B, T-1, 3) as one device array in (T-1, B) order: control step t's B actions are rows
    t * B ... (t + 1) * B - 1, what `ClothSolver.set_action(actions, offset=t * B)` takes."""
    actions = np.stack([pl.actions for pl in plans]).transpose(1, 0, 2)
    return wp.array(np.ascontiguousarray(actions).reshape(-1, 3), dtype=wp.vec3, device=device)


@wp.kernel
def record_frame(x: wp.array(dtype=wp.vec3), frame: int, num_frames: int, num_vertices: int,
                 record: wp.array(dtype=wp.vec3)):
    """Copy the solver's positions (B * N,) into frame `frame` of the episode-major record (B * T * N,)."""
    p = wp.tid()
    b = p // num_vertices
    record[(b * num_frames + frame) * num_vertices + p - b * num_vertices] = x[p]


@dataclass(frozen=True)
class PlannedBatch:
    """A batch ready to launch: the episodes' plans and what identifies them."""

    plans: list  # clothsim.tasks.EpisodePlan, one per episode
    episode_ids: np.ndarray  # (B,) int64
    tasks: np.ndarray  # (B,) int64
    seed: int


class _SizedBuffers:
    """Everything a batch of one size needs, allocated once: the solver, the device record of the episodes' frames,
    two host buffers it is copied to in turn (pinned on CUDA, so the copy is one fast asynchronous transfer; on the
    CPU the records are host memory already: two of them), and the validity checker."""

    def __init__(self, template: Template, config: SimConfig, batch: int, device: str) -> None:
        self.solver = ClothSolver(template, config, batch, device)
        size = batch * config.episode_frames * template.num_vertices
        if wp.get_device(device).is_cuda:
            self.device_records = [wp.empty(size, dtype=wp.vec3, device=device)]
            self.host_records = [wp.empty(size, dtype=wp.vec3, device="cpu", pinned=True) for _ in range(2)]
        else:
            self.device_records = [wp.empty(size, dtype=wp.vec3, device=device) for _ in range(2)]
            self.host_records = self.device_records
        self.checker = EpisodeChecker(template, config, batch, device)
        self.turn = 0


class EpisodeRunner:
    """Simulates batches of planned episodes on one device, one batch in flight at a time, reusing from batch to
    batch the solver (and its captured CUDA graph), the device record and the host buffers of each batch size.

    `launch` enqueues a batch (reset, the control steps, the validity check, the copy of its frames to the host) and
    returns; on CUDA it returns while the GPU works, so the caller can plan the next batch meanwhile (on the CPU the
    work is done by then). `collect` waits for it. A collected batch's positions are a view of a host buffer that
    the batch after next of the same size overwrites: copy what must outlive it. `seconds` accumulates the host's
    time in `launch` (reset and stepping; on the CPU the simulation itself), in launching the validity check (on the
    CPU: the check itself) and blocked in `collect`.
    """

    def __init__(self, template: Template, config: SimConfig, device: str = "cpu") -> None:
        self.template, self.config = template, config.validate()
        self.device = resolve_device(device)
        self.geometry = TaskGeometry(template, config.grasp_radius)
        self._sized: dict[int, _SizedBuffers] = {}
        self._pending: tuple | None = None
        self.seconds = {"launch": 0.0, "check": 0.0, "wait": 0.0}

    def buffers(self, batch: int) -> _SizedBuffers:
        if batch not in self._sized:
            self._sized[batch] = _SizedBuffers(self.template, self.config, batch, self.device)
        return self._sized[batch]

    def plan(self, episode_ids, tasks, seed: int) -> PlannedBatch:
        """The scripted plans of episodes `episode_ids` (tasks `tasks`, one each) of `seed`."""
        ids, tasks = np.asarray(episode_ids, np.int64), np.asarray(tasks, np.int64)
        plans = [plan_episode(self.template, self.config, int(seed), int(i), int(t), self.geometry)
                 for i, t in zip(ids, tasks, strict=True)]
        return PlannedBatch(plans, ids, tasks, int(seed))

    def launch(self, batch: PlannedBatch) -> None:
        if self._pending is not None:
            raise RuntimeError("collect the launched batch before launching another")
        start = time.perf_counter()
        # CUDA's current context is per thread and a graph launch (wp.capture_launch) uses the calling thread's:
        # make this device's current, so that a batch may be launched from any thread (a caller's launch thread).
        wp.get_device(self.device).make_current()
        plans = batch.plans
        buf = self.buffers(len(plans))
        solver, t_frames = buf.solver, self.config.episode_frames
        reset_to_plans(solver, plans)
        record = buf.device_records[buf.turn % len(buf.device_records)]
        host = buf.host_records[buf.turn % len(buf.host_records)]
        buf.turn += 1
        self._record_episodes(solver, plans, record)
        checked = time.perf_counter()
        buf.checker.launch(record, t_frames, solver.candidate_overflow)
        self.seconds["check"] += time.perf_counter() - checked
        if host is not record:
            wp.copy(host, record)  # device -> pinned host: asynchronous
        self._pending = (buf, host, batch)
        self.seconds["launch"] += checked - start

    def _record_episodes(self, solver: ClothSolver, plans: list, record: wp.array) -> None:
        """Step the reset solver through the plans' actions, every frame into `record` (B * T * N, episode-major)."""
        b, n, t_frames, dev = len(plans), self.template.num_vertices, self.config.episode_frames, self.device
        actions_tb = episode_actions(plans, dev)
        for t in range(t_frames):
            if t > 0:
                solver.set_action(actions_tb, offset=(t - 1) * b)
                solver.step()
            wp.launch(record_frame, dim=b * n, device=dev, inputs=[solver.x, t, t_frames, n], outputs=[record])

    def collect(self) -> EpisodeBatch:
        if self._pending is None:
            raise RuntimeError("no batch was launched")
        buf, host, batch = self._pending
        self._pending = None
        plans = batch.plans
        start = time.perf_counter()
        wp.synchronize_device(self.device)
        extremes = buf.checker.extremes()
        self.seconds["wait"] += time.perf_counter() - start
        reasons = reject_reasons(extremes, self.config)
        b, n, t_frames = len(plans), self.template.num_vertices, self.config.episode_frames
        return EpisodeBatch(
            positions=host.numpy().reshape(b, t_frames, n, 3),  # (B, T, N, 3) view of the host buffer
            actions=np.stack([pl.actions for pl in plans]), grasp_mask=np.stack([pl.grasp_mask for pl in plans]),
            task=batch.tasks, episode_id=batch.episode_ids, valid=np.array([r == "" for r in reasons]),
            reject_reason=reasons, seed=batch.seed)

    def run(self, episode_ids, tasks, seed: int) -> EpisodeBatch:
        """Plan, simulate and check one batch (waits for it)."""
        self.launch(self.plan(episode_ids, tasks, seed))
        return self.collect()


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

    chunks = np.array_split(np.arange(len(ids)), min(threads, len(ids)))

    def run(rows: np.ndarray) -> EpisodeBatch:
        out = EpisodeRunner(template, config, device).run(ids[rows], task_arr[rows], int(seed))
        out.positions = out.positions.copy()  # owned, not a view of the runner's buffer
        return out

    if len(chunks) == 1:
        return run(chunks[0])
    # Warp's CPU launches release the GIL, so each thread's solver runs on its own core. On the CPU an episode is
    # bit-identical whatever batch it runs in, so the split does not change the result. The kernels are loaded here
    # first so that no two threads compile or load a module at once.
    for module in (tethers, serial, validity, sys.modules[__name__]):  # what the CPU's serial schedule launches
        wp.load_module(module, device="cpu")
    with ThreadPoolExecutor(len(chunks)) as pool:
        parts = list(pool.map(run, chunks))
    return EpisodeBatch.concat(parts)
