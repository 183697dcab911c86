"""Loaders over a split store: K+H windows for training, whole episodes for rollouts.

`WindowDataset(mode="memory")` holds the whole split as tensors on `device` and gathers a batch of windows with
one index_select (no Python loop) - what GPU training uses. `mode="stream"` reads each window from zarr on demand
(inside DataLoader workers; each worker opens its own store lazily) for splits that do not fit. Both return the
same windows, bit for bit.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch
import zarr

from clothsim.fileio import read_json
from dataset.shards import open_episode_group
from dataset.split import SPLIT_JSON, SPLIT_KIND, STATS_JSON
from dataset.stats import NormStats
from dataset.windows import H_FUTURE, K_HIST, WINDOW_FRAMES

MODES = ("memory", "stream")
_LOAD_ROWS = 64  # episodes decoded and copied to the device at a time in memory mode, by each of
_LOAD_THREADS = min(16, os.cpu_count() or 1)  # these threads


def open_split_store(split_path: Path) -> zarr.Group:
    """Open one split store (e.g. SPLITDIR/train.zarr), checking it against its directory's split.json."""
    split_path = Path(split_path)
    if split_path.is_dir() and (split_path / SPLIT_JSON).is_file():
        raise ValueError(f"{split_path} is a split directory; pass one store, e.g. {split_path / 'train.zarr'}")
    group = open_episode_group(split_path, kind=SPLIT_KIND)
    if "windows" not in set(group.array_keys()):
        raise ValueError(f"{split_path} has no window index")
    meta = split_path.parent / SPLIT_JSON
    if meta.is_file() and read_json(meta, "split description").get("template_hash") != group.attrs["template_hash"]:
        raise ValueError(f"{split_path} was written for another template than {meta}")
    return group


def load_split_template(split_dir: Path):
    """The template stored beside the split stores, checked against split.json's hash."""
    from clothsim.template import Template

    split_dir = Path(split_dir)
    meta = read_json(split_dir / SPLIT_JSON, "split description")
    template = Template.from_npz(split_dir / "template.npz")
    if template.template_hash() != meta["template_hash"]:
        raise ValueError(f"{split_dir / 'template.npz'} does not match the split's template hash")
    return template


def load_stats(split_dir: Path) -> NormStats:
    return NormStats.load(Path(split_dir) / STATS_JSON)


# ------------------------------------------------------------------------------------------------
#                                      Windows
# ------------------------------------------------------------------------------------------------

class WindowDataset(torch.utils.data.Dataset):
    """Windows (hist (K,N,3), future (H,N,3), actions (H,3), grasp_mask (N,), task, episode, start) of a split."""

    def __init__(self, split_path: Path, mode: str = "memory", device: str | torch.device = "cpu") -> None:
        if mode not in MODES:
            raise ValueError(f"unknown loader mode {mode!r}; valid modes: {', '.join(MODES)}")
        self.split_path = Path(split_path)
        self.mode = mode
        self.device = torch.device(device)
        group = open_split_store(self.split_path)
        self.num_frames = int(group["positions"].shape[1])
        self.num_vertices = int(group["positions"].shape[2])
        # Small per-episode arrays stay in host memory in both modes; positions are the bulk.
        self._windows = np.asarray(group["windows"][:])      # (W, 2) int64
        self._actions = np.asarray(group["actions"][:])      # (E, T-1, 3)
        self._grasp = np.asarray(group["grasp_mask"][:])     # (E, N)
        self._task = np.asarray(group["task"][:])            # (E,)
        self._episode = np.asarray(group["episode_id"][:])   # (E,)
        self._group: zarr.Group | None = None
        self._group_pid: int | None = None
        self._positions_array: zarr.Array | None = None
        self._cached_row: int | None = None
        self._cached_positions: np.ndarray | None = None
        if mode == "memory":
            self._to_device(group)

    def _to_device(self, group: zarr.Group) -> None:
        dev = self.device
        stored = group["positions"]  # one lookup: each re-reads the array's metadata
        e, t, n, _ = stored.shape
        positions = torch.empty((e, t, n, 3), dtype=torch.float32, device=dev)  # (E, T, N, 3)

        def load(lo: int) -> None:  # decompression and the copy release the GIL: blocks load in parallel
            positions[lo:lo + _LOAD_ROWS] = torch.from_numpy(np.asarray(stored[lo:lo + _LOAD_ROWS]))

        # Block by block (at most `_LOAD_THREADS` blocks in host memory at once, never a second full copy).
        with ThreadPoolExecutor(max_workers=_LOAD_THREADS, thread_name_prefix="load") as pool:
            list(pool.map(load, range(0, e, _LOAD_ROWS)))
        self.positions = positions.view(e * t, n, 3)                               # (E*T, N, 3) frames
        self.actions = torch.from_numpy(self._actions).to(dev).reshape(-1, 3)      # (E*(T-1), 3)
        self.grasp_mask = torch.from_numpy(self._grasp).to(dev)                    # (E, N)
        self.task = torch.from_numpy(self._task).to(dev)                           # (E,)
        self.episode = torch.from_numpy(self._episode).to(dev)                     # (E,)
        self.window_rows = torch.from_numpy(self._windows[:, 0].copy()).to(dev)    # (W,) episode row
        self.window_starts = torch.from_numpy(self._windows[:, 1].copy()).to(dev)  # (W,) start frame
        self._frame_offsets = torch.arange(WINDOW_FRAMES, device=dev)              # (K+H,)
        self._action_offsets = torch.arange(K_HIST - 1, K_HIST - 1 + H_FUTURE, device=dev)  # (H,)

    def __len__(self) -> int:
        return len(self._windows)

    # ---- memory mode: vectorized gather -------------------------------------------------------

    def get_batch(self, indices: torch.Tensor) -> dict[str, torch.Tensor]:
        """Windows `indices` (B,) gathered on the dataset's device; every tensor has a leading B."""
        if self.mode != "memory":
            raise ValueError("get_batch needs mode='memory'; in stream mode use a DataLoader")
        idx = torch.as_tensor(indices, device=self.device).reshape(-1)
        rows = self.window_rows.index_select(0, idx)                             # (B,)
        starts = self.window_starts.index_select(0, idx)                         # (B,)
        b, n = len(idx), self.num_vertices
        frames = (rows * self.num_frames + starts)[:, None] + self._frame_offsets  # (B, K+H) flat frame ids
        # Two gathers rather than one sliced clip, so hist and future come out contiguous.
        hist = self._frames(frames[:, :K_HIST].reshape(-1)).view(b, K_HIST, n, 3)
        future = self._frames(frames[:, K_HIST:].reshape(-1)).view(b, H_FUTURE, n, 3)
        steps = (rows * (self.num_frames - 1) + starts)[:, None] + self._action_offsets  # (B, H)
        return {
            "hist": hist,                                                        # (B, K, N, 3)
            "future": future,                                                    # (B, H, N, 3)
            "actions": self.actions.index_select(0, steps.reshape(-1)).view(b, H_FUTURE, 3),
            "grasp_mask": self.grasp_mask.index_select(0, rows),                 # (B, N)
            "task": self.task.index_select(0, rows),                             # (B,)
            "episode": self.episode.index_select(0, rows),                       # (B,)
            "start": starts,                                                     # (B,)
        }

    def _frames(self, frame_ids: torch.Tensor) -> torch.Tensor:
        """positions[frame_ids] (F, N, 3): on the CPU through numpy's take (~4x torch's index_select there, measured
        on 40 x 40 frames), on a GPU by index_select."""
        if self.device.type == "cpu":
            return torch.from_numpy(np.take(self.positions.numpy(), frame_ids.numpy(), axis=0))
        return self.positions.index_select(0, frame_ids)

    def grouped_order(self, generator: torch.Generator | None = None) -> torch.Tensor:
        """A random order of all windows that keeps each episode's windows together (episodes shuffled, windows
        shuffled within each), so stream mode decodes an episode once per epoch instead of once per window.
        Use as a DataLoader sampler: DataLoader(ds, batch_size, sampler=ds.grouped_order(g).tolist()).  # (W,)"""
        rows = torch.from_numpy(self._windows[:, 0])                                   # (W,)
        num_episodes = int(rows.max()) + 1 if len(rows) else 0
        rank = torch.empty(num_episodes, dtype=torch.float64)
        rank[torch.randperm(num_episodes, generator=generator)] = torch.arange(num_episodes, dtype=torch.float64)
        key = rank[rows] + torch.rand(len(rows), generator=generator, dtype=torch.float64)  # episode, then random
        return torch.argsort(key)

    # ---- either mode: one window --------------------------------------------------------------

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        if not -len(self) <= int(i) < len(self):
            raise IndexError(f"window {i} out of range for {len(self)} windows")
        if self.mode == "memory":
            batch = self.get_batch(torch.tensor([int(i) % len(self)], device=self.device))
            return {k: v[0] for k, v in batch.items()}
        row, start = (int(v) for v in self._windows[int(i)])
        clip = self._episode_positions(row)[start:start + WINDOW_FRAMES]          # (K+H, N, 3)
        t = start + K_HIST - 1
        return {
            "hist": torch.from_numpy(np.ascontiguousarray(clip[:K_HIST])),
            "future": torch.from_numpy(np.ascontiguousarray(clip[K_HIST:])),
            "actions": torch.from_numpy(np.ascontiguousarray(self._actions[row, t:t + H_FUTURE])),
            "grasp_mask": torch.from_numpy(self._grasp[row].copy()),
            "task": torch.tensor(int(self._task[row])),
            "episode": torch.tensor(int(self._episode[row])),
            "start": torch.tensor(start),
        }

    def _episode_positions(self, row: int) -> np.ndarray:
        """One episode's frames from zarr (its single chunk), cached so consecutive windows of it are free."""
        if self._group is None or self._group_pid != os.getpid():  # first use in this (worker) process
            self._group = zarr.open_group(store=str(self.split_path), mode="r", zarr_format=3)
            self._positions_array = self._group["positions"]  # opened once: each lookup re-reads its metadata
            self._group_pid = os.getpid()
            self._cached_row = None
        if self._cached_row != row:
            self._cached_positions = np.asarray(self._positions_array[row])  # (T, N, 3)
            self._cached_row = row
        return self._cached_positions

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state.update(_group=None, _positions_array=None, _group_pid=None, _cached_row=None, _cached_positions=None)
        return state


# ------------------------------------------------------------------------------------------------
#                                      Episodes
# ------------------------------------------------------------------------------------------------

class EpisodeDataset(torch.utils.data.Dataset):
    """Whole episodes of a split (for autoregressive rollouts): positions (T,N,3), actions (T-1,3), ..."""

    def __init__(self, split_path: Path) -> None:
        self.split_path = Path(split_path)
        self._group = open_split_store(self.split_path)
        self.episode_ids = np.asarray(self._group["episode_id"][:])
        self.tasks = np.asarray(self._group["task"][:], dtype=np.int64)       # (E,) task id of every row
        self._row_of = {int(e): r for r, e in enumerate(self.episode_ids)}

    def __len__(self) -> int:
        return len(self.episode_ids)

    def row_of(self, episode_id: int) -> int:
        """Store row of an episode id; ValueError if the split does not hold it."""
        if int(episode_id) not in self._row_of:
            raise ValueError(f"episode {episode_id} is not in {self.split_path} ({len(self)} episodes, ids "
                             f"{int(self.episode_ids.min())}..{int(self.episode_ids.max())})")
        return self._row_of[int(episode_id)]

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        if not 0 <= int(i) < len(self):
            raise IndexError(f"episode row {i} out of range for {len(self)} episodes")
        g, i = self._group, int(i)
        return {
            "positions": torch.from_numpy(np.asarray(g["positions"][i])),    # (T, N, 3)
            "actions": torch.from_numpy(np.asarray(g["actions"][i])),        # (T-1, 3)
            "grasp_mask": torch.from_numpy(np.asarray(g["grasp_mask"][i])),  # (N,)
            "task": torch.tensor(int(self.tasks[i])),
            "episode": torch.tensor(int(self.episode_ids[i])),
        }

    def as_tensors(self, device: str | torch.device = "cpu", rows=None) -> dict[str, torch.Tensor]:
        """All episodes (or `rows`) batched: positions (E,T,N,3), actions (E,T-1,3), grasp_mask (E,N), ..."""
        g = self._group
        sel = slice(None) if rows is None else np.asarray(rows, dtype=np.int64)
        out = {
            "positions": np.asarray(g["positions"][:])[sel] if rows is None else
            np.stack([np.asarray(g["positions"][int(r)]) for r in sel]),
            "actions": np.asarray(g["actions"][:])[sel],
            "grasp_mask": np.asarray(g["grasp_mask"][:])[sel],
            "task": self.tasks[sel],
            "episode": self.episode_ids[sel],
        }
        return {k: torch.from_numpy(np.ascontiguousarray(v)).to(device) for k, v in out.items()}

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_group"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._group = zarr.open_group(store=str(self.split_path), mode="r", zarr_format=3)
