"""A damaged chunk in a split store becomes one error line naming the store, the array and the episode.

zarr's crc32c codec raises `ValueError("Stored and computed checksum do not match ...")`, which names no file, and
the failed read leaves its sibling chunk reads pending on zarr's event loop (asyncio reports each, "Task was destroyed
but it is pending!", at exit). `naming_damaged_chunks(store)` wraps a read: it finds the first chunk that fails to
decode (the error path only; reads chunk by chunk along the episode axis, which also lets those pending reads
finish) and raises a ValueError that says where.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

from dataset.shards import is_damaged_chunk_error


@contextlib.contextmanager
def naming_damaged_chunks(store: str | Path) -> Iterator[None]:
    """Re-raise a checksum failure while reading `store` as a ValueError naming the array and episode."""
    try:
        yield
    except ValueError as exc:
        if not is_damaged_chunk_error(exc):
            raise
        raise ValueError(damaged_chunk_message(Path(store))) from None


def damaged_chunk_message(store: Path) -> str:
    where = find_damaged_chunk(store)
    if where is None:
        return f"{store} failed a checksum while it was read, but every chunk decodes now; read it again"
    array, row = where
    episode = _episode_id(store, row) if array != "episode_id" else None
    which = f"episode row {row}" + (f" (episode id {episode})" if episode is not None else "")
    return (f"{store} is damaged: array {array!r}, {which}, fails its checksum; remove {store.parent} and split "
            f"again (`mpd split` or `mpd run`)")


def find_damaged_chunk(store: Path) -> tuple[str, int] | None:
    """(array name, first row of the first chunk that fails to decode), small arrays first; None if all decode."""
    import zarr

    group = zarr.open_group(store=str(store), mode="r", zarr_format=3)
    arrays = sorted((group[name] for name in group.array_keys()), key=lambda a: (a.nbytes, a.basename))
    for array in arrays:
        if array.ndim == 0:
            continue
        step = int(array.chunks[0])
        for lo in range(0, int(array.shape[0]), step):
            try:
                array[lo:lo + step]
            except ValueError as exc:
                if is_damaged_chunk_error(exc):
                    return array.basename, lo
                raise
    return None


def _episode_id(store: Path, row: int) -> int | None:
    import zarr

    try:
        return int(zarr.open_group(store=str(store), mode="r", zarr_format=3)["episode_id"][row])
    except (KeyError, ValueError, IndexError):
        return None
