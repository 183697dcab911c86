"""generate(): determinism, resumption after kill -9, rejection handling, refusal of mismatched reruns."""

import importlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from dataset_fakes import (
    FakeRunner,
    generate_fake,
    read_raw_episodes,
    real_generate,
    tiny_sim_config,
    tiny_template,
)

from dataset.generate import generate
from dataset.raw import MANIFEST, RawDataset

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]


def assert_same_dataset(a, b):
    ea, eb = read_raw_episodes(a), read_raw_episodes(b)
    for name, arr in ea.arrays().items():
        np.testing.assert_array_equal(arr, getattr(eb, name), err_msg=name)


# ------------------------------------------------------------------------------------------------
#                                      Real simulator
# ------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "raw"
    summary = real_generate(out, batch=6)
    return out, summary


def test_real_generation_writes_complete_self_describing_shards(reference):
    out, summary = reference
    assert summary["written"] == 6 and summary["rejected"] == 0 and summary["skipped"] == 0
    assert summary["shards_written"] == 3 and summary["bytes"] > 0
    raw = RawDataset(out)
    assert raw.load_template().template_hash() == tiny_template().template_hash()
    g = raw.open_shard(0)
    attrs = dict(g.attrs)
    assert attrs["seed"] == 11 and attrs["sim_config"]["episode_frames"] == 12
    assert attrs["template_hash"] == tiny_template().template_hash() and "zarr" in attrs["versions"]
    assert g["positions"].shape == (2, 12, 20, 3) and g["actions"].shape == (2, 11, 3)
    eps = read_raw_episodes(out)
    assert eps.episode_id.tolist() == list(range(6))
    assert eps.task.tolist() == [i % 3 for i in range(6)]  # balanced by id
    pos, act, mask = eps.positions, eps.actions, eps.grasp_mask
    assert mask.any(axis=1).all()
    for e in range(6):  # the grasp constraint holds exactly in what was stored
        m = mask[e]
        np.testing.assert_array_equal(pos[e, 1:, m], pos[e, :-1, m] + act[e][None, :, :].repeat(m.sum(), 0))
    log = [json.loads(line) for line in (out / "generate.jsonl").read_text().splitlines()]
    assert [e["event"] for e in log] == ["start", "shard", "shard", "shard", "end"]
    manifest = json.loads((out / MANIFEST).read_text())
    assert manifest["summary"]["complete"] and manifest["summary"]["episodes_written"] == 6
    from dataset.inspect import check

    assert check(out) == []  # real simulator output passes the exact grasp check
    assert sorted(p.name for p in out.iterdir()) == ["generate.jsonl", "manifest.json", "shards", "template.npz"]


def test_episodes_do_not_depend_on_batch_workers_or_job_split(reference, tmp_path):
    ref, _ = reference
    real_generate(tmp_path / "batch1", batch=1)
    assert_same_dataset(ref, tmp_path / "batch1")
    real_generate(tmp_path / "workers", batch=4, workers=2)  # spawned CPU processes
    assert_same_dataset(ref, tmp_path / "workers")
    for k in range(2):  # two independent array jobs into one directory
        s = real_generate(tmp_path / "jobs", batch=3, shard_index=k, num_shards=2)
        assert s["shards_written"] == (2 if k == 0 else 1)
    assert_same_dataset(ref, tmp_path / "jobs")


@pytest.mark.parametrize("writers", [1, 3])
def test_kill_minus_nine_then_rerun_equals_uninterrupted_run(reference, tmp_path, writers):
    ref, _ = reference
    out = tmp_path / "raw"
    # The child dies by SIGKILL while its second shard is fully written but not yet renamed into place (one writer
    # thread: the first is published by then; three: the first may still be in flight).
    script = textwrap.dedent(f"""
        import os, signal, sys
        sys.path[:0] = [{str(REPO)!r}, {str(HERE)!r}]
        import dataset.shards as shards
        from dataset_fakes import real_generate
        calls = []
        original = shards.mark_complete
        def mark_then_die(group):
            calls.append(1)
            if len(calls) == 2:
                os.kill(os.getpid(), signal.SIGKILL)
            original(group)
        shards.mark_complete = mark_then_die
        real_generate({str(out)!r}, batch=2, writers={writers})
    """)
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": ""}
    proc = subprocess.run([sys.executable, "-c", script], env=env, cwd=REPO, capture_output=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]
    shards_dir = out / "shards"
    published = sorted(p.name for p in shards_dir.glob("shard-*"))
    if writers == 1:
        assert published == ["shard-00000.zarr"]
        assert len(list(shards_dir.glob(".tmp-*"))) == 1  # the half-published shard stayed invisible
    assert len(published) <= 1 and list(shards_dir.glob(".tmp-*"))
    for k in RawDataset(out).present_shards():
        RawDataset(out).open_shard(k)  # whatever is visible is complete
    with pytest.raises(ValueError, match="incomplete"):
        RawDataset(out).require_complete()

    summary = real_generate(out, batch=2, writers=writers)
    assert summary["skipped"] == 2 * len(published) and summary["written"] == 6 - 2 * len(published)
    assert not list(shards_dir.glob(".tmp-*"))
    assert_same_dataset(ref, out)
    again = real_generate(out, batch=2)  # a finished job reruns as a no-op
    assert again["written"] == 0 and again["skipped"] == 6


def test_the_batch_after_next_is_planned_while_a_launch_is_in_flight(monkeypatch, tmp_path):
    """Batch k's launch blocks (as a CUDA graph launch does once the driver's queue is full) until batch k+1 has
    been planned: a loop that planned only between launches would never get there."""
    sim = importlib.import_module("clothsim.simulate")
    planned, threads = [], set()

    class BlockingLaunchRunner(FakeRunner):
        def plan(self, episode_ids, tasks, seed):
            planned.append(len(episode_ids))
            return super().plan(episode_ids, tasks, seed)

        def launch(self, batch):
            threads.add(threading.current_thread().name)
            k = int(batch.episode_ids[0]) // 5  # batch index (batch 5, no rejections)
            if k >= 1 and k + 1 < 4:  # batches 0..3 of 20 episodes; the last has nothing planned after it
                assert _wait_for(lambda: len(planned) > k + 1), f"batch {k + 2} was not planned during launch {k}"
            super().launch(batch)

    monkeypatch.setattr(sim, "EpisodeRunner", BlockingLaunchRunner)
    summary = generate_fake(tmp_path / "raw", 20, batch=5, shard_size=5)
    assert summary["written"] == 20 and len(planned) == 4
    assert any(name.startswith("sim-launch") for name in threads)
    eps = read_raw_episodes(tmp_path / "raw")
    assert eps.episode_id.tolist() == list(range(20))


def _wait_for(condition, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


# ------------------------------------------------------------------------------------------------
#                                      Rejections (fake simulator)
# ------------------------------------------------------------------------------------------------

def test_rejected_slots_are_retried_with_fresh_ids_and_recorded(fake_sim, tmp_path):
    fake_sim(lambda e: e in (4, 7, 16))  # 16 = slot 4's first retry id (id_stride = 12)
    summary = generate_fake(tmp_path / "raw", 12, shard_size=5)
    assert summary["written"] == 12 and summary["rejected"] == 3 and summary["shortfall"] == 0
    eps = read_raw_episodes(tmp_path / "raw")
    assert sorted(eps.episode_id.tolist()) == [0, 1, 2, 3, 5, 6, 8, 9, 10, 11, 19, 28]
    assert (eps.task == eps.episode_id % 3).all()  # retries keep their slot's task
    manifest = json.loads((tmp_path / "raw" / MANIFEST).read_text())
    rejected = {r["episode_id"]: r for r in manifest["summary"]["rejected"]}
    assert set(rejected) == {4, 7, 16} and rejected[16]["slot"] == 4
    assert rejected[7]["reason"] == "fake rejection of episode 7"


def test_slots_failing_every_attempt_are_the_reported_shortfall(fake_sim, tmp_path):
    fake_sim(lambda e: e % 9 == 2)  # slot 2 -> ids 2, 11, 20: all rejected
    summary = generate_fake(tmp_path / "raw", 9, max_attempts=3)
    assert summary["written"] == 8 and summary["shortfall"] == 1 and summary["rejected"] == 3
    manifest = json.loads((tmp_path / "raw" / MANIFEST).read_text())
    assert manifest["summary"]["shortfall_slots"] == [2]


def test_tasks_subset_cycles_by_slot(fake_sim, tmp_path):
    generate_fake(tmp_path / "raw", 6, tasks=[2, 0])
    eps = read_raw_episodes(tmp_path / "raw")
    assert eps.task.tolist() == [2, 0, 2, 0, 2, 0]


# ------------------------------------------------------------------------------------------------
#                                      Bad input
# ------------------------------------------------------------------------------------------------

def test_rerun_with_other_parameters_is_refused_and_nothing_changes(fake_sim, tmp_path):
    out = tmp_path / "raw"
    generate_fake(out, 10)
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file() and p.name != "generate.jsonl"}
    with pytest.raises(ValueError, match=r"different parameters \(episodes\)"):
        generate_fake(out, 12)
    with pytest.raises(ValueError, match="seed"):
        generate_fake(out, 10, seed=1)
    with pytest.raises(ValueError, match="template_hash"):
        generate(out, 10, template=tiny_template().__class__(*[a for a in _shifted(tiny_template())]),
                 sim_config=tiny_sim_config(), shard_size=8, progress=False)
    after = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file() and p.name != "generate.jsonl"}
    assert before == after


def _shifted(t):
    return t.rest_positions + np.float32(0.5), t.uv, t.faces, t.edges


@pytest.mark.parametrize("kwargs,match", [
    ({"episodes": 0}, "episodes must be a positive integer"),
    ({"episodes": -3}, "episodes must be a positive integer"),
    ({"batch": 0}, "batch must be"),
    ({"shard_size": -1}, "shard_size must be"),
    ({"workers": 0}, "workers must be"),
    ({"writers": 0}, "writers must be a positive integer"),
    ({"shard_index": 2, "num_shards": 2}, "shard_index must be in 0..1"),
    ({"num_shards": 0}, "num_shards must be"),
    ({"seed": -1}, "seed must be a non-negative integer"),
    ({"tasks": [3]}, "task ids must be in 0..2"),
    ({"tasks": [1, 1]}, "listed twice"),
    ({"workers": 2, "device": "cuda"}, "workers > 1 runs CPU processes"),
])
def test_bad_generation_arguments(tmp_path, kwargs, match):
    args = {"episodes": 4, **kwargs}
    with pytest.raises(ValueError, match=match):
        generate(tmp_path / "raw", template=tiny_template(), sim_config=tiny_sim_config(), progress=False, **args)
    assert not (tmp_path / "raw").exists()


def test_too_short_episodes_and_foreign_directories_are_refused(tmp_path):
    with pytest.raises(ValueError, match="K\\+H"):
        generate(tmp_path / "raw", 3, template=tiny_template(), sim_config=tiny_sim_config(frames=6), progress=False)
    assert not list(tmp_path.iterdir())  # refused before anything was written
    (tmp_path / "empty").mkdir()  # an existing empty directory is fine
    generate(tmp_path / "empty", 1, template=tiny_template(), sim_config=tiny_sim_config(), progress=False)
    assert (tmp_path / "empty" / "manifest.json").is_file()
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not a raw dataset directory"):
        generate(tmp_path / "other", 3, template=tiny_template(), sim_config=tiny_sim_config(), progress=False)
    assert [p.name for p in (tmp_path / "other").iterdir()] == ["notes.txt"]


def test_progress_bar_run_logs_and_summarizes(fake_sim, tmp_path, capsys):
    from dataset.generate import generate

    s = generate(tmp_path / "raw", 7, template=tiny_template(), sim_config=tiny_sim_config(), shard_size=4,
                 batch=3, progress=True)
    assert s["written"] == 7 and s["shards_written"] == 2 and s["episodes_per_s"] > 0
    # captured output is not a terminal: progress comes as lines on stderr, the last at the end
    assert "generate raw: 7/7 ep (100 %), " in capsys.readouterr().err


def test_a_shard_from_another_generation_is_refused(fake_sim, tmp_path):
    import shutil

    from dataset.inspect import check

    generate_fake(tmp_path / "a", 16, seed=0)
    generate_fake(tmp_path / "b", 16, seed=1)
    shutil.rmtree(tmp_path / "a" / "shards" / "shard-00001.zarr")
    shutil.copytree(tmp_path / "b" / "shards" / "shard-00001.zarr", tmp_path / "a" / "shards" / "shard-00001.zarr")
    with pytest.raises(ValueError, match="generated with other parameters"):
        generate_fake(tmp_path / "a", 16, seed=0)
    faults = check(tmp_path / "a")
    assert len(faults) == 1 and "shard-00001.zarr was generated with other parameters" in faults[0]


def test_failure_mid_run_then_rerun_equals_uninterrupted_run(monkeypatch, tmp_path):
    import importlib

    from dataset_fakes import FakeRunner

    sim = importlib.import_module("clothsim.simulate")
    calls = []

    class FailingRunner(FakeRunner):
        def collect(self):
            calls.append(1)
            if len(calls) == 4:
                raise RuntimeError("injected simulator crash")
            return super().collect()

    monkeypatch.setattr(sim, "EpisodeRunner", FakeRunner)
    generate_fake(tmp_path / "ref", 20, shard_size=6, batch=4)
    monkeypatch.setattr(sim, "EpisodeRunner", FailingRunner)
    with pytest.raises(RuntimeError, match="injected"):
        generate_fake(tmp_path / "raw", 20, shard_size=6, batch=4)
    assert len(list((tmp_path / "raw" / "shards").glob("shard-*"))) == 2  # 12 slots done before the crash
    monkeypatch.setattr(sim, "EpisodeRunner", FakeRunner)
    summary = generate_fake(tmp_path / "raw", 20, shard_size=6, batch=4)
    assert summary["skipped"] == 12 and summary["written"] == 8
    assert_same_dataset(tmp_path / "ref", tmp_path / "raw")


def test_the_batch_defaults_to_the_device(fake_sim, tmp_path):
    from dataset.generate import default_batch

    assert default_batch("cpu") == 64 and default_batch("cuda") == default_batch("cuda:1") == 2048
    fake_sim(lambda e: False)
    summary = generate_fake(tmp_path / "raw", 4, batch=None)
    start = json.loads((tmp_path / "raw" / "generate.jsonl").read_text().splitlines()[0])
    assert start["batch"] == 64 and summary["written"] == 4


def _flip_a_byte(chunk: Path) -> None:
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))


@pytest.mark.parametrize("damage", ["flipped bit", "cut-off chunk"])
def test_a_rerun_simulates_a_shard_damaged_since_it_was_written_again(monkeypatch, tmp_path, damage):
    from dataset.inspect import raw_fingerprint

    sim = importlib.import_module("clothsim.simulate")
    monkeypatch.setattr(sim, "EpisodeRunner", FakeRunner)
    generate_fake(tmp_path / "raw", 20, shard_size=8)
    intact = raw_fingerprint(RawDataset(tmp_path / "raw"))
    shard = RawDataset(tmp_path / "raw").shard_path(1)
    chunk = sorted(p for p in (shard / "positions" / "c").rglob("*") if p.is_file())[0]
    if damage == "flipped bit":
        _flip_a_byte(chunk)
    else:
        chunk.write_bytes(chunk.read_bytes()[:20])
    summary = generate_fake(tmp_path / "raw", 20, shard_size=8)
    assert summary["damaged_redone"] == [shard.name] and summary["written"] == 8 and summary["skipped"] == 12
    assert raw_fingerprint(RawDataset(tmp_path / "raw")) == intact  # the same episodes, bit for bit
    events = [json.loads(line) for line in (tmp_path / "raw" / "generate.jsonl").read_text().splitlines()]
    assert [e["shard"] for e in events if e["event"] == "damaged"] == [1]
    assert generate_fake(tmp_path / "raw", 20, shard_size=8)["damaged_redone"] == []  # whole again
