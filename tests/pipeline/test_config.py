"""Experiment config: the generic dict -> dataclass builder, TOML registry, `--set` overrides, clear errors."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from pipeline.config import (
    CONFIGS,
    ExperimentConfig,
    apply_overrides,
    config_to_dict,
    dataclass_from_dict,
    load_config,
    parse_override,
)

ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Inner:
    width: int = 4
    rate: float = 0.5
    sizes: tuple[int, ...] = (1, 2)
    pair: tuple[float, float] = (0.0, 1.0)
    name: str | None = None


@dataclass(frozen=True)
class Outer:
    flag: bool = False
    inner: Inner = field(default_factory=Inner)


def test_builder_fills_defaults_and_converts():
    cfg = dataclass_from_dict(Outer, {"inner": {"width": 8, "rate": 2, "sizes": [3, 4, 5], "pair": [1, 2]}})
    assert cfg == Outer(inner=Inner(width=8, rate=2.0, sizes=(3, 4, 5), pair=(1.0, 2.0)))
    assert isinstance(cfg.inner.rate, float) and isinstance(cfg.inner.sizes, tuple)
    assert dataclass_from_dict(Outer, config_to_dict(cfg)) == cfg  # round trip
    assert dataclass_from_dict(Outer, {"inner": {"name": "x"}}).inner.name == "x"


@pytest.mark.parametrize(("data", "message"), [
    ({"inner": {"widht": 8}}, "unknown config key 'inner.widht'"),
    ({"flg": True}, "unknown config key 'flg'"),
    ({"inner": {"width": 1.5}}, "'inner.width' must be an int"),
    ({"inner": {"width": True}}, "'inner.width' must be an int"),
    ({"flag": 1}, "'flag' must be a bool"),
    ({"inner": {"sizes": [1, "a"]}}, r"'inner.sizes\[1\]' must be an int"),
    ({"inner": {"pair": [1.0]}}, "'inner.pair' must have 2 entries"),
    ({"inner": 3}, "inner must be a table"),
])
def test_builder_rejects_bad_keys_and_types(data, message):
    with pytest.raises(ValueError, match=message):
        dataclass_from_dict(Outer, data)


def test_override_parsing():
    assert parse_override("train_prior.lr=3e-4") == (["train_prior", "lr"], 3e-4)
    assert parse_override("eval.horizons=[5, 15]") == (["eval", "horizons"], [5, 15])
    assert parse_override('device="cuda"') == (["device"], "cuda")
    assert parse_override("device=cuda:1") == (["device"], "cuda:1")  # bare word -> string
    assert parse_override("x.flag=true") == (["x", "flag"], True)
    with pytest.raises(ValueError, match="key.sub=value"):
        parse_override("no-equals-sign")
    data = apply_overrides({"a": {"b": 1}}, ["a.b=2", "a.c.d=3"])
    assert data == {"a": {"b": 2, "c": {"d": 3}}}
    with pytest.raises(ValueError, match="'a.b' is a value"):
        apply_overrides({"a": {"b": 1}}, ["a.b.c=2"])


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_registry_configs_load(name):
    cfg = load_config(name)
    assert isinstance(cfg, ExperimentConfig) and cfg.name == name
    assert dataclass_from_dict(ExperimentConfig, config_to_dict(cfg)) == cfg
    # every key in the TOML is a real field (a typo would have raised), and all stages train
    for kind in ("prior", "residual", "ddpm"):
        assert cfg.train_config(kind).steps >= 1


def test_paper_config_is_the_papers_setup():
    cfg = load_config("paper")
    assert (cfg.prior.blocks, cfg.prior.hidden) == (15, 128)
    assert cfg.generate.episodes == 31034
    assert cfg.split.fractions == (0.8, 0.1, 0.1)
    assert cfg.train_residual.batch_size == 2048 and cfg.train_residual.bf16
    assert cfg.eval.residual_steps == 50 and cfg.eval.horizons == (5, 15, 20, 35)


def test_a_training_stage_can_name_weights_to_warm_start_from():
    cfg = load_config("smoke", ['train_prior.init_from="results/smoke/checkpoints/prior.pt"'])
    assert cfg.train_prior.init_from == "results/smoke/checkpoints/prior.pt"
    assert cfg.train_residual.init_from == cfg.train_ddpm.init_from == ""  # the default: from scratch
    assert dataclass_from_dict(ExperimentConfig, config_to_dict(cfg)) == cfg
    with pytest.raises(ValueError, match="'train_ddpm.init_from' must be a string"):
        load_config("smoke", ["train_ddpm.init_from=3"])
    h100 = load_config("h100")  # continues its published prior, with a budget that fits one call after the data
    assert h100.train_prior.init_from == "results/h100/checkpoints/prior-914f912.pt"
    assert Path(ROOT / h100.train_prior.init_from).is_file()  # the published origin travels with the repository
    assert h100.train_residual.init_from == h100.train_ddpm.init_from == ""


def test_load_config_overrides_and_errors(tmp_path):
    cfg = load_config("smoke", ["train_prior.steps=7", "prior.hidden=16", 'device="cpu"'])
    assert cfg.train_prior.steps == 7 and cfg.prior.hidden == 16
    assert load_config("smoke").train_prior.steps != 7  # overrides do not leak into the registry
    with pytest.raises(ValueError, match="unknown config key 'train_prior.stepz'"):
        load_config("smoke", ["train_prior.stepz=7"])
    with pytest.raises(ValueError, match="train.ema_decay"):
        load_config("smoke", ["train_residual.ema_decay=1.5"])  # the component's own validate() runs
    with pytest.raises(FileNotFoundError, match="neither a registry name"):
        load_config("no-such-config")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = 'x'\n[generate]\nepisodes = 3\n[prior]\nhiden = 3\n")
    with pytest.raises(ValueError, match="'prior.hiden'"):
        load_config(bad)
    broken = tmp_path / "broken.toml"
    broken.write_text("name = \n")
    with pytest.raises(ValueError, match="broken.toml"):
        load_config(broken)
    assert dataclasses.is_dataclass(cfg.sim)


def test_a_config_file_names_what_it_sets_or_the_config_it_starts_from(tmp_path):
    # An empty or partial file would otherwise run the defaults (the paper's 31,034 episodes): refused, naming it.
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    with pytest.raises(ValueError, match=r"empty.toml sets no name and no generate.episodes.*base = \"smoke\""):
        load_config(empty)
    partial = tmp_path / "partial.toml"
    partial.write_text("name = 'mine'\n[train_prior]\nsteps = 5\n")
    with pytest.raises(ValueError, match="partial.toml sets no generate.episodes"):
        load_config(partial)
    # With a base, the file's keys go onto the base's; the run gets the file's own name (never the base's folder).
    derived = tmp_path / "derived.toml"
    derived.write_text("base = 'smoke'\n[generate]\nepisodes = 6\n[train_prior]\nsteps = 5\n")
    cfg, smoke = load_config(derived), load_config("smoke")
    assert (cfg.name, cfg.generate.episodes, cfg.train_prior.steps) == ("derived", 6, 5)
    assert cfg.template == smoke.template and cfg.train_prior.batch_size == smoke.train_prior.batch_size
    assert cfg.generate.shard_size == smoke.generate.shard_size  # a table merges key by key
    # A base that is a file beside it, a chain, a loop.
    (tmp_path / "top.toml").write_text("base = 'derived.toml'\nname = 'top'\n")
    assert load_config(tmp_path / "top.toml").generate.episodes == 6
    (tmp_path / "loop.toml").write_text("base = 'loop.toml'\n")
    with pytest.raises(ValueError, match="leads back to itself"):
        load_config(tmp_path / "loop.toml")
    (tmp_path / "lost.toml").write_text("base = 'no-such'\n")
    with pytest.raises(FileNotFoundError, match="lost.toml: base 'no-such'"):
        load_config(tmp_path / "lost.toml")


def test_a_config_of_random_bytes_is_named(tmp_path):
    junk = tmp_path / "junk.toml"
    junk.write_bytes(bytes(range(128, 256)) * 3)
    with pytest.raises(ValueError, match=r"config .*junk.toml is not a TOML file \(not UTF-8 text\)"):
        load_config(junk)


@pytest.mark.parametrize("table, line, message", [
    ("ddpm", 'target_scale = "fitted"', "config key 'ddpm.target_scale' was removed: the DiT-DDPM's targets are "
                                        "always dQ / ddpm.disp_scale"),
    ("residual", 'prediction = "preconditioned"', "config key 'residual.prediction' = 'preconditioned' was removed: "
                                                  'use "sample"'),
    ("residual", 'flow_loss = "balanced"', "config key 'residual.flow_loss' = 'balanced' was removed: use "
                                           '"endpoint"'),
])
def test_a_config_naming_a_removed_option_is_refused_with_what_to_use_instead(tmp_path, table, line, message):
    path = tmp_path / "old.toml"
    path.write_text(f"base = 'smoke'\n[{table}]\n{line}\n")
    with pytest.raises(ValueError) as refused:
        load_config(path)
    assert str(refused.value).startswith(message) and "\n" not in str(refused.value)
    with pytest.raises(ValueError, match=message.split(":")[0]):
        load_config("smoke", [f"{table}.{line.replace(' ', '')}"])               # the same as an override


def test_the_removed_ddpm_scale_set_to_todays_behaviour_is_dropped(tmp_path):
    path = tmp_path / "fixed.toml"
    path.write_text("base = 'smoke'\n[ddpm]\ntarget_scale = \"fixed\"\n")
    assert load_config(path).ddpm == load_config("smoke").ddpm
    recorded = config_to_dict(load_config("smoke"))                              # as published checkpoints record it
    recorded["ddpm"]["target_scale"] = "fixed"
    assert dataclass_from_dict(ExperimentConfig, recorded) == load_config("smoke")
