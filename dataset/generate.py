"""`generate`: simulate scripted episodes into complete, self-describing zarr shards (resumable, crash-safe).

Rejected simulations (the simulator's validity flag) are never written. A rejected slot is retried with a fresh
episode id (see dataset.raw.EpisodePlan) up to `max_attempts` times, so the dataset reaches the requested count
unless a slot fails every attempt; such slots are the shortfall, recorded (with every rejected id and its reason)
in the shard's attributes, the manifest summary and the returned summary.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import numbers
import os
import queue as queue_lib
import shutil
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dataset.config import positive_int, validate_generation
from dataset.io import read_json, write_json_atomic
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
from dataset.shards import (
    Episodes,
    package_versions,
    remove_stale_temps,
    store_bytes,
    temp_path,
    write_episode_group,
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
    shard_attrs: dict = field(default_factory=dict)


@dataclass
class _ShardBuffer:
    """Outcomes of one shard's slots while they are being simulated."""

    index: int
    slots: range
    accepted: dict = field(default_factory=dict)      # slot -> (positions, actions, grasp_mask, task, episode_id)
    rejected: list = field(default_factory=list)      # {"slot", "episode_id", "reason"}
    shortfall: list = field(default_factory=list)     # slots that failed every attempt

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

def generate(out_dir: Path, episodes: int, seed: int = 0, device: str = "cpu", batch: int = 64, workers: int = 1,
             tasks=None, shard_size: int = 256, shard_index: int = 0, num_shards: int = 1, sim_config=None,
             template=None, progress: bool = True, max_attempts: int = 3) -> dict:
    """Simulate episode slots 0..episodes-1 (this job's shards) into `out_dir`; skip shards already complete.

    Returns {written, rejected, shortfall, skipped, bytes, shards_written, seconds, episodes_per_s, out_dir}.
    """
    from clothsim.config import SimConfig
    from clothsim.template import grid_template

    tasks = validate_generation(episodes, batch, shard_size, workers, max_attempts, tasks)
    positive_int("num_shards", num_shards)
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if isinstance(shard_index, bool) or not isinstance(shard_index, int) or not 0 <= shard_index < num_shards:
        raise ValueError(f"shard_index must be in 0..{num_shards - 1}, got {shard_index!r}")
    if workers > 1 and not str(device).startswith("cpu"):
        raise ValueError(f"workers > 1 runs CPU processes; on {device} raise --batch instead")
    sim_config = SimConfig() if sim_config is None else sim_config
    sim_config.validate()
    if sim_config.episode_frames < WINDOW_FRAMES:
        raise ValueError(f"episodes of {sim_config.episode_frames} frames are shorter than one K+H = {WINDOW_FRAMES} "
                         f"window; raise sim.episode_frames")
    template = grid_template() if template is None else template

    out_dir = Path(out_dir)
    params = generation_params(episodes, seed, tasks, shard_size, max_attempts, sim_config, template)
    key = generation_key(params)
    _prepare_out_dir(out_dir, params, key, template)
    raw = RawDataset(out_dir)
    plan = raw.plan

    mine = plan.shards_of_job(shard_index, num_shards)
    done = [k for k in mine if raw.shard_path(k).exists()]
    for k in done:  # a present shard was renamed into place complete; verify it is really ours and intact
        raw.open_shard(k)
    todo = [k for k in mine if k not in done]
    for k in todo:
        remove_stale_temps(raw.shards_dir, shard_name(k))

    job = _Job(out_dir=str(out_dir), seed=int(seed), template=template, sim_config=sim_config, device=str(device),
               batch=int(batch), plan=plan,
               shard_attrs={"kind": SHARD_KIND, "generation_key": key, "seed": int(seed), "tasks": list(tasks),
                            "sim_config": params["sim_config"], "template_hash": params["template_hash"],
                            "versions": package_versions()})
    summary = {"written": 0, "rejected": 0, "shortfall": 0, "skipped": sum(len(plan.shard_slots(k)) for k in done),
               "bytes": 0, "shards_written": 0}
    log = _JsonlLog(out_dir / "generate.jsonl")
    log.write(event="start", shard_index=shard_index, num_shards=num_shards, todo_shards=len(todo),
              device=str(device), batch=batch, workers=workers, params=params)
    total_slots = sum(len(plan.shard_slots(k)) for k in todo)
    t0 = time.perf_counter()

    def on_shard(result: dict) -> None:
        for name in ("written", "rejected", "shortfall", "bytes"):
            summary[name] += result[name]
        summary["shards_written"] += 1
        log.write(event="shard", **result)

    with episode_progress(f"generate {out_dir.name}", total_slots, enabled=progress) as advance:
        if workers == 1 or len(todo) <= 1:
            for result in _simulate_shards(job, todo, advance):
                on_shard(result)
        else:
            _run_workers(job, todo, workers, advance, on_shard)

    seconds = time.perf_counter() - t0
    summary.update(seconds=seconds, episodes_per_s=(summary["written"] + summary["shortfall"]) / max(seconds, 1e-9),
                   out_dir=str(out_dir))
    log.write(event="end", **summary)
    refresh_manifest_summary(out_dir)
    return summary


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

def _simulate_shards(job: _Job, shards: list[int], advance: Callable[[int], None]):
    """Simulate the slots of `shards` in batches of `job.batch` (batches may span shards, to keep a GPU full);
    yield each shard's write result as soon as all its slots are resolved."""
    from clothsim.simulate import simulate

    plan = job.plan
    buffers = {k: _ShardBuffer(k, plan.shard_slots(k)) for k in shards}
    pending: deque[tuple[int, int]] = deque((slot, 0) for k in shards for slot in plan.shard_slots(k))
    while pending:
        take = [pending.popleft() for _ in range(min(job.batch, len(pending)))]
        ids = np.array([plan.episode_id(slot, attempt) for slot, attempt in take], dtype=np.int64)
        tasks = np.array([plan.task_of(slot) for slot, _ in take], dtype=np.int64)
        out = simulate(ids, job.seed, job.template, config=job.sim_config, device=job.device, tasks=tasks)
        retry, resolved = [], 0
        for j, (slot, attempt) in enumerate(take):
            buf = buffers[slot // plan.shard_size]
            if bool(out.valid[j]):
                buf.accepted[slot] = (out.positions[j], out.actions[j], out.grasp_mask[j], int(out.task[j]),
                                      int(out.episode_id[j]))
                resolved += 1
                continue
            buf.rejected.append({"slot": slot, "episode_id": int(ids[j]), "reason": out.reject_reason[j] or "invalid"})
            if attempt + 1 < plan.max_attempts:
                retry.append((slot, attempt + 1))
            else:
                buf.shortfall.append(slot)
                resolved += 1
        pending.extendleft(reversed(retry))  # retries first, so their shard completes early
        advance(resolved)
        for k in [k for k, b in buffers.items() if b.done]:
            yield _write_shard(job, buffers.pop(k))


def _write_shard(job: _Job, buf: _ShardBuffer) -> dict:
    t, n = int(job.sim_config.episode_frames), int(job.template.num_vertices)
    slots = sorted(buf.accepted)
    rows = [buf.accepted[s] for s in slots]
    episodes = Episodes(
        positions=np.stack([r[0] for r in rows]).astype(np.float32) if rows else np.zeros((0, t, n, 3), np.float32),
        actions=np.stack([r[1] for r in rows]).astype(np.float32) if rows else np.zeros((0, t - 1, 3), np.float32),
        grasp_mask=np.stack([r[2] for r in rows]).astype(bool) if rows else np.zeros((0, n), bool),
        task=np.array([r[3] for r in rows], dtype=np.int64),
        episode_id=np.array([r[4] for r in rows], dtype=np.int64),
    )
    path = Path(job.out_dir) / SHARDS_DIR / shard_name(buf.index)
    attrs = {**job.shard_attrs, "shard": buf.index, "slot_range": [buf.slots.start, buf.slots.stop],
             "num_episodes": len(episodes), "rejected": buf.rejected, "shortfall_slots": sorted(buf.shortfall)}
    write_episode_group(path, episodes, attrs)
    return {"shard": buf.index, "written": len(episodes), "rejected": len(buf.rejected),
            "shortfall": len(buf.shortfall), "bytes": store_bytes(path)}


# ------------------------------------------------------------------------------------------------
#                                      Worker processes (CPU)
# ------------------------------------------------------------------------------------------------

_progress_queue = None


def _init_worker(progress_queue) -> None:
    global _progress_queue
    _progress_queue = progress_queue


def _worker_shard(job: _Job, shard: int) -> dict:
    results = list(_simulate_shards(job, [shard], _progress_queue.put))
    return results[0]


def _run_workers(job: _Job, shards: list[int], workers: int, advance, on_shard) -> None:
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
                    on_shard(fut.result())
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
