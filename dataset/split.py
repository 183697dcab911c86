"""`split`: trajectory-disjoint, task-balanced train/val/test stores with a window index and train statistics.

Every task's episodes are shuffled (seeded by (seed, task)) and cut by the fractions (val and test rounded half up,
train takes the rest), so no trajectory - and no window - crosses splits and each split holds the tasks in the
proportions of the whole dataset. The raw shards are streamed once, shard by shard: each episode is copied into its
split's store, and train episodes feed the streaming statistics, so memory stays at about one shard per worker.
Shards are read, checked and copied by worker processes, not threads: zarr 3 runs every chunk read and write of a
process through its one event-loop thread (3-4 CPU ms per episode read and written), and the statistics hold the
interpreter between numpy calls, so copying threads queue on one core (the rate of that one thread, whatever the
cores) while processes, each with its own loop and interpreter, scale with the cores.

    SPLITDIR/{train,val,test}.zarr   episode arrays (dataset.shards) + windows (W, 2) int64 = (episode row, start)
    SPLITDIR/template.npz            the raw dataset's template
    SPLITDIR/stats.json              NormStats of the train split
    SPLITDIR/split.json              params, source, episode ids (in store row order), counts per task
"""

from __future__ import annotations

import multiprocessing as mp
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import zarr

from clothsim.episodes import EPISODE_ARRAYS, Episodes, episode_shapes
from clothsim.fileio import read_json, require_free_space, write_json_atomic
from dataset.config import positive_int, validate_fractions
from dataset.progress import episode_progress
from dataset.raw import TEMPLATE, RawDataset
from dataset.shard_processes import start_writer
from dataset.shards import (
    create_array,
    create_episode_group,
    mark_complete,
    naming_the_write,
    package_versions,
    remove_stale_temps,
    store_bytes,
    temp_path,
    writable,
)
from dataset.stats import StatsAccumulator
from dataset.windows import H_FUTURE, K_HIST, window_index

SPLITS = ("train", "val", "test")
SPLIT_KIND = "split"
SPLIT_JSON = "split.json"
STATS_JSON = "stats.json"
_READ_ROWS = 64  # episodes read from a raw shard at a time (by each worker)
_EPISODES_PER_WORKER = 128  # a worker process costs ~1 s to start (interpreter, numpy, zarr): ~copying this many
SMALL_ARRAYS = ("actions", "grasp_mask", "task", "episode_id")  # gathered in memory, written once per store


def split_store(split_dir: Path, name: str) -> Path:
    """Path of one split's store, e.g. split_store(d, "train") -> d/train.zarr."""
    if name not in SPLITS:
        raise ValueError(f"unknown split {name!r}; valid splits: {', '.join(SPLITS)}")
    return Path(split_dir) / f"{name}.zarr"


# ------------------------------------------------------------------------------------------------
#                                      Assignment
# ------------------------------------------------------------------------------------------------

def split_counts(n: int, fractions: tuple[float, float, float]) -> tuple[int, int, int]:
    """(train, val, test) episode counts of one task's n episodes: val/test round half up, train the rest."""
    val = int(np.floor(n * fractions[1] + 0.5))
    test = int(np.floor(n * fractions[2] + 0.5))
    return n - val - test, val, test


def assign_splits(episode_ids: np.ndarray, tasks: np.ndarray, fractions, seed: int) -> np.ndarray:
    """Split index (0 train, 1 val, 2 test) of every episode; a function of (ids, tasks, fractions, seed) only."""
    assignment = np.full(len(episode_ids), -1, dtype=np.int64)
    for task in np.unique(tasks):
        members = np.flatnonzero(tasks == task)
        members = members[np.argsort(episode_ids[members], kind="stable")]  # independent of shard order
        order = np.random.default_rng([int(seed), int(task)]).permutation(len(members))
        n_train, n_val, _ = split_counts(len(members), fractions)
        chosen = members[order]
        assignment[chosen[:n_train]] = 0
        assignment[chosen[n_train:n_train + n_val]] = 1
        assignment[chosen[n_train + n_val:]] = 2
    return assignment


# ------------------------------------------------------------------------------------------------
#                                      split
# ------------------------------------------------------------------------------------------------

def split(raw_dir: Path, out_dir: Path, fractions=(0.8, 0.1, 0.1), stride: int = 2, seed: int = 0,
          progress: bool = True, workers: int | None = None) -> dict:
    """Write SPLITDIR (see module docstring) atomically; an identical finished split is kept (skipped=True). Returns
    split.json's summary with `skipped` and, for a split written now, the `workers` it ran on.

    workers: processes reading and copying raw shards (default `default_workers`, at most one per shard); 1 works
    in this process. The result does not depend on it, byte for byte. The processes are spawned: a script that calls
    `split` must guard its main (`if __name__ == "__main__":`)."""
    fractions = validate_fractions(fractions)
    positive_int("stride", stride)
    if workers is not None:
        positive_int("workers", workers)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    raw = RawDataset(raw_dir)
    raw.require_complete()
    num_frames = int(raw.params["num_frames"])
    if num_frames < K_HIST + H_FUTURE:
        raise ValueError(f"{raw_dir} has episodes of {num_frames} frames; a window needs K+H = {K_HIST + H_FUTURE}")
    params = {"fractions": list(fractions), "stride": int(stride), "seed": int(seed), "K": K_HIST, "H": H_FUTURE,
              "source_generation_key": raw.manifest["generation_key"]}

    out_dir = Path(out_dir)
    existing = _existing_split(out_dir, params)
    if existing is not None:
        return {**existing["summary"], "skipped": True}

    shards = list(range(raw.plan.num_shards))
    workers = default_workers(raw.plan.episodes) if workers is None else workers
    with _Workers(min(workers, len(shards))) as pool:
        # ---- which episode goes where (small arrays only; every shard opened and checked by a worker)
        indexes = list(pool.map(_shard_index, [(str(raw.path), k) for k in shards]))
        all_ids = np.concatenate([ids for ids, _ in indexes])
        all_tasks = np.concatenate([tasks for _, tasks in indexes])
        if len(all_ids) == 0:
            raise ValueError(f"{raw_dir} holds no episodes (every slot was rejected; see its manifest.json)")
        if len(np.unique(all_ids)) != len(all_ids):
            raise ValueError(f"{raw_dir} holds duplicate episode ids; run `mpd data check {raw_dir}`")
        assignment = assign_splits(all_ids, all_tasks, fractions, seed)
        counts = np.bincount(assignment, minlength=3)
        for name, count in zip(SPLITS, counts, strict=True):
            if count == 0:
                raise ValueError(f"fractions {fractions} leave the {name} split empty with {len(all_ids)} episodes")

        # ---- write every split store into a private temporary directory, then rename it into place
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temps(out_dir.parent, out_dir.name)  # left by a killed run
        # the split stores hold the same episodes as the raw shards
        require_free_space(out_dir, sum(store_bytes(raw.shard_path(k)) for k in shards), f"the split of {raw.path}")
        tmp = temp_path(out_dir)
        tmp.mkdir()
        try:
            sizes = [len(ids) for ids, _ in indexes]
            with naming_the_write(out_dir):
                summary = _write_splits(raw, tmp, shards, sizes, assignment, all_ids, all_tasks, counts,
                                        num_frames, params, progress, pool)
            if out_dir.exists():
                out_dir.rmdir()  # _existing_split allowed only an empty directory
            os.rename(tmp, out_dir)
        finally:
            pool.stop()  # no worker writes into tmp any more
            shutil.rmtree(tmp, ignore_errors=True)
    return {**summary, "skipped": False, "workers": workers}


def default_workers(num_episodes: int) -> int:
    """Worker processes of a split of `num_episodes` when none are asked for: one per core, but at most one per
    _EPISODES_PER_WORKER episodes (a process costs its start-up)."""
    return min(os.cpu_count() or 1, max(1, num_episodes // _EPISODES_PER_WORKER))


def _existing_split(out_dir: Path, params: dict) -> dict | None:
    """The finished split at out_dir if it has these params; None if out_dir is free; else refuse."""
    if not out_dir.exists():
        return None
    if not out_dir.is_dir():
        raise ValueError(f"{out_dir} exists and is not a directory")
    if (out_dir / SPLIT_JSON).is_file():
        existing = read_json(out_dir / SPLIT_JSON, "split description")
        if existing.get("params") != params:
            old = existing.get("params", {})
            diff = sorted(k for k in set(old) | set(params) if old.get(k) != params.get(k))
            raise ValueError(f"{out_dir} holds a split made with different parameters ({', '.join(diff)}); "
                             f"use another --out")
        return existing
    if any(out_dir.iterdir()):
        raise ValueError(f"{out_dir} is not empty and is not a split directory (no {SPLIT_JSON}); choose another --out")
    return None


def _write_splits(raw: RawDataset, tmp: Path, shards: list[int], sizes: list[int], assignment: np.ndarray,
                  all_ids: np.ndarray, all_tasks: np.ndarray, counts: np.ndarray, num_frames: int, params: dict,
                  progress: bool, pool: _Workers) -> dict:
    num_vertices = int(raw.params["num_vertices"])
    attrs = {"kind": SPLIT_KIND, "template_hash": raw.template_hash, "seed": raw.params["seed"],
             "sim_config": raw.params["sim_config"], "split_params": params, "versions": package_versions()}
    groups = {name: create_episode_group(tmp / f"{name}.zarr", int(counts[i]), num_frames, num_vertices,
                                         {**attrs, "split": name, "num_episodes": int(counts[i])})
              for i, name in enumerate(SPLITS)}
    # Store rows follow raw order, so each shard's episodes of a split fill one row range known in advance: the
    # shards are processed in parallel, each writing its own positions chunks (one per episode). The small arrays,
    # whose chunks span many episodes, are gathered here and written once; the train statistics of each shard are
    # merged in shard order, so the result does not depend on which worker finished first, or on how many there are.
    starts = np.concatenate([[0], np.cumsum(sizes)])
    per_shard = np.stack([np.bincount(assignment[starts[j]:starts[j + 1]], minlength=3) for j in range(len(shards))])
    offsets = np.concatenate([np.zeros((1, 3), np.int64), np.cumsum(per_shard, axis=0)])  # (shards + 1, 3)
    small = {name: {field: np.empty(shape, EPISODE_ARRAYS[field])
                    for field, shape in episode_shapes(int(counts[i]), num_frames, num_vertices).items()
                    if field in SMALL_ARRAYS}
             for i, name in enumerate(SPLITS)}
    stats = StatsAccumulator()
    jobs = [(str(raw.path), k, str(tmp), assignment[starts[j]:starts[j + 1]], offsets[j]) for j, k in enumerate(shards)]
    with episode_progress(f"split {raw.path.name}", len(all_ids), enabled=progress) as advance:
        for j, (parts, shard_stats) in enumerate(pool.map(_copy_shard, jobs)):
            advance(sizes[j])
            stats.merge(shard_stats)
            for i, name in enumerate(SPLITS):
                rows = slice(int(offsets[j, i]), int(offsets[j + 1, i]))
                for field, values in parts[name].items():
                    small[name][field][rows] = values
    for name in SPLITS:
        for field, values in small[name].items():
            writable(groups[name][field])[:] = values

    summary: dict = {"episodes": int(len(all_ids))}
    split_ids = {}
    for i, name in enumerate(SPLITS):
        windows = window_index(int(counts[i]), num_frames, params["stride"])
        arr = create_array(groups[name], "windows", windows.shape, (min(len(windows), 1 << 16), 2), "int64")
        arr[:] = windows
        groups[name].attrs["num_windows"] = len(windows)
        mark_complete(groups[name])
        ids = all_ids[assignment == i]  # raw order == store row order
        split_ids[name] = ids.tolist()
        summary[name] = int(counts[i])
        summary[f"{name}_windows"] = len(windows)
        summary[f"{name}_tasks"] = np.bincount(all_tasks[assignment == i], minlength=3).tolist()
    norm = stats.result()
    norm.save(tmp / STATS_JSON)
    shutil.copy2(raw.path / TEMPLATE, tmp / TEMPLATE)
    summary["bytes"] = sum(store_bytes(tmp / f"{name}.zarr") for name in SPLITS)
    write_json_atomic(tmp / SPLIT_JSON, {"params": params, "template_hash": raw.template_hash,
                                         "source": str(raw.path.resolve()),
                                         "summary": summary, "episode_ids": split_ids,
                                         "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                                         "versions": package_versions()})
    return summary


class _Workers:
    """Where split's per-shard functions run: in this process (one worker) or in that many spawned processes
    (never forked: zarr's event-loop thread would not survive a fork), each dying with this one (`start_writer`),
    so a killed split leaves only its temporary directory behind. `map` yields results in job order."""

    def __init__(self, workers: int) -> None:
        self.pool = None if workers == 1 else ProcessPoolExecutor(
            max_workers=workers, mp_context=mp.get_context("spawn"), initializer=start_writer)

    def __enter__(self) -> _Workers:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def map(self, fn, jobs: list[tuple]):
        if self.pool is None:
            return (fn(*job) for job in jobs)
        futures = [self.pool.submit(fn, *job) for job in jobs]
        return (future.result() for future in futures)

    def stop(self) -> None:
        """Wait for the running jobs, cancel the queued ones (after a failure: they are not started)."""
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)


def _shard_index(raw_dir: str, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(episode_id, task) of raw shard k, opened and checked (`RawDataset.open_shard`)."""
    shard = RawDataset(Path(raw_dir)).open_shard(k)
    return np.asarray(shard["episode_id"][:]), np.asarray(shard["task"][:])


def _copy_shard(raw_dir: str, k: int, tmp: str, where: np.ndarray,
                offsets: np.ndarray) -> tuple[dict, StatsAccumulator]:
    """Copy raw shard k's episodes of split i into rows offsets[i]... of its store under `tmp` (positions written
    here, chunk by chunk; the small arrays returned: {split: {array: values}}), checking them, with the statistics of
    its train episodes. The shard's small arrays are read once (each is one chunk of many episodes), its positions
    _READ_ROWS episodes at a time."""
    raw = RawDataset(Path(raw_dir))
    shard = raw.open_shard(k)
    num = shard["episode_id"].shape[0]
    stats = StatsAccumulator()
    small: dict[str, dict[str, list]] = {name: {field: [] for field in SMALL_ARRAYS} for name in SPLITS}
    filled = [int(o) for o in offsets]
    positions = {name: writable(zarr.open_group(str(split_store(Path(tmp), name)), mode="r+")["positions"])
                 for name in SPLITS}

    def read(fields, rows: slice) -> dict[str, np.ndarray]:
        try:
            return {field: np.asarray(shard[field][rows]) for field in fields}
        except Exception as exc:  # CRC / codec failures come as several exception types
            raise ValueError(f"{raw.shard_path(k)} is corrupted (episodes {rows.start}..{rows.stop - 1}): "
                             f"{str(exc).splitlines()[0]}; run `mpd data check`") from exc

    shard_small = read(SMALL_ARRAYS, slice(0, num))
    for lo in range(0, num, _READ_ROWS):
        hi = min(lo + _READ_ROWS, num)
        block = Episodes(**read(("positions",), slice(lo, hi)),
                         **{field: values[lo:hi] for field, values in shard_small.items()})
        for i, name in enumerate(SPLITS):
            rows = np.flatnonzero(where[lo:hi] == i)
            if len(rows) == 0:
                continue
            part = block.select(rows)
            if not all(np.isfinite(a).all() for a in (part.positions, part.actions)):
                raise ValueError(f"{raw.shard_path(k)} holds non-finite values; run `mpd data check`")
            positions[name][filled[i]:filled[i] + len(part)] = part.positions
            filled[i] += len(part)
            for field in SMALL_ARRAYS:
                small[name][field].append(getattr(part, field))
            if name == "train":
                stats.update(part)
    return {name: {field: np.concatenate(v) for field, v in arrays.items() if v}
            for name, arrays in small.items()}, stats
