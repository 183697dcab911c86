"""Shard writes in processes of their own, the shard's positions handed over in shared memory.

Why: zarr 3 runs every chunk write of every thread on its one event-loop thread, ~1.7 ms of Python and numpy per
episode (results/bench-data.md), so writer threads do not add up (1, 2 and 4 threads all wrote ~445 episodes/s on
the 2-core VM), and they hold the interpreter the simulation loop plans and sorts in. A writer process has its own
interpreter; the shard's positions (~187 MB for 256 episodes of the 40 x 40 cloth) are allocated in shared memory
from the start, so the hand-over copies nothing (pickled through a pipe they made writing slower, not faster).

    SharedPositions   a (E, T, N, 3) float32 array in a named shared-memory block, owned by the generating process
    SharedPositionsPool  the blocks of a run, reused from shard to shard
    write_shared      the writer process's entry: attach, write the shard (dataset.shards, atomic), detach
    start_writer      every writer process's initializer: dies with its parent (Linux), leaves the blocks alone

The parent unlinks the blocks at the end of the run; if the parent is killed, its resource tracker unlinks what
is left and the writers die with it (a shard being written stays an invisible temporary, as with threads).
"""

from __future__ import annotations

import signal
import sys
import time
from multiprocessing import resource_tracker, shared_memory
from pathlib import Path

import numpy as np

from clothsim.episodes import Episodes
from dataset.raw import SHARDS_DIR, shard_name
from dataset.shards import store_bytes, write_episode_group


class SharedPositions:
    """Positions of one shard in shared memory: `array` is the (E, T, N, 3) float32 view the parent fills."""

    def __init__(self, shape: tuple[int, int, int]) -> None:
        self.shape = (*shape, 3)
        size = int(np.prod(self.shape)) * 4
        self.block = shared_memory.SharedMemory(create=True, size=max(size, 1))
        self.array = np.ndarray(self.shape, np.float32, buffer=self.block.buf)  # new pages read as zeros

    @property
    def name(self) -> str:
        return self.block.name

    def release(self) -> None:
        """Close and unlink the block (at the end of the run: `SharedPositionsPool.close`)."""
        if self.block is None:
            return
        self.array = None  # the view must go before the block's buffer can close
        self.block.close()
        self.block.unlink()
        self.block = None


class SharedPositionsPool:
    """Blocks reused from shard to shard: a fresh block's pages are faulted in (and zeroed) on first touch (on the
    2-core VM sorting 1,024 episodes into fresh blocks took 2.3 s, into heap buffers 0.2-0.7 s). A block goes back to
    the pool once its write returned (the writer has closed its mapping by then); rows a shard does not accept are
    never read, so a reused block needs no clearing."""

    def __init__(self) -> None:
        self.free: list[SharedPositions] = []
        self.all: list[SharedPositions] = []

    def take(self, shape: tuple[int, int, int]) -> SharedPositions:
        for k, block in enumerate(self.free):
            if block.shape[:3] == tuple(shape):
                return self.free.pop(k)
        block = SharedPositions(shape)
        self.all.append(block)
        return block

    def give(self, block: SharedPositions) -> None:
        self.free.append(block)

    def close(self) -> None:
        """Unlink every block (the end of the run, or its failure)."""
        for block in self.all:
            block.release()
        self.free, self.all = [], []


def start_writer() -> None:
    """Initializer of each writer process: be killed with the parent (a writer left running after a kill -9 could
    publish a shard while a rerun writes it), and never register the parent's blocks with a resource tracker (on
    Python < 3.13 attaching registers them, and the tracker shared with the parent would lose the parent's
    registration when the writer unregisters, or unlink blocks still in use)."""
    if sys.platform.startswith("linux"):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    register = resource_tracker.register

    def register_all_but_blocks(name, rtype):
        if rtype != "shared_memory":
            register(name, rtype)

    resource_tracker.register = register_all_but_blocks


def write_shared(out_dir: str, index: int, block_name: str | None, shape: tuple, small: dict | None,
                 rows: list[int] | None, attrs: dict) -> dict:
    """Write shard `index` of `out_dir` from the (E, T, N, 3) positions in block `block_name` (rows: the accepted
    rows in order, None for all) and the small arrays `small` (actions, grasp_mask, task, episode_id of every row);
    block None: a shard of no episodes (every slot rejected). {written, bytes, seconds}."""
    start = time.perf_counter()
    block = None if block_name is None else shared_memory.SharedMemory(name=block_name)
    episodes = None
    try:
        if block is None:
            episodes = Episodes.allocate(0, shape[1], shape[2])
        else:
            episodes = Episodes(positions=np.ndarray(shape, np.float32, buffer=block.buf), **small)
        if rows is not None and block is not None:
            episodes = episodes.select(np.asarray(rows, np.int64))  # a copy in this process
        return write_shard(out_dir, index, episodes, attrs, start)
    finally:
        episodes = None  # the view into the block
        try:
            if block is not None:
                block.close()
        except BufferError:  # a view still held by a failed write's traceback: unmapped when the process ends
            pass


def write_shard(out_dir: str | Path, index: int, episodes: Episodes, attrs: dict, start: float) -> dict:
    """Write shard `index` of the raw directory `out_dir` (atomic: `write_episode_group`), for a writer thread or
    process: {written, bytes, seconds since `start`}."""
    path = Path(out_dir) / SHARDS_DIR / shard_name(index)
    write_episode_group(path, episodes, attrs)
    return {"written": len(episodes), "bytes": store_bytes(path), "seconds": time.perf_counter() - start}
