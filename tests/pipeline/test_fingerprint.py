"""pipeline.fingerprint: what made an artifact, compared key by key."""

from __future__ import annotations

import os

from pipeline.config import config_to_dict, load_config
from pipeline.fingerprint import differences, file_digest, fingerprint_differences, flatten
from pipeline.training_stages import train_settings


def test_flatten_and_differences_name_each_key():
    assert flatten({"a": {"b": (1, 2), "c": {"d": "x"}}, "e": 3}) == {"a.b": [1, 2], "a.c.d": "x", "e": 3}
    lines = differences({"a": 1, "b": [1, 2], "c": "same"}, {"a": 2, "c": "same", "z": None}, "last.pt")
    assert lines == ["a: 1 in the config, 2 in last.pt", "b: [1, 2] in the config, unset in last.pt"]
    many = differences({f"k{i}": i for i in range(7)}, {}, "x", limit=4)
    assert len(many) == 5 and many[-1] == "and 3 more"


def test_fingerprints_compare_settings_and_inputs():
    ours = {"settings": {"eval.gammas": [0.0, 1.0]}, "inputs": {"prior": "a" * 64}}
    assert fingerprint_differences(ours, ours, "sweep.json") == []
    other = {"settings": {"eval.gammas": [0.0, 0.5]}, "inputs": {"prior": "b" * 64}}
    assert fingerprint_differences(ours, other, "sweep.json") == [
        "eval.gammas: [0.0, 1.0] in the config, [0.0, 0.5] in sweep.json",
        "inputs.prior: aaaaaaaaaaaa... now, bbbbbbbbbbbb... in sweep.json"]
    assert fingerprint_differences(ours, None, "sweep.json") == ["sweep.json records no fingerprint (made by an "
                                                                 "older version)"]


def test_train_settings_leave_out_what_cannot_change_the_weights():
    base = train_settings(config_to_dict(load_config("smoke")), "prior")
    logged = train_settings(config_to_dict(load_config("smoke", ["train_prior.log_every=1", "train_residual.lr=1",
                                                                 "device=cuda"])), "prior")
    assert logged == base and base["prior.hidden"] == 32 and base["seed"] == 0
    wider = train_settings(config_to_dict(load_config("smoke", ["prior.hidden=16"])), "prior")
    assert differences(wider, base, "ckpt") == ["prior.hidden: 16 in the config, 32 in ckpt"]


def test_a_setting_added_later_reads_as_its_old_behaviour_where_an_artifact_lacks_it():
    paper = train_settings(config_to_dict(load_config("smoke", ["prior.grasp_context=false"])), "prior")
    recorded = dict(paper)
    del recorded["prior.grasp_context"]  # a checkpoint made before the setting existed
    assert differences(paper, recorded, "ckpt") == []
    on = train_settings(config_to_dict(load_config("smoke", ["prior.grasp_context=true"])), "prior")
    assert differences(on, recorded, "ckpt") == ["prior.grasp_context: true in the config, false in ckpt"]
    residual = train_settings(config_to_dict(load_config("paper")), "residual")  # no prior keys: nothing injected
    assert differences(residual, residual, "ckpt") == [] and "prior.grasp_context" not in residual
    old_residual = {k: v for k, v in residual.items() if not k.startswith(("residual.prediction", "residual.sample_tau_floor",
                                                                         "residual.flow_loss", "residual.tau_"))}
    assert differences(residual, old_residual, "ckpt") == []   # a Residual DiT trained before the endpoint head
    endpoint = train_settings(config_to_dict(load_config("paper", ["residual.prediction=sample"])), "residual")
    assert differences(endpoint, old_residual, "ckpt") == ["residual.prediction: sample in the config, velocity in ckpt"]
    ddpm = train_settings(config_to_dict(load_config("paper")), "ddpm")
    old_ddpm = {k: v for k, v in ddpm.items() if k != "ddpm.prediction"}
    assert len(old_ddpm) == len(ddpm) - 1 and differences(ddpm, old_ddpm, "ckpt") == []  # an epsilon DDPM of before
    x0 = train_settings(config_to_dict(load_config("paper", ["ddpm.prediction=sample"])), "ddpm")
    assert differences(x0, old_ddpm, "ckpt") == ["ddpm.prediction: sample in the config, epsilon in ckpt"]


def test_a_checkpoint_made_without_init_from_is_stale_once_the_config_continues_it():
    scratch = config_to_dict(load_config("smoke"))
    recorded = {kind: {k: v for k, v in train_settings(scratch, kind).items() if not k.endswith(".init_from")}
                for kind in ("prior", "residual", "ddpm")}  # checkpoints made before the setting existed
    assert all(differences(train_settings(scratch, kind), recorded[kind], "ckpt") == [] for kind in recorded)
    warm = config_to_dict(load_config("smoke", ['train_prior.init_from="results/smoke/checkpoints/prior.pt"']))
    assert differences(train_settings(warm, "prior"), recorded["prior"], "ckpt") == [
        'train_prior.init_from: results/smoke/checkpoints/prior.pt in the config, "" in ckpt']
    assert differences(train_settings(warm, "ddpm"), recorded["ddpm"], "ckpt") == []  # the other stages still match
    assert differences(train_settings(warm, "prior"), train_settings(warm, "prior"), "ckpt") == []  # the continuation


def test_file_digest_follows_the_file(tmp_path):
    path = tmp_path / "last.pt"
    path.write_bytes(b"one")
    first = file_digest(path)
    path.write_bytes(b"two")
    os.utime(path, ns=(1, 1))  # a new mtime and content: never the cached digest
    assert file_digest(path) != first and len(first) == 64


def test_a_removed_setting_recorded_with_todays_behaviour_is_no_difference():
    ddpm = train_settings(config_to_dict(load_config("paper")), "ddpm")
    assert "ddpm.target_scale" not in ddpm
    assert differences(ddpm, {**ddpm, "ddpm.target_scale": "fixed"}, "ckpt") == []  # what published weights record
    assert differences(ddpm, {**ddpm, "ddpm.target_scale": "fitted"}, "ckpt") == [
        "ddpm.target_scale: fixed in the config, fitted in ckpt"]                    # weights of a removed option


def test_an_evaluation_made_before_sampling_seeds_existed_matches_the_default():
    from pipeline.evaluation_stages import EVALUATE_KEYS
    from pipeline.fingerprint import section_settings

    def eval_settings(config: dict) -> dict:
        return section_settings(config, "eval", EVALUATE_KEYS)

    ours = eval_settings(config_to_dict(load_config("smoke")))
    before = {k: v for k, v in ours.items() if k != "eval.sampling_seeds"}
    assert ours["eval.sampling_seeds"] == [] and differences(ours, before, "x") == []
    two = eval_settings(config_to_dict(load_config("smoke", ["eval.sampling_seeds=[0, 1]"])))
    assert differences(two, before, "x") == ["eval.sampling_seeds: [0, 1] in the config, [] in x"]
