"""experiments/prior_data_size.py: priors of runs of one generator scored on test episodes none of them saw; refusals."""

import numpy as np
import pytest

from dataset.loader import EpisodeDataset
from experiments import prior_data_size as size
from pipeline.run import run_all
from pipeline.training_stages import splits_dir

TINY_PRIOR = [
    "template.nx=5", "template.ny=5", "sim.max_strain=5.0", "sim.episode_frames=18", "generate.batch=9",
    "generate.shard_size=9", "train_prior.steps=2", "train_prior.batch_size=4", "train_prior.warmup_steps=0",
    "train_prior.val_every=0", "train_prior.ckpt_every=0", "train_prior.log_every=1", "split.fractions=[0.5, 0.2, 0.3]",
]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two tiny runs of one generator (9 and 18 episodes, priors trained 2 steps) and one of another seed."""
    root = tmp_path_factory.mktemp("runs")
    made = {}
    for name, extra in (("small", ["generate.episodes=9"]), ("large", ["generate.episodes=18"]),
                        ("other", ["generate.episodes=9", "generate.seed=5"])):
        run_all("smoke", [*TINY_PRIOR, *extra], root / name, "cpu", until="train prior")
        made[name] = root / name
    return made


def ids(run_dir, split):
    return {int(e) for e in EpisodeDataset(splits_dir(run_dir) / f"{split}.zarr").episode_ids}


def test_unseen_rows_drop_every_seen_id():
    assert size.unseen_rows(np.array([4, 7, 9, 12]), {7, 12, 30}).tolist() == [0, 2]
    assert size.unseen_rows(np.array([1, 2]), {1, 2}).tolist() == []


def test_generator_settings_name_what_makes_an_episode_id_an_episode():
    config = {"generate": {"seed": 3, "tasks": [], "episodes": 100}, "sim": {"substeps": 40}, "template": {"nx": 5}}
    assert size.generator_settings(config) == {"generate.seed": 3, "generate.tasks": [], "sim": {"substeps": 40},
                                               "template": {"nx": 5}}
    # the episode count is not one of them: that is what the runs compare
    assert size.generator_settings({**config, "generate": {**config["generate"], "episodes": 9}}) == \
        size.generator_settings(config)


def test_both_priors_are_scored_on_test_episodes_neither_saw(runs, tmp_path, capsys):
    out = tmp_path / "size.md"
    assert size.main(["--runs", str(runs["small"]), str(runs["large"]), "--horizons", "2", "5", "--episodes", "9",
                      "--out", str(out)]) == 0
    seen = set().union(*(ids(runs[r], s) for r in ("small", "large") for s in ("train", "val")))
    unseen = ids(runs["large"], "test") - seen
    text = out.read_text()
    assert f"- test episodes: {len(unseen)} of the {len(ids(runs['large'], 'test'))}" in text
    rows = [line for line in text.splitlines() if line.startswith("| GNN-Only") or line.startswith("| Hold")]
    assert len(rows) == 3 and all(len(row.split("|")) == 5 for row in rows)  # label + 2 horizons
    values = [float(cell) for row in rows for cell in row.split("|")[2:4]]
    assert all(np.isfinite(values)) and all(v >= 0 for v in values)


def test_runs_of_another_generator_or_without_a_prior_are_refused_in_one_line(runs, tmp_path, capsys):
    out = tmp_path / "size.md"
    assert size.main(["--runs", str(runs["small"]), str(runs["other"]), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "generate.seed" in err and "\n" not in err and not out.exists()
    assert size.main(["--runs", str(tmp_path / "nothing"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and not out.exists()
    assert size.main(["--runs", str(runs["small"]), "--episodes", "0"]) == 2
