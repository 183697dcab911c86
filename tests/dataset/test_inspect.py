"""check() finds every kind of fault in raw and split directories; info() reports counts."""

import json
import shutil

import numpy as np
import pytest
import zarr

from dataset.inspect import check, info
from dataset.split import split_store


@pytest.fixture
def raw_copy(raw_dir, tmp_path):
    shutil.copytree(raw_dir, tmp_path / "raw")
    return tmp_path / "raw"


@pytest.fixture
def split_copy(split_dir, tmp_path):
    shutil.copytree(split_dir, tmp_path / "splits")
    return tmp_path / "splits"


def test_valid_datasets_have_no_faults(raw_dir, split_dir):
    assert check(raw_dir) == []
    assert check(split_dir) == []


def _table_rows(text: str) -> dict[str, list[str]]:
    """The body rows of info()'s table: {store: [cells after it]}."""
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("│").split("│")]
        if len(cells) == 8 and cells[1].isdigit():
            rows[cells[0]] = cells[1:]
    return rows


def test_info_reports_counts_per_split_and_task(raw_dir, split_dir):
    # Every cell against the stores themselves: episodes, per task, windows, shape.
    from dataset.loader import open_split_store
    from dataset.windows import window_index

    rows = _table_rows(info(split_dir))
    assert list(rows) == ["train", "val", "test"]
    total = 0
    for name, cells in rows.items():
        g = open_split_store(split_store(split_dir, name))
        tasks = np.bincount(np.asarray(g["task"][:]), minlength=3).tolist()
        e, t, n, _ = g["positions"].shape
        assert cells[:6] == [str(e), *map(str, tasks), str(g["windows"].shape[0]), f"{t}x{n}x3"], name
        assert g["windows"].shape[0] == len(window_index(e, t, 2))
        total += e
    assert total == 60
    raw_rows = _table_rows(info(raw_dir))
    assert raw_rows["8/8 shards"][:6] == ["60", "20", "20", "20", "-", "12x20x3"]


def test_info_shows_each_datasets_fingerprint(raw_dir, split_dir, raw_copy):
    from dataset.inspect import fingerprint, raw_fingerprint
    from dataset.raw import RawDataset

    assert f"content fingerprint {fingerprint(split_dir)}" in info(split_dir)
    assert f"content fingerprint {raw_fingerprint(RawDataset(raw_dir))}" in info(raw_dir)
    # the content, not the files: a changed episode changes it
    g = zarr.open_group(str(raw_copy / "shards" / "shard-00000.zarr"), mode="r+", zarr_format=3)
    g["actions"][0, 0, 0] = g["actions"][0, 0, 0] + 1.0
    assert raw_fingerprint(RawDataset(raw_copy)) != raw_fingerprint(RawDataset(raw_dir))


def test_info_on_a_checksum_failure_names_the_store(split_copy):
    chunk = sorted(p for p in (split_copy / "train.zarr" / "task" / "c").rglob("*") if p.is_file())[0]
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=f"^{split_copy / 'train.zarr'} is damaged: a chunk fails its checksum"):
        info(split_copy)


def test_data_check_exits_1_naming_each_fault_and_0_when_valid(raw_dir, raw_copy):
    from typer.testing import CliRunner

    from cli import app

    ok = CliRunner().invoke(app, ["data", "check", str(raw_dir)])
    assert ok.exit_code == 0 and ok.stdout.strip() == f"ok: {raw_dir}"
    shutil.rmtree(raw_copy / "shards" / "shard-00005.zarr")
    bad = CliRunner().invoke(app, ["data", "check", str(raw_copy)])
    assert bad.exit_code == 1
    faults = [line for line in bad.stderr.splitlines() if line.strip()]
    assert faults == [f"fault: {f}" for f in check(raw_copy)] and len(faults) >= 1
    assert any("shard-00005.zarr: missing" in f for f in faults)


def test_a_broken_array_zarr_json_is_named(raw_copy):
    from dataset.raw import RawDataset

    meta = raw_copy / "shards" / "shard-00001.zarr" / "positions" / "zarr.json"
    meta.write_text("{\n")
    with pytest.raises(ValueError, match=f"^{meta} is unreadable: "):
        RawDataset(raw_copy).open_shard(1)
    assert any(str(meta) in f for f in check(raw_copy))


def test_corrupted_chunk_is_a_fault(raw_copy):
    chunk = sorted(p for p in (raw_copy / "shards" / "shard-00002.zarr" / "positions" / "c").rglob("*")
                   if p.is_file())[0]
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    faults = check(raw_copy)
    assert len(faults) == 1 and "shard-00002" in faults[0] and "unreadable" in faults[0]


def test_missing_shard_and_truncated_shard_are_faults(raw_copy):
    shutil.rmtree(raw_copy / "shards" / "shard-00005.zarr")
    chunk = sorted(p for p in (raw_copy / "shards" / "shard-00001.zarr" / "actions" / "c").rglob("*")
                   if p.is_file())[0]
    chunk.unlink()
    faults = check(raw_copy)
    assert any("shard-00005.zarr: missing" in f for f in faults)
    assert any("shard-00001.zarr/actions is truncated" in f for f in faults)


def test_broken_grasp_constraint_and_nan_are_faults(raw_copy):
    g = zarr.open_group(str(raw_copy / "shards" / "shard-00003.zarr"), mode="r+")
    e = int(g["episode_id"][1])
    mask = g["grasp_mask"][1]
    pos = g["positions"][1]
    pos[5, np.flatnonzero(mask)[0], 1] += np.float32(1e-4)  # a grasped vertex off the commanded path
    pos[2, np.flatnonzero(~mask)[0], 0] = np.nan
    g["positions"][1] = pos
    faults = check(raw_copy)
    assert any(f"grasped vertices do not follow the actions in episodes [{e}]" in f for f in faults)
    assert any(f"non-finite positions in episodes [{e}]" in f for f in faults)


def test_overlapping_splits_and_bad_window_index_are_faults(split_copy):
    val = zarr.open_group(str(split_store(split_copy, "val")), mode="r+")
    train_id = int(zarr.open_group(str(split_store(split_copy, "train")), mode="r")["episode_id"][0])
    ids = val["episode_id"][:]
    ids[0] = train_id
    val["episode_id"][:] = ids
    test = zarr.open_group(str(split_store(split_copy, "test")), mode="r+")
    w = test["windows"][:]
    w[3, 1] = 9  # 9 + 8 > 12 frames
    test["windows"][:] = w
    faults = check(split_copy)
    assert any("episodes in both train and val" in f for f in faults)
    assert any("val.zarr: episode ids differ from split.json" in f for f in faults)
    assert any("test.zarr: window index" in f for f in faults)


def test_check_and_info_refuse_unknown_paths(tmp_path):
    with pytest.raises(FileNotFoundError):
        check(tmp_path / "missing")
    (tmp_path / "d").mkdir()
    with pytest.raises(ValueError, match="neither a raw dataset"):
        info(tmp_path / "d")


def test_corrupted_manifest_is_one_fault(raw_copy):
    (raw_copy / "manifest.json").write_text("{not json")
    faults = check(raw_copy)
    assert len(faults) == 1 and "corrupted" in faults[0]
    json.loads((raw_copy / "shards" / "shard-00000.zarr" / "zarr.json").read_text())  # shards untouched


def test_fingerprint_names_the_content(split_dir, split_copy):
    """The same episodes give the same fingerprint (a copy, or another compression of them); one changed
    coordinate, or one episode moved to another split, gives another."""
    from dataset.inspect import fingerprint

    base = fingerprint(split_dir)
    assert len(base) == 32 and fingerprint(split_copy) == base and f"content fingerprint {base}" in info(split_dir)
    positions = zarr.open_group(split_store(split_copy, "val"), mode="r+")["positions"]
    value = positions[0, 3, 5]
    positions[0, 3, 5] = value + np.float32(1e-6)
    assert fingerprint(split_copy) != base
    positions[0, 3, 5] = value
    assert fingerprint(split_copy) == base
