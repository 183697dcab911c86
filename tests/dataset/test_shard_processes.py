"""dataset.shard_processes and generate(writer_processes=True): shard writes in processes of their own, the
positions in shared memory: the same shards as writer threads, nothing left in /dev/shm, writers that die with
their parent, and threads where /dev/shm is too small."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from dataset_fakes import generate_fake, read_raw_episodes, real_generate

from dataset.raw import RawDataset

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
# generate() falls back to writer threads without /dev/shm (tested below); the process tests need it
needs_shm = pytest.mark.skipif(not Path("/dev/shm").is_dir(), reason="no /dev/shm on this machine")


def shared_blocks() -> set[str]:
    shm = Path("/dev/shm")
    return {p.name for p in shm.iterdir() if p.name.startswith("psm_")} if shm.is_dir() else set()


def assert_same_shards(a: Path, b: Path) -> None:
    ea, eb = read_raw_episodes(a), read_raw_episodes(b)
    for name, arr in ea.arrays().items():
        np.testing.assert_array_equal(arr, getattr(eb, name), err_msg=name)
    for k in RawDataset(a).present_shards():
        attrs_a, attrs_b = dict(RawDataset(a).open_shard(k).attrs), dict(RawDataset(b).open_shard(k).attrs)
        assert attrs_a == attrs_b, k


@needs_shm
def test_writer_processes_write_the_threads_shards_and_free_their_memory(fake_sim, tmp_path):
    # Rejections, retries and a shard whose every slot fails (written empty) included; 3 writers.
    fake_sim(lambda e: e % 9 == 2 or e in (4, 13))
    before = shared_blocks()
    threads = generate_fake(tmp_path / "threads", 18, shard_size=3, batch=4, max_attempts=2, writers=3,
                            writer_processes=False)
    procs = generate_fake(tmp_path / "procs", 18, shard_size=3, batch=4, max_attempts=2, writers=3,
                          writer_processes=True)
    assert procs["writer_processes"] is True and threads["writer_processes"] is False
    for key in ("written", "rejected", "shortfall", "shards_written"):
        assert procs[key] == threads[key], key
    assert procs["shortfall"] >= 1 and procs["stages"]["write"] > 0
    assert_same_shards(tmp_path / "threads", tmp_path / "procs")
    assert shared_blocks() == before  # every block unlinked
    start = json.loads((tmp_path / "procs" / "generate.jsonl").read_text().splitlines()[0])
    assert start["writer_processes"] is True and "writer_note" not in start


@needs_shm
def test_real_simulator_with_writer_processes_equals_the_reference(tmp_path):
    ref = real_generate(tmp_path / "ref", batch=6)
    procs = real_generate(tmp_path / "procs", batch=4, writers=2, writer_processes=True)
    assert procs["written"] == ref["written"] == 6
    assert_same_shards(tmp_path / "ref", tmp_path / "procs")


def test_too_little_shared_memory_falls_back_to_threads(fake_sim, tmp_path, monkeypatch):
    import shutil

    import dataset.generate

    usage = shutil.disk_usage("/")
    monkeypatch.setattr(dataset.generate.shutil, "disk_usage",
                        lambda path: usage._replace(free=2**10) if str(path) == "/dev/shm" else usage)
    fake_sim(lambda e: False)
    summary = generate_fake(tmp_path / "raw", 6, writers=2, writer_processes=True)
    assert summary["writer_processes"] is False and summary["written"] == 6
    start = json.loads((tmp_path / "raw" / "generate.jsonl").read_text().splitlines()[0])
    assert start["writer_processes"] is False
    assert start["writer_note"].startswith("/dev/shm has 0 MiB free, writer processes need ~")


def test_writer_processes_must_be_a_bool(tmp_path):
    with pytest.raises(ValueError, match="writer_processes must be true or false, got 'yes'"):
        generate_fake(tmp_path / "raw", 4, writer_processes="yes")


@needs_shm
def test_kill_minus_nine_kills_the_writers_and_the_rerun_completes_the_data(tmp_path):
    # The generating process kills itself once its first shard's write is collected, while the writer processes
    # hold the next ones: they must die with it (no shard published afterwards), the blocks must be unlinked by
    # its resource tracker, and a rerun must complete the very same data.
    out = tmp_path / "raw"
    before = shared_blocks()
    script = textwrap.dedent(f"""
        import os, signal, sys, time
        sys.path[:0] = [{str(REPO)!r}, {str(HERE)!r}]
        import dataset.generate as gen
        from dataset_fakes import real_generate
        original = gen._shard_result
        def result_then_die(buf, written):
            time.sleep(0.5)  # let the writers start on the next shards
            os.kill(os.getpid(), signal.SIGKILL)
        gen._shard_result = result_then_die
        real_generate({str(out)!r}, episodes=12, batch=4, writers=2, writer_processes=True)
    """)
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": ""}
    proc = subprocess.run([sys.executable, "-c", script], env=env, cwd=REPO, capture_output=True, timeout=180)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]
    shards_dir = out / "shards"
    published = sorted(p.name for p in shards_dir.glob("shard-*"))
    time.sleep(3.0)
    assert sorted(p.name for p in shards_dir.glob("shard-*")) == published  # no writer outlived its parent
    deadline = time.time() + 20
    while shared_blocks() - before and time.time() < deadline:  # the tracker unlinks what the parent left
        time.sleep(0.2)
    assert shared_blocks() <= before
    summary = real_generate(out, episodes=12, batch=4, writers=2, writer_processes=True)
    assert summary["skipped"] == 2 * len(published) and summary["written"] == 12 - 2 * len(published)
    assert not list(shards_dir.glob(".tmp-*"))
    real_generate(tmp_path / "ref", episodes=12, batch=6)
    assert_same_shards(tmp_path / "ref", out)
