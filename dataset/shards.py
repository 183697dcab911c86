"""The on-disk episode store: one zarr v3 group of whole episodes, used for raw shards and split stores alike.

Layout of a group (E episodes of T frames, N vertices):
    positions  (E, T, N, 3) float32   one chunk per episode, so a reader touches only the episodes it needs
    actions    (E, T-1, 3)  float32   actions[e, t] moves the grasped vertices from frame t to t+1
    grasp_mask (E, N)       bool
    task       (E,)         int64
    episode_id (E,)         int64
    attrs: format, format_version, kind, template_hash, seed, sim_config, versions, complete, ...
Every chunk carries a CRC32C, so a corrupted byte fails loudly; every chunk is written (even all-zero ones), so a
missing chunk file is detected as truncation instead of reading back as zeros.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import shutil
from collections.abc import Iterator
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import BloscCodec, Crc32cCodec

from clothsim.episodes import EPISODE_ARRAYS, Episodes, episode_shapes

FORMAT_NAME = "meshpriordit-episodes"
FORMAT_VERSION = 1

_ROWS_PER_CHUNK = 256  # small per-episode arrays: one chunk covers this many episodes


def _compressors() -> list:
    # LZ4 over byte-shuffled float32: one 40 x 40 episode (730 kB) encodes in ~2 ms and decodes in ~0.9 ms on one
    # core for 556 kB, against zstd level 3's ~13 ms / 3 ms for 493 kB (the format until commit 81d1e5e, still read:
    # zarr decodes whatever codec a store's metadata names). At the paper's scale that is ~7 CPU-minutes of
    # compression less per pass over the data for 13 % more disk (17 GB instead of 15 GB).
    return [BloscCodec(cname="lz4", clevel=5, shuffle="shuffle"), Crc32cCodec()]


def package_versions() -> dict[str, str]:
    """Versions of everything that shapes the bytes of a dataset, recorded in every store."""
    versions = {"python": platform.python_version()}
    for pkg in ("meshpriordit", "numpy", "zarr", "warp-lang", "torch"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = "not installed"
    return versions


# ------------------------------------------------------------------------------------------------
#                                      Writing
# ------------------------------------------------------------------------------------------------

def create_episode_group(path: Path, num_episodes: int, num_frames: int, num_vertices: int,
                         attrs: dict[str, Any]) -> zarr.Group:
    """An empty group of the episode schema at `path` (a temporary path: publish it with `publish`)."""
    group = zarr.open_group(store=str(path), mode="w", zarr_format=3)
    rows = max(1, min(_ROWS_PER_CHUNK, num_episodes))
    for name, shape in episode_shapes(num_episodes, num_frames, num_vertices).items():
        chunks = (1, *shape[1:]) if name == "positions" else (rows, *shape[1:])  # positions: one episode per chunk
        create_array(group, name, shape, chunks, EPISODE_ARRAYS[name])
    group.attrs.update({"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "complete": False, **attrs})
    return group


def create_array(group: zarr.Group, name: str, shape: tuple, chunks: tuple, dtype: str) -> zarr.Array:
    chunks = tuple(max(1, c) for c in chunks)
    return group.create_array(name, shape=shape, chunks=chunks, dtype=dtype, compressors=_compressors(),
                              fill_value=0, config={"write_empty_chunks": True})


def writable(array: zarr.Array) -> zarr.Array:
    """`array` told to write every chunk, all-zero ones too. Array config is not stored in metadata, so a reopened
    array must be told again; per array rather than through zarr's global config, which threads would share."""
    return array.with_config({"write_empty_chunks": True})


def write_rows(group: zarr.Group, offset: int, episodes: Episodes) -> None:
    """Write `episodes` into rows [offset, offset + len) of every episode array."""
    end = offset + len(episodes)
    for name, arr in episodes.arrays().items():
        writable(group[name])[offset:end] = arr


def write_episode_group(path: Path, episodes: Episodes, attrs: dict[str, Any]) -> None:
    """Write a whole group atomically: build it beside `path`, mark it complete, then rename it into place."""
    _, t, n, _ = episodes.positions.shape
    tmp = temp_path(path)
    try:
        with naming_the_write(path):
            group = create_episode_group(tmp, len(episodes), t, n, attrs)
            if len(episodes):
                write_rows(group, 0, episodes)
            mark_complete(group)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)  # free what was written
        raise
    publish(tmp, path)


@contextlib.contextmanager
def naming_the_write(path: Path) -> Iterator[None]:
    """Re-raise an OSError that names no file (zarr's chunk writes: no space, a file-size limit) as one naming
    `path`, the store being written."""
    try:
        yield
    except OSError as exc:
        if exc.filename is not None:
            raise
        raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from exc


def mark_complete(group: zarr.Group) -> None:
    group.attrs["complete"] = True


def temp_path(path: Path) -> Path:
    """A private sibling of `path` (same filesystem, so the final rename is atomic)."""
    return path.parent / f".tmp-{path.name}-{os.getpid()}"


def publish(tmp: Path, path: Path) -> None:
    """Atomically rename a finished temporary store into place; refuse to replace an existing one."""
    try:
        os.rename(tmp, path)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if path.exists():
            raise ValueError(f"{path} already exists; another process finished it first") from exc
        raise


def remove_stale_temps(directory: Path, name: str) -> None:
    """Delete temporary stores left by a killed writer of `name`."""
    for stale in directory.glob(f".tmp-{name}-*"):
        shutil.rmtree(stale, ignore_errors=True)


# ------------------------------------------------------------------------------------------------
#                                      Reading and validation
# ------------------------------------------------------------------------------------------------

def read_episodes(group: zarr.Group, rows: slice | None = None) -> Episodes:
    """The episodes at `rows` (default: all) of an open store, decoded into memory."""
    rows = slice(None) if rows is None else rows
    return Episodes(**{name: np.asarray(group[name][rows]) for name in EPISODE_ARRAYS})


def open_episode_group(path: Path, template_hash: str | None = None, kind: str | None = None) -> zarr.Group:
    """Open a finished store read-only, refusing anything that is not one of ours, of this version and template.

    Checks what is cheap (metadata, schema, shapes, every chunk present); chunk contents are verified by their
    CRC32C when they are read.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    if not (path / "zarr.json").is_file():
        raise ValueError(f"{path} is not a zarr v3 store (no zarr.json)")
    try:
        group = zarr.open_group(store=str(path), mode="r", zarr_format=3)
        attrs = dict(group.attrs)
    except Exception as exc:  # zarr raises several types for unreadable metadata
        raise ValueError(f"{path} is not a readable zarr v3 group: {exc}") from exc
    if attrs.get("format") != FORMAT_NAME:
        raise ValueError(f"{path} is not a MeshPriorDiT episode store (format {attrs.get('format')!r})")
    if attrs.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path} has dataset format version {attrs.get('format_version')}, this code reads "
                         f"version {FORMAT_VERSION}; regenerate it")
    if kind is not None and attrs.get("kind") != kind:
        raise ValueError(f"{path} is a {attrs.get('kind')!r} store, expected {kind!r}")
    if not attrs.get("complete", False):
        raise ValueError(f"{path} is incomplete (its writer did not finish)")
    if template_hash is not None and attrs.get("template_hash") != template_hash:
        raise ValueError(f"{path} was written for another template (hash {str(attrs.get('template_hash'))[:12]}, "
                         f"expected {template_hash[:12]})")
    validate_schema(group, path)
    return group


def _arrays(group: zarr.Group, path: Path) -> dict[str, zarr.Array]:
    """Every array of a store, its metadata read once; an unreadable zarr.json is one line naming that file."""
    try:
        return {name: arr for name, arr in group.arrays()}
    except Exception as exc:  # zarr raises several types for unreadable metadata, naming no file
        for meta in sorted(path.glob("*/zarr.json")):
            try:
                json.loads(meta.read_text())
            except ValueError as bad:
                raise ValueError(f"{meta} is unreadable: {bad}") from None
        raise ValueError(f"{path} has unreadable array metadata: {exc}") from None


def validate_schema(group: zarr.Group, path: Path) -> tuple[int, int, int]:
    """Check array names, dtypes, consistent shapes and that no chunk is missing; return (E, T, N)."""
    arrays = _arrays(group, path)
    missing = [name for name in EPISODE_ARRAYS if name not in arrays]
    if missing:
        raise ValueError(f"{path} is missing arrays {missing}")
    for name, dtype in EPISODE_ARRAYS.items():
        if str(arrays[name].dtype) != dtype:
            raise ValueError(f"{path}/{name} has dtype {arrays[name].dtype}, expected {dtype}")
    pos = arrays["positions"].shape
    if len(pos) != 4 or pos[3] != 3:
        raise ValueError(f"{path}/positions has shape {pos}, expected (E, T, N, 3)")
    e, t, n, _ = pos
    for name, shape in episode_shapes(e, t, n).items():
        if tuple(arrays[name].shape) != shape:
            raise ValueError(f"{path}/{name} has shape {tuple(arrays[name].shape)}, expected {shape}")
    for arr in arrays.values():
        if arr.nchunks_initialized != arr.nchunks:
            raise ValueError(f"{path}/{arr.basename} is truncated: {arr.nchunks - arr.nchunks_initialized} of "
                             f"{arr.nchunks} chunks missing")
    return e, t, n


CHECKSUM_ERROR = "checksum do not match"  # zarr's Crc32cCodec message, which names no file


def is_damaged_chunk_error(exc: BaseException) -> bool:
    return isinstance(exc, ValueError) and CHECKSUM_ERROR in str(exc)


@contextlib.contextmanager
def naming_the_store(path: Path) -> Iterator[None]:
    """Re-raise a chunk's checksum failure while reading the store at `path` as one line naming it."""
    try:
        yield
    except ValueError as exc:
        if not is_damaged_chunk_error(exc):
            raise
        raise ValueError(f"{path} is damaged: a chunk fails its checksum (`mpd data check` names each)") from None


VERIFY_ROWS = 32  # episodes decoded at a time by verify_store


def verify_store(path: Path, group: zarr.Group) -> None:
    """Read every chunk of an open store (each CRC32C-checked as it decodes): one ValueError line naming the store
    when one fails. What a re-run checks of data it would otherwise reuse, since damage after the write (a flipped
    bit, a cut-off chunk file) passes every metadata check."""
    with naming_the_store(path):
        try:
            for _, arr in group.arrays():
                for lo in range(0, max(arr.shape[0], 1), VERIFY_ROWS):
                    arr[lo:lo + VERIFY_ROWS]
        except ValueError:
            raise
        except Exception as exc:  # a cut-off chunk: the decompressor's own error type
            raise ValueError(f"{path} is damaged: a chunk does not decode ({type(exc).__name__}: {exc})") from None


def store_bytes(path: Path) -> int:
    """Bytes on disk of a store (all files under it). A store holds a directory per chunk, so this walks with
    os.scandir, statting only the files it lists (~3x faster than Path.rglob at a split's ~30,000 chunks)."""
    total, pending = 0, [os.fspath(path)]
    while pending:
        with os.scandir(pending.pop()) as entries:
            for entry in entries:
                if entry.is_dir(follow_symlinks=False):
                    pending.append(entry.path)
                elif entry.is_file():
                    total += entry.stat().st_size
    return total
