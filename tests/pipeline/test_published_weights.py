"""The published weights (results/<name>/checkpoints/) load, strictly, into the models their recorded configs build,
and are the models of today's configs: no setting added or removed since makes them stale."""

from pathlib import Path

import pytest

from models.graph import MeshGraph
from pipeline.checkpoint import load_file, load_model_checkpoint
from pipeline.config import ExperimentConfig, config_to_dict, dataclass_from_dict, load_config, make_template
from pipeline.training_stages import checkpoint_mismatches, model_from_checkpoint

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("name", ["cpu", "h100"])
@pytest.mark.parametrize("kind", ["prior", "residual", "ddpm"])
def test_published_weights_load_and_match_their_config(name, kind):
    cfg = load_config(name)
    path = ROOT / "results" / name / "checkpoints" / f"{kind}.pt"
    graph = MeshGraph.from_template(make_template(cfg.template))
    ckpt = load_model_checkpoint(path, kind, graph.template_hash)
    model = model_from_checkpoint(ckpt, path, kind, graph)                       # load_state_dict is strict
    assert not model.training
    # what `mpd evaluate` checks of a run's checkpoint, on the inputs it records (the data is not in the tree)
    assert checkpoint_mismatches(ckpt, path, kind, ckpt["inputs"], config_to_dict(cfg)) == []


def test_weights_of_a_removed_option_are_refused_in_one_line():
    path = ROOT / "results" / "cpu" / "checkpoints" / "ddpm.pt"
    ckpt = load_file(path)
    ckpt["config"]["ddpm"]["target_scale"] = "fitted"
    with pytest.raises(ValueError, match="'ddpm.target_scale' was removed"):
        dataclass_from_dict(ExperimentConfig, ckpt["config"])
    assert checkpoint_mismatches(ckpt, path, "ddpm", ckpt["inputs"], config_to_dict(load_config("cpu"))) == [
        f"ddpm.target_scale: fixed in the config, fitted in {path}"]
