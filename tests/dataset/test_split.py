"""split(): disjoint, balanced, deterministic stores with an exact window index and train statistics."""

import json

import numpy as np
import pytest
import zarr
from dataset_fakes import generate_fake, read_raw_episodes

from dataset.split import SPLITS, assign_splits, split, split_counts, split_store
from dataset.stats import MomentAccumulator, NormStats
from dataset.windows import window_index


def store(split_dir, name):
    return zarr.open_group(str(split_store(split_dir, name)), mode="r")


def test_paper_counts_come_out_close_to_the_paper():
    per_task = [10345, 10345, 10344]  # 31,034 episodes balanced by id
    totals = np.sum([split_counts(n, (0.8, 0.1, 0.1)) for n in per_task], axis=0)
    assert totals.sum() == 31034
    assert abs(totals[0] - 24822) <= 6 and abs(totals[1] - 3106) <= 3 and abs(totals[2] - 3106) <= 3


def test_assignment_is_balanced_disjoint_and_ignores_input_order():
    ids = np.arange(3000)
    tasks = ids % 3
    a = assign_splits(ids, tasks, (0.8, 0.1, 0.1), seed=5)
    perm = np.random.default_rng(0).permutation(3000)
    b = assign_splits(ids[perm], tasks[perm], (0.8, 0.1, 0.1), seed=5)
    np.testing.assert_array_equal(a[perm], b)
    for task in range(3):
        assert np.bincount(a[tasks == task], minlength=3).tolist() == [800, 100, 100]
    assert not np.array_equal(a, assign_splits(ids, tasks, (0.8, 0.1, 0.1), seed=6))


def test_splits_are_disjoint_balanced_and_cover_the_raw_data(raw_dir, split_dir):
    meta = json.loads((split_dir / "split.json").read_text())
    ids = {name: store(split_dir, name)["episode_id"][:] for name in SPLITS}
    assert [len(ids[n]) for n in SPLITS] == [36, 12, 12]
    assert sorted(np.concatenate(list(ids.values())).tolist()) == list(range(60))
    for name in SPLITS:
        assert ids[name].tolist() == meta["episode_ids"][name]
        tasks = store(split_dir, name)["task"][:]
        np.testing.assert_array_equal(tasks, ids[name] % 3)
        counts = np.bincount(tasks, minlength=3)
        assert counts.max() == counts.min()  # 20 per task -> 12/4/4 in every split


def test_split_stores_hold_the_raw_episodes_and_every_valid_window(raw_dir, split_dir):
    raw = read_raw_episodes(raw_dir)
    for name in SPLITS:
        g = store(split_dir, name)
        rows = g["episode_id"][:]
        np.testing.assert_array_equal(g["positions"][:], raw.positions[rows])
        np.testing.assert_array_equal(g["actions"][:], raw.actions[rows])
        np.testing.assert_array_equal(g["grasp_mask"][:], raw.grasp_mask[rows])
        windows = g["windows"][:]
        np.testing.assert_array_equal(windows, window_index(len(rows), 12, 2))
        assert set(windows[:, 1].tolist()) == {0, 2, 4}  # 12 frames, K+H = 8, stride 2


def test_train_statistics_equal_numpy_on_the_raw_arrays(raw_dir, split_dir):
    raw = read_raw_episodes(raw_dir)
    train = raw.select(store(split_dir, "train")["episode_id"][:])
    pos, act, free = train.positions, train.actions, ~train.grasp_mask
    vel = (pos[:, 1:] - pos[:, :-1]).astype(np.float64)                        # (E, T-1, N, 3)
    acc = (pos[:, 2:] - 2 * pos[:, 1:-1] + pos[:, :-2]).astype(np.float64)     # (E, T-2, N, 3)
    free_vel = np.concatenate([vel[e][:, free[e]].reshape(-1, 3) for e in range(len(pos))])
    free_acc = np.concatenate([acc[e][:, free[e]].reshape(-1, 3) for e in range(len(pos))])
    stats = NormStats.load(split_dir / "stats.json")
    expected = {"velocity": vel.reshape(-1, 3), "accel": free_acc, "disp": free_vel, "action": act.reshape(-1, 3).astype(np.float64)}
    for term, values in expected.items():
        np.testing.assert_allclose(getattr(stats, f"{term}_mean"), values.mean(0), rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(getattr(stats, f"{term}_std"), values.std(0), rtol=1e-9)
        assert getattr(stats, f"{term}_count") == len(values)
    assert stats.num_episodes == 36


def test_streaming_moments_do_not_depend_on_chunking():
    x = np.random.default_rng(0).normal(3.0, 2.0, (1000, 3))
    acc = MomentAccumulator()
    for lo, hi in [(0, 1), (1, 250), (250, 251), (251, 1000)]:
        acc.update(x[lo:hi])
    np.testing.assert_allclose(acc.mean, x.mean(0), rtol=1e-12)
    np.testing.assert_allclose(acc.std(), x.std(0), rtol=1e-12)


def test_merged_moments_equal_one_pass_over_all_values():
    x = np.random.default_rng(1).normal(-1.0, 0.5, (900, 3))
    parts = []
    for lo, hi in [(0, 300), (300, 301), (301, 900)]:
        acc = MomentAccumulator()
        acc.update(x[lo:hi])
        parts.append(acc)
    total = MomentAccumulator()
    for acc in [MomentAccumulator(), *parts]:  # an empty one merges as nothing
        total.merge(acc)
    assert total.count == 900
    np.testing.assert_allclose(total.mean, x.mean(0), rtol=1e-12)
    np.testing.assert_allclose(total.std(), x.std(0), rtol=1e-12)


def test_split_is_deterministic_and_an_identical_rerun_is_skipped(raw_dir, split_dir, tmp_path):
    again = tmp_path / "again"
    s = split(raw_dir, again, fractions=(0.6, 0.2, 0.2), stride=2, seed=1, progress=False)
    assert not s["skipped"]
    a, b = json.loads((split_dir / "split.json").read_text()), json.loads((again / "split.json").read_text())
    assert a["episode_ids"] == b["episode_ids"] and a["params"] == b["params"]
    assert (split_dir / "stats.json").read_text() == (again / "stats.json").read_text()
    mtime = (again / "split.json").stat().st_mtime_ns
    assert split(raw_dir, again, fractions=(0.6, 0.2, 0.2), stride=2, seed=1, progress=False)["skipped"]
    assert (again / "split.json").stat().st_mtime_ns == mtime
    with pytest.raises(ValueError, match=r"different parameters \(stride\)"):
        split(raw_dir, again, fractions=(0.6, 0.2, 0.2), stride=3, seed=1, progress=False)
    assert (again / "split.json").stat().st_mtime_ns == mtime


def test_split_in_worker_processes_writes_the_bytes_of_the_serial_split(raw_dir, split_dir, tmp_path):
    # split_dir was split in this process (60 episodes are too few for a worker); two worker processes, one shard at
    # a time each, must write the same stores, chunk file for chunk file, and the same statistics.
    parallel = tmp_path / "parallel"
    s = split(raw_dir, parallel, fractions=(0.6, 0.2, 0.2), stride=2, seed=1, progress=False, workers=2)
    assert s["workers"] == 2
    assert (split_dir / "stats.json").read_bytes() == (parallel / "stats.json").read_bytes()
    a, b = (json.loads((d / "split.json").read_text()) for d in (split_dir, parallel))
    assert a["episode_ids"] == b["episode_ids"] and a["summary"] == b["summary"]
    for name in SPLITS:
        files = {d: {f.relative_to(d): f.read_bytes() for f in split_store(d, name).rglob("*")
                     if f.is_file() and f.name != "zarr.json"}  # the metadata records the writer's versions
                 for d in (split_dir, parallel)}
        assert len(files[split_dir]) > 12 and files[split_dir] == files[parallel], name


def test_statistics_terms_equal_the_direct_formulas_bit_for_bit(raw_dir):
    from dataset.stats import episode_terms

    e = read_raw_episodes(raw_dir)
    pos, free = e.positions, ~e.grasp_mask
    vel = pos[:, 1:] - pos[:, :-1]
    acc = pos[:, 2:] - 2.0 * pos[:, 1:-1] + pos[:, :-2]
    expected = {"velocity": vel.reshape(-1, 3), "accel": acc.transpose(0, 2, 1, 3)[free].reshape(-1, 3),
                "disp": vel.transpose(0, 2, 1, 3)[free].reshape(-1, 3), "action": e.actions.reshape(-1, 3)}
    terms = episode_terms(e.positions, e.actions, e.grasp_mask)
    for term, values in expected.items():
        assert terms[term].dtype == values.dtype and terms[term].tobytes() == values.tobytes(), term
    x = np.random.default_rng(2).normal(0.5, 1e-3, (1000, 3)).astype(np.float32)
    acc64 = MomentAccumulator()
    acc64.update(x)
    x64 = x.astype(np.float64)
    assert acc64.mean.tobytes() == x64.mean(0).tobytes()
    assert acc64.m2.tobytes() == ((x64 - x64.mean(0)) ** 2).sum(0).tobytes()


# ------------------------------------------------------------------------------------------------
#                                      Bad input
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("fractions,match", [
    ((0.8, 0.1, 0.2), "must sum to 1"),
    ((1.0, 0.0, 0.0), "must all be positive"),
    ((0.8, 0.2), "three numbers"),
    ((0.9, -0.1, 0.2), "must all be positive"),
])
def test_bad_fractions(raw_dir, tmp_path, fractions, match):
    with pytest.raises(ValueError, match=match):
        split(raw_dir, tmp_path / "s", fractions=fractions, progress=False)
    assert not (tmp_path / "s").exists()


def test_fractions_that_leave_a_split_empty(fake_sim, tmp_path):
    generate_fake(tmp_path / "raw", 3)  # one episode per task: val/test round to zero
    with pytest.raises(ValueError, match="leave the val split empty"):
        split(tmp_path / "raw", tmp_path / "s", progress=False)
    assert not (tmp_path / "s").exists()


def test_bad_sources_and_destinations(raw_dir, fake_sim, tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        split(tmp_path / "nowhere", tmp_path / "s", progress=False)
    (tmp_path / "plain").mkdir()
    with pytest.raises(ValueError, match="not a raw dataset directory"):
        split(tmp_path / "plain", tmp_path / "s", progress=False)
    with pytest.raises(ValueError, match="stride must be"):
        split(raw_dir, tmp_path / "s", stride=0, progress=False)
    generate_fake(tmp_path / "half", 30, shard_index=0, num_shards=2)
    with pytest.raises(ValueError, match="incomplete: 2 of 4 shards missing"):
        split(tmp_path / "half", tmp_path / "s", progress=False)
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "keep.txt").write_text("x")
    with pytest.raises(ValueError, match="not a split directory"):
        split(raw_dir, tmp_path / "taken", progress=False)
    assert [p.name for p in (tmp_path / "taken").iterdir()] == ["keep.txt"]
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("workers", [1, 2])  # in this process, and raised in a worker process
def test_corrupted_or_foreign_version_raw_data_is_refused(raw_dir, tmp_path, workers):
    import shutil

    raw = tmp_path / "raw"
    shutil.copytree(raw_dir, raw)
    chunk = sorted(p for p in (raw / "shards" / "shard-00004.zarr" / "positions" / "c").rglob("*") if p.is_file())[2]
    data = bytearray(chunk.read_bytes())
    data[-10] ^= 0x55
    chunk.write_bytes(bytes(data))
    (tmp_path / f".tmp-s-{12345}").mkdir()  # a killed split's leftovers
    with pytest.raises(ValueError, match=r"shard-00004.zarr is corrupted \(episodes 0..7\)"):
        split(raw, tmp_path / "s", fractions=(0.6, 0.2, 0.2), progress=False, workers=workers)
    assert not (tmp_path / "s").exists() and not list(tmp_path.glob(".tmp-*"))
    manifest = json.loads((raw / "manifest.json").read_text())
    manifest["format_version"] = 7
    (raw / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="raw format version 7, this code reads 1"):
        split(raw, tmp_path / "s", progress=False)
