"""WindowDataset (memory and stream modes agree, and match the raw episodes) and EpisodeDataset."""

import json
import shutil

import numpy as np
import pytest
import torch
import zarr
from dataset_fakes import read_raw_episodes, tiny_template

from dataset.loader import EpisodeDataset, WindowDataset, load_split_template, load_stats
from dataset.split import split_store
from dataset.windows import cut_window


def test_memory_windows_match_the_raw_episodes(raw_dir, split_dir):
    raw = read_raw_episodes(raw_dir)
    ds = WindowDataset(split_store(split_dir, "val"), mode="memory")
    assert len(ds) == 12 * 3
    batch = ds.get_batch(torch.arange(len(ds)))
    assert batch["hist"].shape == (36, 3, 20, 3) and batch["future"].shape == (36, 5, 20, 3)
    assert batch["actions"].shape == (36, 5, 3) and batch["grasp_mask"].shape == (36, 20)
    assert batch["hist"].dtype == torch.float32 and batch["grasp_mask"].dtype == torch.bool
    assert batch["task"].dtype == batch["episode"].dtype == batch["start"].dtype == torch.int64
    assert all(v.is_contiguous() for v in batch.values())
    for i in range(len(ds)):
        e, s = int(batch["episode"][i]), int(batch["start"][i])
        hist, future, actions = cut_window(raw.positions[e], raw.actions[e], s)
        np.testing.assert_array_equal(batch["hist"][i].numpy(), hist)
        np.testing.assert_array_equal(batch["future"][i].numpy(), future)
        np.testing.assert_array_equal(batch["actions"][i].numpy(), actions)
        np.testing.assert_array_equal(batch["grasp_mask"][i].numpy(), raw.grasp_mask[e])
        assert int(batch["task"][i]) == e % 3


def test_stream_and_memory_modes_return_identical_windows(split_dir):
    path = split_store(split_dir, "train")
    mem = WindowDataset(path, mode="memory")
    stream = WindowDataset(path, mode="stream")
    assert len(mem) == len(stream) == 36 * 3
    order = torch.randperm(len(mem), generator=torch.Generator().manual_seed(0))[:40]
    batch = mem.get_batch(order)
    for j, i in enumerate(order.tolist()):
        item = stream[i]
        for key, value in item.items():
            assert torch.equal(value, batch[key][j]), key
            assert torch.equal(mem[i][key], value), key
    # Through DataLoader worker processes (forked after the parent opened the store: each reopens its own).
    loader = torch.utils.data.DataLoader(stream, batch_size=16, shuffle=False, num_workers=2,
                                         multiprocessing_context="fork")
    seen = 0
    for b in loader:
        ref = mem.get_batch(torch.arange(seen, seen + len(b["start"])))
        for key in ref:
            assert torch.equal(b[key], ref[key]), key
        seen += len(b["start"])
    assert seen == len(mem)


def test_episode_dataset_returns_whole_trajectories(raw_dir, split_dir):
    raw = read_raw_episodes(raw_dir)
    eps = EpisodeDataset(split_store(split_dir, "test"))
    assert len(eps) == 12
    item = eps[3]
    e = int(item["episode"])
    np.testing.assert_array_equal(item["positions"].numpy(), raw.positions[e])
    np.testing.assert_array_equal(item["actions"].numpy(), raw.actions[e])
    assert eps.row_of(e) == 3 and int(item["task"]) == e % 3
    batched = eps.as_tensors("cpu")
    assert batched["positions"].shape == (12, 12, 20, 3)
    assert torch.equal(batched["positions"][3], item["positions"])
    some = eps.as_tensors("cpu", rows=[5, 1])
    assert torch.equal(some["positions"][1], eps[1]["positions"]) and some["episode"].tolist() == [
        int(eps[5]["episode"]), int(eps[1]["episode"])]
    missing = next(i for i in range(100) if i not in set(eps.episode_ids.tolist()))
    with pytest.raises(ValueError, match=f"episode {missing} is not in"):
        eps.row_of(missing)


def test_template_and_stats_beside_the_split(split_dir):
    assert load_split_template(split_dir).template_hash() == tiny_template().template_hash()
    stats = load_stats(split_dir)
    assert stats.velocity_std.shape == (3,) and (stats.velocity_std > 0).all()


# ------------------------------------------------------------------------------------------------
#                                      Bad input
# ------------------------------------------------------------------------------------------------

@pytest.fixture
def split_copy(split_dir, tmp_path):
    dst = tmp_path / "splits"
    shutil.copytree(split_dir, dst)
    return dst


def _edit_attrs(store_path, **changes):
    meta_path = store_path / "zarr.json"
    meta = json.loads(meta_path.read_text())
    meta["attributes"].update(changes)
    meta_path.write_text(json.dumps(meta))


def test_bad_loader_inputs(split_dir, split_copy, tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        WindowDataset(tmp_path / "nope.zarr")
    (tmp_path / "plain").mkdir()
    with pytest.raises(ValueError, match="not a zarr v3 store"):
        WindowDataset(tmp_path / "plain")
    with pytest.raises(ValueError, match="is a split directory; pass one store"):
        WindowDataset(split_dir)
    with pytest.raises(ValueError, match="unknown loader mode 'gpu'"):
        WindowDataset(split_store(split_dir, "train"), mode="gpu")
    with pytest.raises(ValueError, match="get_batch needs mode='memory'"):
        WindowDataset(split_store(split_dir, "val"), mode="stream").get_batch(torch.arange(2))
    zarr.open_group(str(tmp_path / "foreign.zarr"), mode="w").attrs["hello"] = 1
    with pytest.raises(ValueError, match="not a MeshPriorDiT episode store"):
        WindowDataset(tmp_path / "foreign.zarr")


def test_stores_of_another_version_or_template_or_truncated_are_refused(split_copy):
    val, test, train = (split_store(split_copy, n) for n in ("val", "test", "train"))
    _edit_attrs(val, format_version=99)
    with pytest.raises(ValueError, match="format version 99, this code reads version 1"):
        WindowDataset(val)
    _edit_attrs(test, template_hash="0" * 64)
    with pytest.raises(ValueError, match="another template"):
        EpisodeDataset(test)
    victim = sorted(p for p in (train / "positions" / "c").rglob("*") if p.is_file())[5]
    victim.unlink()
    with pytest.raises(ValueError, match=r"positions is truncated: 1 of 36 chunks missing"):
        WindowDataset(train, mode="stream")


def test_grouped_order_is_a_permutation_keeping_episodes_together(split_dir):
    stream = WindowDataset(split_store(split_dir, "train"), mode="stream")
    order = stream.grouped_order(torch.Generator().manual_seed(3))
    assert sorted(order.tolist()) == list(range(len(stream)))
    rows = stream._windows[order.numpy(), 0]
    changes = np.flatnonzero(np.diff(rows)) + 1
    assert len(changes) == 36 - 1  # each episode's 3 windows form one run
    assert not np.array_equal(np.unique(rows[np.r_[0, changes]]), rows[np.r_[0, changes]])  # episodes shuffled
    other = stream.grouped_order(torch.Generator().manual_seed(4))
    assert not torch.equal(order, other)
    mem = WindowDataset(split_store(split_dir, "train"), mode="memory")
    loader = torch.utils.data.DataLoader(stream, batch_size=10, sampler=order.tolist())
    b = next(iter(loader))
    ref = mem.get_batch(order[:10])
    assert all(torch.equal(b[k], ref[k]) for k in ref)
