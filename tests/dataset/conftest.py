"""Fixtures of the dataset tests: the fake simulator switch and small raw / split datasets (session-wide)."""

from __future__ import annotations

import importlib

import pytest
from dataset_fakes import fake_simulate, generate_fake


@pytest.fixture
def fake_sim(monkeypatch):
    """Route generate() through fake_simulate; returns a setter for the rejection rule."""
    sim = importlib.import_module("clothsim.simulate")
    rule = {"reject": lambda e: False}
    monkeypatch.setattr(sim, "simulate", lambda *a, **k: fake_simulate(*a, **k, reject=rule["reject"]))

    def set_reject(fn):
        rule["reject"] = fn

    return set_reject


@pytest.fixture(scope="session")
def raw_dir(tmp_path_factory):
    """60 fake episodes (20 per task) in shards of 8."""
    sim = importlib.import_module("clothsim.simulate")

    path = tmp_path_factory.mktemp("raw") / "raw"
    original = sim.simulate
    sim.simulate = fake_simulate
    try:
        generate_fake(path, 60, seed=3)
    finally:
        sim.simulate = original
    return path


@pytest.fixture(scope="session")
def split_dir(raw_dir, tmp_path_factory):
    from dataset.split import split

    path = tmp_path_factory.mktemp("split") / "splits"
    split(raw_dir, path, fractions=(0.6, 0.2, 0.2), stride=2, seed=1, progress=False)
    return path
