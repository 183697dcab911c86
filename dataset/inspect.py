"""`info` (counts, shapes, sizes) and `check` (every fault, as a list) for raw and split directories."""

from __future__ import annotations

import hashlib
import io
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from clothsim.fileio import read_json
from dataset.raw import MANIFEST, TEMPLATE, RawDataset
from dataset.shards import naming_the_store, store_bytes
from dataset.split import SPLIT_JSON, SPLITS, STATS_JSON, split_store
from dataset.stats import NormStats
from dataset.windows import WINDOW_FRAMES, window_index

_CHECK_ROWS = 32  # episodes read at a time while checking


def _kind(path: Path) -> str:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    if (path / MANIFEST).is_file():
        return "raw"
    if (path / SPLIT_JSON).is_file():
        return "split"
    raise ValueError(f"{path} is neither a raw dataset ({MANIFEST}) nor a split directory ({SPLIT_JSON})")


# ------------------------------------------------------------------------------------------------
#                                      fingerprint
# ------------------------------------------------------------------------------------------------

FINGERPRINT_ARRAYS = ("episode_id", "task", "grasp_mask", "actions", "positions")


def fingerprint(split_dir: Path) -> str:
    """BLAKE2b of every split store's episode arrays, in split and row order (the decoded values, so it does not
    depend on compression settings): two data sets with this hash hold the same episodes, bit for bit."""
    from dataset.loader import open_split_store

    return _content_digest([(name, split_store(Path(split_dir), name), open_split_store)
                            for name in SPLITS])


def raw_fingerprint(raw: RawDataset) -> str:
    """`fingerprint` of a raw directory's present shards, in shard order."""
    return _content_digest([(f"shard {k}", raw.shard_path(k), lambda _, k=k: raw.open_shard(k))
                            for k in raw.present_shards()])


def _content_digest(stores) -> str:
    """BLAKE2b of the episode arrays of each (label, path, open(path)) store, in order."""
    digest = hashlib.blake2b(digest_size=16)
    for label, path, open_store in stores:
        with naming_the_store(path):
            g = open_store(path)
            num = g["positions"].shape[0]
            for array in FINGERPRINT_ARRAYS:
                stored = g[array]
                digest.update(f"{label}/{array}{tuple(stored.shape)}{stored.dtype}".encode())
                for lo in range(0, num, _CHECK_ROWS):
                    digest.update(np.ascontiguousarray(stored[lo:lo + _CHECK_ROWS]).tobytes())
    return digest.hexdigest()


# ------------------------------------------------------------------------------------------------
#                                      info
# ------------------------------------------------------------------------------------------------

def info(path: Path) -> str:
    """A human summary: episodes per split and task, windows, array shapes and bytes on disk."""
    from clothsim.tasks import TASK_NAMES

    path = Path(path)
    kind = _kind(path)
    table = Table(title=f"{kind} dataset {path}")
    task_cols = [f"task {i}" for i in range(len(TASK_NAMES))]
    for col in ("store", "episodes", *task_cols, "windows", "episode shape", "MB"):
        table.add_column(col, justify="right" if col != "store" else "left")
    if kind == "raw":
        raw = RawDataset(path)
        totals = np.zeros(3, dtype=np.int64)
        size = 0
        for k in raw.present_shards():
            with naming_the_store(raw.shard_path(k)):
                totals += np.bincount(np.asarray(raw.open_shard(k)["task"][:]), minlength=3)
            size += store_bytes(raw.shard_path(k))
        s = raw.manifest.get("summary", {})
        t, n = raw.params["num_frames"], raw.params["num_vertices"]
        table.add_row(f"{len(raw.present_shards())}/{raw.plan.num_shards} shards", str(int(totals.sum())),
                      *map(str, totals.tolist()), "-", f"{t}x{n}x3", f"{size / 1e6:.1f}")
        lines = [f"seed {raw.params['seed']}, {raw.params['episodes']} slots, shard size {raw.params['shard_size']}, "
                 f"tasks {raw.params['tasks']}, rejected {len(s.get('rejected', []))}, "
                 f"shortfall {len(s.get('shortfall_slots', []))}", f"template {raw.template_hash[:16]}",
                 f"generation key {raw.manifest['generation_key'][:16]}", f"content fingerprint {raw_fingerprint(raw)}"]
    else:
        from dataset.loader import open_split_store

        meta = read_json(path / SPLIT_JSON, "split description")
        for name in SPLITS:
            g = open_split_store(split_store(path, name))
            with naming_the_store(split_store(path, name)):
                tasks = np.bincount(np.asarray(g["task"][:]), minlength=3)
            table.add_row(name, str(g["positions"].shape[0]), *map(str, tasks.tolist()), str(g["windows"].shape[0]),
                          "x".join(map(str, g["positions"].shape[1:])), f"{store_bytes(split_store(path, name)) / 1e6:.1f}")
        p = meta["params"]
        lines = [f"fractions {p['fractions']}, stride {p['stride']}, seed {p['seed']}, K={p['K']} H={p['H']}",
                 f"template {meta['template_hash'][:16]}, source {meta.get('source', '?')}",
                 f"content fingerprint {fingerprint(path)}"]
    buf = io.StringIO()
    console = Console(file=buf, width=80, force_terminal=False)
    console.print(table)
    lines.append("tasks: " + ", ".join(f"{i} {name}" for i, name in enumerate(TASK_NAMES)))
    for line in lines:
        console.print(line, markup=False)
    return buf.getvalue()


# ------------------------------------------------------------------------------------------------
#                                      check
# ------------------------------------------------------------------------------------------------

def check(path: Path) -> list[str]:
    """Every fault found (empty list = valid): schema, template, finiteness, grasp consistency, ids, windows,
    split disjointness. Reads every chunk (CRC-checked), streaming, so corruption anywhere is found."""
    path = Path(path)
    kind = _kind(path)
    return _check_raw(path) if kind == "raw" else _check_split(path)


def episode_faults(where: str, g, rows: int | None = None) -> list[str]:
    """Finiteness and exact grasp consistency of every episode of an open store, read in blocks."""
    faults = []
    num = g["positions"].shape[0] if rows is None else rows
    for lo in range(0, num, _CHECK_ROWS):
        sl = slice(lo, min(lo + _CHECK_ROWS, num))
        try:
            pos, act, mask = (np.asarray(g[name][sl]) for name in ("positions", "actions", "grasp_mask"))
        except Exception as exc:  # CRC / codec failures surface as various exception types
            faults.append(f"{where}: rows {sl.start}..{sl.stop - 1} unreadable (corrupted): {exc}")
            continue
        ids = np.asarray(g["episode_id"][sl])
        for name, arr in (("positions", pos), ("actions", act)):
            bad = ~np.isfinite(arr).reshape(len(arr), -1).all(axis=1)
            if bad.any():
                faults.append(f"{where}: non-finite {name} in episodes {ids[bad].tolist()[:5]}")
        if not mask.any(axis=1).all():
            faults.append(f"{where}: episodes {ids[~mask.any(axis=1)].tolist()[:5]} grasp no vertex")
        expected = pos[:, :-1] + act[:, :, None, :]                      # (E, T-1, N, 3) float32
        exact = (pos[:, 1:] == expected) | ~mask[:, None, :, None]
        bad = ~exact.reshape(len(pos), -1).all(axis=1)
        if bad.any():
            faults.append(f"{where}: grasped vertices do not follow the actions in episodes {ids[bad].tolist()[:5]}")
    return faults


def _check_raw(path: Path) -> list[str]:
    try:
        raw = RawDataset(path)
        raw.load_template()
    except (ValueError, FileNotFoundError, KeyError) as exc:
        return [f"{path}: {exc}"]
    faults = [f"{raw.shard_path(k)}: missing (generation incomplete)" for k in raw.missing_shards()]
    seen: dict[int, int] = {}
    plan = raw.plan
    for k in raw.present_shards():
        where = str(raw.shard_path(k))
        try:
            g = raw.open_shard(k)
        except (ValueError, FileNotFoundError) as exc:
            faults.append(str(exc))
            continue
        if g["positions"].shape[1:] != (raw.params["num_frames"], raw.params["num_vertices"], 3):
            faults.append(f"{where}: positions shape {g['positions'].shape} disagrees with the manifest")
            continue
        ids, tasks = np.asarray(g["episode_id"][:]), np.asarray(g["task"][:])
        slots = ids % plan.id_stride
        in_shard = np.isin(slots, np.asarray(plan.shard_slots(k)))
        if not in_shard.all():
            faults.append(f"{where}: episode ids {ids[~in_shard].tolist()[:5]} belong to another shard")
        expected_tasks = np.asarray(plan.tasks)[slots % len(plan.tasks)]
        if not np.array_equal(tasks, expected_tasks):
            faults.append(f"{where}: task ids disagree with the episode ids' tasks")
        for e in ids.tolist():
            if e in seen:
                faults.append(f"{where}: episode {e} duplicated (also in shard {seen[e]})")
            seen[e] = k
        faults += episode_faults(where, g)
    return faults


def _check_split(path: Path) -> list[str]:
    from dataset.loader import open_split_store

    faults: list[str] = []
    try:
        meta = read_json(path / SPLIT_JSON, "split description")
        stride = int(meta["params"]["stride"])
    except (ValueError, FileNotFoundError, KeyError) as exc:
        return [f"{path}: {exc}"]
    try:
        from clothsim.template import Template

        if Template.from_npz(path / TEMPLATE).template_hash() != meta["template_hash"]:
            faults.append(f"{path / TEMPLATE}: template hash differs from split.json")
    except (ValueError, FileNotFoundError) as exc:
        faults.append(f"{path / TEMPLATE}: {exc}")
    try:
        NormStats.load(path / STATS_JSON)
    except (ValueError, FileNotFoundError) as exc:
        faults.append(f"{path / STATS_JSON}: {exc}")
    ids_by_split: dict[str, set[int]] = {}
    for name in SPLITS:
        store = split_store(path, name)
        try:
            g = open_split_store(store)
        except (ValueError, FileNotFoundError) as exc:
            faults.append(str(exc))
            continue
        if g.attrs.get("template_hash") != meta["template_hash"]:
            faults.append(f"{store}: template hash differs from split.json")
        ids = np.asarray(g["episode_id"][:])
        if ids.tolist() != meta["episode_ids"].get(name):
            faults.append(f"{store}: episode ids differ from split.json")
        if len(np.unique(ids)) != len(ids):
            faults.append(f"{store}: duplicate episode ids")
        if len(ids) == 0:
            faults.append(f"{store}: empty split")
        ids_by_split[name] = set(ids.tolist())
        e, t = g["positions"].shape[:2]
        windows = np.asarray(g["windows"][:])
        if t < WINDOW_FRAMES or not np.array_equal(windows, window_index(e, t, stride)):
            faults.append(f"{store}: window index is not every stride-{stride} start of every episode")
        faults += episode_faults(str(store), g)
    names = list(ids_by_split)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            shared = ids_by_split[a] & ids_by_split[b]
            if shared:
                faults.append(f"{path}: {len(shared)} episodes in both {a} and {b} (e.g. {sorted(shared)[:5]})")
    return faults
