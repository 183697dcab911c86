"""Fixtures of the dataset tests: the fake simulator switch and small raw / split datasets (session-wide)."""

from __future__ import annotations

import importlib

import pytest
from dataset_fakes import fake_runner, generate_fake


@pytest.fixture
def fake_sim(monkeypatch):
    """Route generate() through the fake simulator; returns a setter for the rejection rule."""
    sim = importlib.import_module("clothsim.simulate")
    rule = {"reject": lambda e: False}
    monkeypatch.setattr(sim, "EpisodeRunner", fake_runner(lambda e: rule["reject"](e)))

    def set_reject(fn):
        rule["reject"] = fn

    return set_reject


@pytest.fixture(scope="session")
def raw_dir(tmp_path_factory):
    """60 fake episodes (20 per task) in shards of 8."""
    sim = importlib.import_module("clothsim.simulate")

    path = tmp_path_factory.mktemp("raw") / "raw"
    original = sim.EpisodeRunner
    sim.EpisodeRunner = fake_runner()
    try:
        generate_fake(path, 60, seed=3)
    finally:
        sim.EpisodeRunner = original
    return path


@pytest.fixture(scope="session")
def split_dir(raw_dir, tmp_path_factory):
    from dataset.split import split

    path = tmp_path_factory.mktemp("split") / "splits"
    split(raw_dir, path, fractions=(0.6, 0.2, 0.2), stride=2, seed=1, progress=False)
    return path
