"""`generate`: simulate scripted episodes into complete, self-describing zarr shards (resumable, crash-safe).

Rejected simulations (the simulator's validity flag) are never written. A rejected slot is retried with a fresh
episode id (see dataset.raw.EpisodePlan) up to `max_attempts` times, so the dataset reaches the requested count
unless a slot fails every attempt; such slots are the shortfall, recorded (with every rejected id and its reason)
in the shard's attributes, the manifest summary and the returned summary.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import multiprocessing as mp
import numbers
import os
import queue as queue_lib
import shutil
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, ThreadPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clothsim.episodes import Episodes
from clothsim.fileio import format_bytes, read_json, require_free_space, write_json_atomic
from dataset.config import positive_int, validate_generation
from dataset.progress import episode_progress
from dataset.raw import (
    MANIFEST,
    RAW_FORMAT,
    RAW_FORMAT_VERSION,
    SHARD_KIND,
    SHARDS_DIR,
    TEMPLATE,
    EpisodePlan,
    RawDataset,
    shard_name,
)
from dataset.shard_processes import (
    SharedPositions,
    SharedPositionsPool,
    start_writer,
    write_shard,
    write_shared,
)
from dataset.shards import (
    package_versions,
    remove_stale_temps,
    temp_path,
    verify_store,
)
from dataset.windows import WINDOW_FRAMES

# ------------------------------------------------------------------------------------------------
#                                      One job's description
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Job:
    """Everything a (possibly separate) process needs to simulate and write shards."""

    out_dir: str
    seed: int
    template: Any  # clothsim.template.Template
    sim_config: Any  # clothsim.config.SimConfig
    device: str
    batch: int
    plan: EpisodePlan
    writers: int = 1
    writer_processes: bool = False  # writers are processes (dataset.shard_processes), not threads
    shard_attrs: dict = field(default_factory=dict)


class _ShardBuffer:
    """One shard's slots while they are simulated: each accepted episode is copied into its slot's row of arrays
    allocated for the whole shard (so the batch's host buffer can be reused and the write needs no stacking)."""

    def __init__(self, index: int, slots: range, num_frames: int, num_vertices: int,
                 shared: SharedPositionsPool | None = None) -> None:
        self.index, self.slots = index, slots
        self.shape = (len(slots), num_frames, num_vertices)
        self.shared = shared  # where the positions come from for a writer process (None: the heap)
        self.shared_positions: SharedPositions | None = None
        self.episodes: Episodes | None = None  # allocated at the first accepted episode
        self.accepted: list[int] = []  # slots
        self.rejected: list[dict] = []  # {"slot", "episode_id", "reason"}
        self.shortfall: list[int] = []  # slots that failed every attempt

    def accept(self, slot: int, out, j: int) -> None:
        """Copy episode j of the simulator's batch `out` into `slot`'s row."""
        if self.episodes is None:
            self.episodes = Episodes.allocate(*self.shape)
            if self.shared is not None:
                self.shared_positions = self.shared.take(self.shape)
                self.episodes.positions = self.shared_positions.array
        row = slot - self.slots.start
        e = self.episodes
        e.positions[row], e.actions[row], e.grasp_mask[row] = out.positions[j], out.actions[j], out.grasp_mask[j]
        e.task[row], e.episode_id[row] = out.task[j], out.episode_id[j]
        self.accepted.append(slot)

    def written(self) -> Episodes:
        """The accepted episodes in slot order (the shard's rows)."""
        if self.episodes is None:
            return Episodes.allocate(0, *self.shape[1:])
        rows = self.rows()
        return self.episodes if rows is None else self.episodes.select(rows)

    def rows(self) -> np.ndarray | None:
        """The accepted rows in slot order, None when every slot was accepted."""
        if len(self.accepted) == len(self.slots):
            return None
        return np.sort(np.asarray(self.accepted, np.int64)) - self.slots.start

    def release(self) -> None:
        """Give the shared-memory positions back to their pool (once written, or when the shard is abandoned)."""
        if self.shared_positions is not None:
            self.episodes = None
            self.shared.give(self.shared_positions)
            self.shared_positions = None

    @property
    def done(self) -> bool:
        return len(self.accepted) + len(self.shortfall) == len(self.slots)


def generation_params(episodes: int, seed: int, tasks: tuple[int, ...], shard_size: int, max_attempts: int,
                      sim_config, template) -> dict:
    """What determines the dataset's content (not batch, workers, device or job split)."""
    params = {"episodes": int(episodes), "seed": int(seed), "tasks": list(tasks), "shard_size": int(shard_size),
            "max_attempts": int(max_attempts), "sim_config": asdict(sim_config),
            "num_frames": int(sim_config.episode_frames), "num_vertices": int(template.num_vertices),
            "template_hash": template.template_hash()}
    return json.loads(json.dumps(params))  # JSON-normal form (tuples -> lists), as it is stored


def generation_key(params: dict) -> str:
    return hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()


# ------------------------------------------------------------------------------------------------
#                                      generate
# ------------------------------------------------------------------------------------------------

def generate(out_dir: Path, episodes: int, seed: int = 0, device: str = "cpu", batch: int | None = None,
             workers: int = 1, tasks=None, shard_size: int = 256, shard_index: int = 0, num_shards: int = 1,
             sim_config=None, template=None, progress: bool = True, max_attempts: int = 3, writers: int | None = None,
             writer_processes: bool | None = None) -> dict:
    """Simulate episode slots 0..episodes-1 (this job's shards) into `out_dir`; skip shards already complete.

    batch: episodes simulated together (default: `default_batch(device)`, 64 on the CPU and 2,048 on a GPU).
    writers: threads writing finished shards beside the simulation (default: min(4, cores) in one process, 1 per
    worker process); writer_processes: processes instead, the shards' positions in shared memory
    (`dataset.shard_processes`; default on a GPU with 2 or more writers, where the threads' zarr writes hold the
    interpreter the simulation loop runs in; threads where /dev/shm has too little room). Like batch and workers,
    neither changes the data. Writer and worker processes are spawned: a script that calls `generate` must guard its
    entry point (`if __name__ == "__main__":`), as multiprocessing requires.
    Returns {written, rejected, shortfall, skipped, bytes, shards_written, seconds, episodes_per_s, out_dir,
    writers, stages} (stages: seconds per generation stage, see _Stages).
    """
    from clothsim.config import SimConfig
    from clothsim.template import grid_template

    batch = default_batch(device) if batch is None else batch
    tasks = validate_generation(episodes, batch, shard_size, workers, max_attempts, tasks)
    positive_int("num_shards", num_shards)
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if isinstance(shard_index, bool) or not isinstance(shard_index, int) or not 0 <= shard_index < num_shards:
        raise ValueError(f"shard_index must be in 0..{num_shards - 1}, got {shard_index!r}")
    if workers > 1 and not str(device).startswith("cpu"):
        raise ValueError(f"workers > 1 runs CPU processes; on {device} raise --batch instead")
    writers = (1 if workers > 1 else min(4, os.cpu_count() or 1)) if writers is None else positive_int("writers",
                                                                                                       writers)
    if writer_processes is None:
        writer_processes = writers > 1 and workers == 1 and not str(device).startswith("cpu")
    elif not isinstance(writer_processes, bool):
        raise ValueError(f"writer_processes must be true or false, got {writer_processes!r}")
    sim_config = SimConfig() if sim_config is None else sim_config
    sim_config.validate()
    if sim_config.episode_frames < WINDOW_FRAMES:
        raise ValueError(f"episodes of {sim_config.episode_frames} frames are shorter than one K+H = {WINDOW_FRAMES} "
                         f"window; raise sim.episode_frames")
    template = grid_template() if template is None else template

    out_dir = Path(out_dir)
    check_generation_fits(out_dir, episodes, batch, workers, sim_config, template)
    params = generation_params(episodes, seed, tasks, shard_size, max_attempts, sim_config, template)
    key = generation_key(params)
    created = not (out_dir / MANIFEST).exists()
    _prepare_out_dir(out_dir, params, key, template)
    try:
        return _generate_into(out_dir, key, params, tasks, seed, device, batch, workers, writers, writer_processes,
                              shard_index, num_shards, sim_config, template, progress)
    except BaseException:
        # A run that finished no shard leaves no manifest for `split` to wait on (a finished one is kept: resumable).
        if created and not any(p.name.startswith("shard-") for p in (out_dir / SHARDS_DIR).iterdir()):
            shutil.rmtree(out_dir, ignore_errors=True)
        raise


def _generate_into(out_dir: Path, key: str, params: dict, tasks, seed: int, device: str, batch: int, workers: int,
                   writers: int, writer_processes: bool, shard_index: int, num_shards: int, sim_config, template,
                   progress: bool) -> dict:
    """`generate`'s simulation into the prepared `out_dir`."""
    raw = RawDataset(out_dir)
    plan = raw.plan

    mine = plan.shards_of_job(shard_index, num_shards)
    done = [k for k in mine if raw.shard_path(k).exists()]
    damaged = []
    for k in done:  # a present shard was renamed into place complete; verify it is really ours and intact
        try:
            verify_store(raw.shard_path(k), raw.open_shard(k))
        except ValueError as exc:
            if "damaged" not in str(exc):  # another run's or another version's shard: never ours to replace
                raise
            damaged.append((k, str(exc)))
    for k, _ in damaged:  # damaged since it was written: simulated again, the same episodes bit for bit
        shutil.rmtree(raw.shard_path(k))
    done = [k for k in done if k not in dict(damaged)]
    todo = [k for k in mine if k not in done]
    for k in todo:
        remove_stale_temps(raw.shards_dir, shard_name(k))

    writer_note = ""
    if writer_processes:
        writer_processes, writer_note = _shared_memory_fits(batch, plan.shard_size, writers, sim_config, template)
    job = _Job(out_dir=str(out_dir), seed=int(seed), template=template, sim_config=sim_config, device=str(device),
               batch=int(batch), plan=plan, writers=writers, writer_processes=writer_processes,
               shard_attrs={"kind": SHARD_KIND, "generation_key": key, "seed": int(seed), "tasks": list(tasks),
                            "sim_config": params["sim_config"], "template_hash": params["template_hash"],
                            "versions": package_versions()})
    summary = {"written": 0, "rejected": 0, "shortfall": 0, "skipped": sum(len(plan.shard_slots(k)) for k in done),
               "bytes": 0, "shards_written": 0, "damaged_redone": [shard_name(k) for k, _ in damaged]}
    log = _JsonlLog(out_dir / "generate.jsonl")
    for k, reason in damaged:
        log.write(event="damaged", shard=k, reason=reason)
    log.write(event="start", shard_index=shard_index, num_shards=num_shards, todo_shards=len(todo),
              device=str(device), batch=batch, workers=workers, writers=writers, writer_processes=writer_processes,
              **({"writer_note": writer_note} if writer_note else {}), params=params)
    total_slots = sum(len(plan.shard_slots(k)) for k in todo)
    t0 = time.perf_counter()

    def on_shard(result: dict) -> None:
        for name in ("written", "rejected", "shortfall", "bytes"):
            summary[name] += result[name]
        summary["shards_written"] += 1
        log.write(event="shard", **result)

    stages = _Stages()
    with episode_progress(f"generate {out_dir.name}", total_slots, enabled=progress) as advance:
        if workers == 1 or len(todo) <= 1:
            for result in _simulate_shards(job, todo, advance, stages):
                on_shard(result)
        else:
            _run_workers(job, todo, workers, advance, on_shard, stages)

    seconds = time.perf_counter() - t0
    summary.update(seconds=seconds, episodes_per_s=(summary["written"] + summary["shortfall"]) / max(seconds, 1e-9),
                   out_dir=str(out_dir), writers=writers, writer_processes=writer_processes, stages=stages.seconds)
    log.write(event="end", **summary)
    refresh_manifest_summary(out_dir)
    return summary


MEMORY_PER_BATCH_EPISODE = 4  # an episode in flight is held about this many times (simulator, sort, shard buffers)


def check_generation_fits(out_dir: Path, episodes: int, batch: int, workers: int, sim_config, template) -> None:
    """Refuse, before anything is simulated or written, a data set larger than the free disk under `out_dir`
    (counted as uncompressed float32 positions, less what its shards already hold) or batches larger than the
    free memory, saying what would fit."""
    per_episode = int(sim_config.episode_frames) * int(template.num_vertices) * 3 * 4
    shape = f"{sim_config.episode_frames} frames x {template.num_vertices} vertices"
    held = sum(f.stat().st_size for f in (out_dir / SHARDS_DIR).rglob("*") if f.is_file()) \
        if (out_dir / SHARDS_DIR).is_dir() else 0
    require_free_space(out_dir, episodes * per_episode - held, f"a data set of {episodes:,} episodes of {shape}",
                       lambda free: f"about {(free + held) // per_episode:,} episodes fit")
    available = _available_memory()
    in_flight = MEMORY_PER_BATCH_EPISODE * per_episode * min(batch, episodes) * max(1, workers)
    if available is not None and in_flight > available:
        fits = available // (MEMORY_PER_BATCH_EPISODE * per_episode * max(1, workers))
        raise ValueError(f"a batch of {min(batch, episodes):,} episodes of {shape} x {max(1, workers)} worker(s) "
                         f"needs about {format_bytes(in_flight)} of memory but {format_bytes(available)} is "
                         f"available: "
                         f"--batch {max(1, fits):,} fits")


def _available_memory() -> int | None:
    """MemAvailable from /proc/meminfo in bytes (None where there is none)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def default_batch(device: str) -> int:
    """Episodes per launch when none is asked for: on a GPU 2,048 (31,034 episodes in 53 s on an H100 at d2feb0a;
    the simulator gains ~8 % more at 4,096, but two batches or more keep the next one's launch beside this one's
    sort and writes), on the CPU 64 (its serial schedule steps each episode in one thread)."""
    return 64 if str(device).startswith("cpu") else 2048


def _shared_memory_fits(batch: int, shard_size: int, writers: int, sim_config, template) -> tuple[bool, str]:
    """Whether /dev/shm holds twice the shards' positions that can be in memory at once (those queued for the
    writers and those being filled), with a note saying why not; a container's 64 MB /dev/shm does not."""
    shm = Path("/dev/shm")
    per_shard = shard_size * int(sim_config.episode_frames) * int(template.num_vertices) * 12
    in_memory = _max_queued(batch, shard_size, writers) + _shards_per_batch(batch, shard_size)
    need = 2 * in_memory * per_shard
    if not shm.is_dir():
        return False, "no /dev/shm: writer threads"
    free = shutil.disk_usage(shm).free
    if free < need:
        return False, (f"/dev/shm has {free / 2**20:,.0f} MiB free, writer processes need ~{need / 2**20:,.0f}: "
                       "writer threads")
    return True, ""


def _shards_per_batch(batch: int, shard_size: int) -> int:
    """Shards one batch may touch at most (it may start inside one)."""
    return -(-batch // shard_size) + 1


def _max_queued(batch: int, shard_size: int, writers: int) -> int:
    """Finished shards waiting for (or in) a write at most: two per writer, or two batches' worth."""
    return max(2 * writers, 2 * _shards_per_batch(batch, shard_size))


# ------------------------------------------------------------------------------------------------
#                                      Output directory and manifest
# ------------------------------------------------------------------------------------------------

def _prepare_out_dir(out_dir: Path, params: dict, key: str, template) -> None:
    """Create the raw directory, or check that an existing one was made with these exact parameters."""
    manifest_path = out_dir / MANIFEST
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"{out_dir} exists and is not a directory")
    if manifest_path.exists():
        existing = read_json(manifest_path, "raw dataset manifest")
        if existing.get("generation_key") != key:
            old = existing.get("params", {})
            diff = sorted(k for k in set(old) | set(params) if old.get(k) != params.get(k))
            raise ValueError(f"{out_dir} holds a dataset generated with different parameters ({', '.join(diff)}); "
                             f"use another --out or the original parameters")
        return
    if out_dir.exists() and any(out_dir.iterdir()):
        raise ValueError(f"{out_dir} is not empty and is not a raw dataset directory (no {MANIFEST}); "
                         f"choose another --out")
    # Build the skeleton (template, manifest, shards/) beside out_dir and rename it into place, so a kill here
    # never leaves a half-made directory that a rerun would refuse.
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(out_dir.parent, out_dir.name)
    tmp = temp_path(out_dir)
    (tmp / SHARDS_DIR).mkdir(parents=True)
    template.to_npz(tmp / TEMPLATE)
    write_json_atomic(tmp / MANIFEST, {
        "format": RAW_FORMAT, "format_version": RAW_FORMAT_VERSION, "generation_key": key, "params": params,
        "num_shards_total": EpisodePlan(params["episodes"], params["shard_size"], tuple(params["tasks"]),
                                        params["max_attempts"]).num_shards,
        "versions": package_versions(), "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    })
    try:
        os.rename(tmp, out_dir)  # POSIX: replaces out_dir only if it is an empty directory
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
        if not manifest_path.is_file():
            raise
        _prepare_out_dir(out_dir, params, key, template)  # a parallel job made it first: check it instead


def refresh_manifest_summary(out_dir: Path) -> dict:
    """Rebuild the manifest's summary (complete shards, episodes, rejected ids + reasons, shortfall) from the
    shards' own attributes, which are authoritative (parallel jobs each refresh it; shards never disagree)."""
    raw = RawDataset(out_dir)
    summary = {"shards_complete": 0, "episodes_written": 0, "rejected": [], "shortfall_slots": []}
    for k in raw.present_shards():
        attrs = dict(raw.open_shard(k).attrs)
        summary["shards_complete"] += 1
        summary["episodes_written"] += int(attrs["num_episodes"])
        summary["rejected"] += attrs["rejected"]
        summary["shortfall_slots"] += attrs["shortfall_slots"]
    summary["complete"] = summary["shards_complete"] == raw.plan.num_shards
    manifest = dict(raw.manifest)
    manifest["summary"] = summary
    write_json_atomic(out_dir / MANIFEST, manifest)
    return summary


class _JsonlLog:
    """Append-only JSON-lines event log (one write per line, so parallel jobs interleave whole lines)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def write(self, **event) -> None:
        event = {"time": time.time(), **event}
        with open(self.path, "a") as f:
            f.write(json.dumps(event, default=str) + "\n")


# ------------------------------------------------------------------------------------------------
#                                      Simulation loop (one process)
# ------------------------------------------------------------------------------------------------

STAGES = ("plan", "launch", "check", "wait", "sort", "write", "write_wait")  # generation stages (see _Stages)


class _Stages:
    """Seconds spent per generation stage. plan: scripting the episodes (host); launch: reset and the control steps, on
    the launch thread beside plan and sort (on a GPU the host blocks in it about as long as the device works once
    the driver's queue is full; on the CPU it is the simulation itself); check: launching the validity check (on the
    CPU, the check itself); wait: blocked until the device finished (simulation, validity check, copy to the host);
    sort: copying accepted episodes into their shards; write: shard writes (compression, checksums, files; summed
    over the writer threads, which run beside the rest); write_wait: the simulation loop blocked on the writers (too
    many shards queued, or the last ones at the end)."""

    def __init__(self) -> None:
        self.seconds = dict.fromkeys(STAGES, 0.0)

    @contextmanager
    def timed(self, stage: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] += time.perf_counter() - start

    def add(self, other: dict) -> None:
        for stage, sec in other.items():
            self.seconds[stage] += sec


def _simulate_shards(job: _Job, shards: list[int], advance: Callable[[int], None], stages: _Stages):
    """Simulate the slots of `shards` in batches of `job.batch` (batches may span shards, to keep a GPU full);
    yield each shard's write result once it is written. Batch k+1 is launched on a thread of its own while this
    one sorts batch k into its shards and plans batch k+2 (a CUDA graph launch blocks the host for about as long as
    the device works once the driver's queue is full, and releases the GIL meanwhile, as a CPU launch does); finished
    shards are written by `job.writers` threads beside both. A rejected slot's retry joins the batch planned after
    its sort (its outcome depends only on (seed, slot, attempt), never on the batch). Warp is only ever called by
    one thread at a time: the launch thread is joined before the next `collect`."""
    sim = importlib.import_module("clothsim.simulate")  # looked up at run time (tests swap its EpisodeRunner)

    plan, t, n = job.plan, int(job.sim_config.episode_frames), int(job.template.num_vertices)
    runner = sim.EpisodeRunner(job.template, job.sim_config, job.device)
    pool = SharedPositionsPool() if job.writer_processes else None
    buffers = {k: _ShardBuffer(k, plan.shard_slots(k), t, n, shared=pool) for k in shards}
    pending: deque[tuple[int, int]] = deque((slot, 0) for k in shards for slot in plan.shard_slots(k))
    writer = _ShardWriters(job, max_queued=_max_queued(job.batch, plan.shard_size, job.writers), stages=stages)

    def next_batch():
        if not pending:
            return None
        take = [pending.popleft() for _ in range(min(job.batch, len(pending)))]
        with stages.timed("plan"):
            planned = runner.plan([plan.episode_id(slot, attempt) for slot, attempt in take],
                                  [plan.task_of(slot) for slot, _ in take], job.seed)
        return take, planned

    launcher = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sim-launch")
    try:
        yield from _run_batches(job, runner, buffers, pending, next_batch, writer, launcher, advance, stages)
    finally:
        for buf in buffers.values():  # shards never handed to a writer (a failure mid-run)
            buf.release()
        if pool is not None:
            pool.close()  # after the writers' shutdown (`_run_batches` leaves their context first)
    stages.add(runner.seconds)


def _run_batches(job: _Job, runner, buffers: dict, pending: deque, next_batch, writer, launcher, advance,
                 stages: _Stages):
    """`_simulate_shards`' loop: launch, collect, sort, hand finished shards to the writers."""
    plan = job.plan
    with writer, launcher:
        current = next_batch()  # (slots with their attempt, PlannedBatch)
        if current is not None:
            runner.launch(current[1])
        upcoming = next_batch()
        while current is not None:
            out = runner.collect()
            launched = None if upcoming is None else launcher.submit(runner.launch, upcoming[1])
            with stages.timed("sort"):  # while `upcoming` launches and runs
                retry, resolved = _sort_outcomes(plan, buffers, current[0], out)
            pending.extendleft(reversed(retry))  # retries first, so their shard completes early
            advance(resolved)
            for k in [k for k, b in buffers.items() if b.done]:
                writer.submit(buffers.pop(k))
            yield from writer.finished()
            following = next_batch()  # planned while `upcoming` launches and runs
            if launched is not None:
                launched.result()  # re-raises a failed launch
            elif following is not None:  # `current` was the last batch: its retries go next
                runner.launch(following[1])
                upcoming, following = following, next_batch()
            current, upcoming = upcoming, following
        yield from writer.drain()


def _sort_outcomes(plan: EpisodePlan, buffers: dict, take: list[tuple[int, int]], out) -> tuple[list, int]:
    """Copy a collected batch's accepted episodes into their shards, record its rejections; return the retries
    [(slot, attempt)] and how many slots were resolved (accepted, or rejected on their last attempt)."""
    retry, resolved = [], 0
    for j, (slot, attempt) in enumerate(take):
        buf = buffers[slot // plan.shard_size]
        if bool(out.valid[j]):
            buf.accept(slot, out, j)
            resolved += 1
            continue
        buf.rejected.append({"slot": slot, "episode_id": int(out.episode_id[j]),
                             "reason": out.reject_reason[j] or "invalid"})
        if attempt + 1 < plan.max_attempts:
            retry.append((slot, attempt + 1))
        else:
            buf.shortfall.append(slot)
            resolved += 1
    return retry, resolved


class _ShardWriters:
    """Writes finished shards on `job.writers` threads, or processes (`job.writer_processes`), while simulation goes
    on, at most `max_queued` at a time (each holds its shard's episodes in memory). Every write is atomic on its own;
    on an error in the simulation loop the shards already handed over are still written."""

    def __init__(self, job: _Job, max_queued: int, stages: _Stages) -> None:
        self.job, self.max_queued, self.stages = job, max_queued, stages
        if job.writer_processes:
            self.pool = ProcessPoolExecutor(max_workers=job.writers, mp_context=mp.get_context("spawn"),
                                            initializer=start_writer)
        else:
            self.pool = ThreadPoolExecutor(max_workers=job.writers, thread_name_prefix="shard-writer")
        self.futures: deque = deque()  # (future, shard buffer), in submission order
        self.results: list[dict] = []  # collected, not yet handed out

    def __enter__(self) -> _ShardWriters:
        return self

    def __exit__(self, *exc) -> None:
        self.pool.shutdown(wait=True)
        for _, buf in self.futures:  # written (or failed) but never collected: an error elsewhere
            buf.release()

    def submit(self, buf: _ShardBuffer) -> None:
        with self.stages.timed("write_wait"):
            while len(self.futures) >= self.max_queued:
                self._collect_oldest()
        if self.job.writer_processes:
            e, rows = buf.episodes, buf.rows()
            small = None if e is None else {name: arr for name, arr in e.arrays().items() if name != "positions"}
            block = None if buf.shared_positions is None else buf.shared_positions.name
            future = self.pool.submit(write_shared, self.job.out_dir, buf.index, block, (*buf.shape, 3), small,
                                      None if rows is None else rows.tolist(), _shard_attrs(self.job, buf))
        else:
            future = self.pool.submit(_write_shard, self.job, buf)
        self.futures.append((future, buf))

    def finished(self) -> list[dict]:
        """Results of the writes finished so far, oldest first (does not wait)."""
        while self.futures and self.futures[0][0].done():
            self._collect_oldest()
        results, self.results = self.results, []
        return results

    def drain(self) -> list[dict]:
        """Wait for every write; their results."""
        with self.stages.timed("write_wait"):
            while self.futures:
                self._collect_oldest()
        return self.finished()

    def _collect_oldest(self) -> None:
        future, buf = self.futures.popleft()
        try:
            result = future.result()  # re-raises a failed write
        finally:
            buf.release()
        self.stages.seconds["write"] += result["seconds"]
        self.results.append(_shard_result(buf, result))


def _shard_attrs(job: _Job, buf: _ShardBuffer) -> dict:
    return {**job.shard_attrs, "shard": buf.index, "slot_range": [buf.slots.start, buf.slots.stop],
            "num_episodes": len(buf.accepted), "rejected": buf.rejected, "shortfall_slots": sorted(buf.shortfall)}


def _shard_result(buf: _ShardBuffer, written: dict) -> dict:
    return {"shard": buf.index, "written": written["written"], "rejected": len(buf.rejected),
            "shortfall": len(buf.shortfall), "bytes": written["bytes"]}


def _write_shard(job: _Job, buf: _ShardBuffer) -> dict:
    """A writer thread's write: {written, bytes, seconds}."""
    start = time.perf_counter()
    return write_shard(job.out_dir, buf.index, buf.written(), _shard_attrs(job, buf), start)


# ------------------------------------------------------------------------------------------------
#                                      Worker processes (CPU)
# ------------------------------------------------------------------------------------------------

_progress_queue = None


def _init_worker(progress_queue) -> None:
    global _progress_queue
    _progress_queue = progress_queue


def _worker_shard(job: _Job, shard: int) -> tuple[dict, dict]:
    stages = _Stages()
    results = list(_simulate_shards(job, [shard], _progress_queue.put, stages))
    return results[0], stages.seconds


def _run_workers(job: _Job, shards: list[int], workers: int, advance, on_shard, stages: _Stages) -> None:
    """One spawned process per worker; each takes whole shards (dynamic load balancing), reports per batch."""
    ctx = mp.get_context("spawn")  # never fork a process that holds warp/zarr/torch threads
    progress_queue = ctx.Queue()
    with ProcessPoolExecutor(max_workers=min(workers, len(shards)), mp_context=ctx, initializer=_init_worker,
                             initargs=(progress_queue,)) as pool:
        futures = {pool.submit(_worker_shard, job, k) for k in shards}
        try:
            while futures:
                finished, futures = wait(futures, timeout=0.2, return_when=FIRST_COMPLETED)
                _drain(progress_queue, advance)
                for fut in finished:
                    result, seconds = fut.result()
                    stages.add(seconds)
                    on_shard(result)
        except BaseException:  # a failed worker or Ctrl-C: finish nothing new (finished shards stay valid)
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        _drain(progress_queue, advance)


def _drain(progress_queue, advance) -> None:
    while True:
        try:
            advance(progress_queue.get_nowait())
        except queue_lib.Empty:
            return
