"""A damaged chunk in a split store: one error line naming the store, array and episode; no asyncio noise."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from dataset.generate import generate
from dataset.split import split
from pipeline.config import load_config, make_template
from pipeline.damaged_data import find_damaged_chunk, naming_damaged_chunks

TINY = ["template.nx=5", "template.ny=4", "template.spacing=0.02", "sim.episode_frames=12", "sim.substeps=4",
        "sim.max_strain=1e6", "sim.max_speed=1e6", "sim.max_penetration=1e6"]
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def damaged_run(tmp_path_factory):
    """A run whose train split has one corrupted positions chunk; returns (run dir, train store, episode id)."""
    import zarr

    run_dir = tmp_path_factory.mktemp("damaged") / "run"
    cfg = load_config("smoke", TINY)
    generate(run_dir / "data" / "raw", 12, seed=0, batch=12, shard_size=12, sim_config=cfg.sim,
             template=make_template(cfg.template), progress=False)
    split(run_dir / "data" / "raw", run_dir / "data" / "splits", fractions=(0.5, 0.25, 0.25), stride=2, seed=0,
          progress=False)
    store = run_dir / "data" / "splits" / "train.zarr"
    assert find_damaged_chunk(store) is None
    chunk = store / "positions" / "c" / "2" / "0" / "0" / "0"  # episode row 2 (one chunk per episode)
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    episode = int(zarr.open_group(store=str(store), mode="r")["episode_id"][2])
    return run_dir, store, episode


def test_the_damaged_chunk_is_found_and_named(damaged_run):
    from dataset.loader import WindowDataset

    _, store, episode = damaged_run
    assert find_damaged_chunk(store) == ("positions", 2)
    with pytest.raises(ValueError) as info, naming_damaged_chunks(store):
        WindowDataset(store)
    assert str(info.value).startswith(f"{store} is damaged: array 'positions', episode row 2 (episode id {episode})")
    with pytest.raises(KeyError), naming_damaged_chunks(store):  # other errors pass through untouched
        raise KeyError("x")


@pytest.mark.slow
def test_mpd_train_on_a_damaged_split_prints_one_line(damaged_run):
    # A real process: the asyncio "Task was destroyed but it is pending!" reports come at interpreter exit.
    run_dir, store, episode = damaged_run
    sets = [arg for item in TINY for arg in ("--set", item)]
    result = subprocess.run([sys.executable, "-c", "from cli import app; app()", "train", "prior", "--run-dir",
                             str(run_dir), *sets], cwd=ROOT, capture_output=True, text=True, timeout=300,
                            env={**os.environ, "CUDA_VISIBLE_DEVICES": ""})
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2 and len(lines) == 1, result.stderr
    assert lines[0] == (f"error: {store} is damaged: array 'positions', episode row 2 (episode id {episode}), fails "
                        f"its checksum; remove {store.parent} and split again (`mpd split` or `mpd run`)")
