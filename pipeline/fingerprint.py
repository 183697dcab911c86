"""What made an artifact, and whether it matches the config and inputs it is about to be used with.

Every artifact of a run records a fingerprint: the config settings its stage reads (`settings`, flat dotted keys)
and the identity of the artifacts it was made from (`inputs`: the split's key, the sha256 of a checkpoint file, ...).
`differences` turns two fingerprints into the lines a refusal shows ("prior.hidden: 16 in the config, 32 in ...").
The raw dataset and the split record theirs through the dataset layer (manifest `params`, split.json `params`).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from dataset.windows import H_FUTURE, K_HIST
from pipeline.config import REMOVED_KEYS

# Train-config keys that change what is logged or how fast, not the weights: never a reason to retrain.
OBSERVATION_KEYS = ("log_every", "ckpt_every", "val_every", "val_batches", "compile", "compile_scope", "compile_mode",
                    "cache_prior", "cuda_graph")
MODEL_SECTION = {"prior": "prior", "residual": "residual", "ddpm": "ddpm"}
# Eval keys each evaluation stage reads (with the experiment seed); the rest of `eval` cannot change its result.
SWEEP_KEYS = ("sweep_split", "sweep_horizon", "sweep_max_episodes", "gammas", "lambdas", "balanced_global_weight",
              "batch_size", "start_frame", "residual_steps")
EVALUATE_KEYS = ("split", "horizons", "max_episodes", "batch_size", "start_frame", "residual_steps", "ddpm_steps",
                 "sampling_seeds")
NFE_KEYS = ("split", "horizons", "nfe_grid", "batch_size", "start_frame")
REPORT_KEYS = ("split", "figure_episodes_per_task", "snapshots", "start_frame", "residual_steps", "ddpm_steps")
EVAL_STAGE_KEYS = {"sweep": SWEEP_KEYS, "evaluate": EVALUATE_KEYS, "nfe": NFE_KEYS, "report": REPORT_KEYS}
# Settings added after artifacts had recorded their fingerprints: an artifact that records no value for one was made
# before it existed, i.e. with the value here (the behaviour of that time), and is compared as such.
LATER_SETTINGS: dict[str, Any] = {"prior.grasp_context": False, "residual.prediction": "velocity",
                                  "residual.sample_tau_floor": 0.05, "residual.flow_loss": "velocity",
                                  "residual.tau_sampling": "uniform", "residual.tau_logit_mean": 0.0,
                                  "residual.tau_logit_std": 1.0, "ddpm.prediction": "epsilon",
                                  "train_prior.init_from": "", "train_residual.init_from": "",
                                  "train_ddpm.init_from": "", "eval.sampling_seeds": []}
# Settings removed from the config, with the value whose behaviour is now the only one: an artifact that records
# that value is compared as one that records nothing; any other value it records is a difference.
REMOVED_SETTINGS: dict[str, Any] = {key: kept for key, (kept, _) in REMOVED_KEYS.items()}


# ------------------------------------------------------------------------------------------------
#                                      Settings and digests
# ------------------------------------------------------------------------------------------------

def flatten(data: Any, prefix: str = "") -> dict[str, Any]:
    """Nested dicts -> {"a.b.c": value}; tuples become lists (the JSON form every artifact stores)."""
    if not isinstance(data, dict):
        return {prefix: json.loads(json.dumps(data))}
    out: dict[str, Any] = {}
    for key, value in data.items():
        out.update(flatten(value, f"{prefix}.{key}" if prefix else str(key)))
    return out


def digest(data: Any) -> str:
    """sha256 of the canonical JSON of `data`."""
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()


_FILE_DIGESTS: dict[tuple[str, int, int, int], str] = {}


def file_digest(path: str | Path) -> str:
    """sha256 of a file's bytes (cached per path, inode, size and mtime: a checkpoint is hashed once per process;
    an atomic rewrite is a new inode)."""
    path = Path(path)
    stat = path.stat()
    key = (str(path.resolve()), stat.st_ino, stat.st_size, stat.st_mtime_ns)
    if key not in _FILE_DIGESTS:
        sha = hashlib.sha256()
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                sha.update(block)
        _FILE_DIGESTS[key] = sha.hexdigest()
    return _FILE_DIGESTS[key]


def train_settings(config: dict, kind: str) -> dict[str, Any]:
    """The settings that determine a trained `kind` model: the seed, its model section and its training config."""
    train = {k: v for k, v in config[f"train_{kind}"].items() if k not in OBSERVATION_KEYS}
    return flatten({"seed": config["seed"], MODEL_SECTION[kind]: config[MODEL_SECTION[kind]], f"train_{kind}": train})


def eval_settings(config: dict, stage: str) -> dict[str, Any]:
    """The settings that determine the sweep, the evaluation or the report."""
    keys = EVAL_STAGE_KEYS[stage]
    return flatten({"seed": config["seed"], "eval": {k: config["eval"][k] for k in keys}})


def split_key(split_dir: str | Path) -> str:
    """Identity of a split: its params (fractions, stride, seed, and the raw data's generation key)."""
    from clothsim.fileio import read_json

    meta = read_json(Path(split_dir) / "split.json", "split description")
    return digest({"params": meta.get("params"), "template_hash": meta.get("template_hash")})


def expected_split_params(cfg, generation_key: str) -> dict:
    """The split.json params `dataset.split.split` records for the config's split of the raw data `generation_key`."""
    s = cfg.split
    return {"fractions": [float(f) for f in s.fractions], "stride": int(s.stride), "seed": int(s.seed), "K": K_HIST,
            "H": H_FUTURE, "source_generation_key": generation_key}


def expected_generation_params(cfg) -> dict:
    """The manifest params `dataset.generate.generate` records for the config's generate/sim/template sections."""
    from dataset.config import validate_tasks
    from dataset.generate import generation_params
    from pipeline.config import make_template

    g = cfg.generate
    return generation_params(g.episodes, g.seed, validate_tasks(g.tasks or None), g.shard_size, g.max_attempts,
                             cfg.sim, make_template(cfg.template))


# ------------------------------------------------------------------------------------------------
#                                      Comparing
# ------------------------------------------------------------------------------------------------

def differences(expected: dict[str, Any], recorded: dict[str, Any], what: str, ours: str = "in the config",
                limit: int = 4) -> list[str]:
    """'key: A in the config, B in <what>' for each flat key that differs (at most `limit`, then 'and N more');
    a key of LATER_SETTINGS that `recorded` lacks stands for its value there, a key of REMOVED_SETTINGS that
    `expected` lacks for its value in `expected`."""
    recorded = {**{k: v for k, v in LATER_SETTINGS.items() if k in expected}, **recorded}
    expected = {**{k: v for k, v in REMOVED_SETTINGS.items() if k in recorded}, **expected}
    keys = sorted(k for k in set(expected) | set(recorded) if expected.get(k) != recorded.get(k))
    lines = [f"{k}: {_show(expected.get(k))} {ours}, {_show(recorded.get(k))} in {what}" for k in keys[:limit]]
    if len(keys) > limit:
        lines.append(f"and {len(keys) - limit} more")
    return lines


def fingerprint_differences(expected: dict, recorded: dict | None, what: str) -> list[str]:
    """Why an artifact recording fingerprint `recorded` ({settings, inputs}) does not match `expected`."""
    if not isinstance(recorded, dict):
        return [f"{what} records no fingerprint (made by an older version)"]
    return (differences(expected["settings"], recorded.get("settings") or {}, what)
            + differences(flatten(expected["inputs"], "inputs"), flatten(recorded.get("inputs") or {}, "inputs"), what,
                          ours="now"))


def _show(value: Any) -> str:
    if value is None:
        return "unset"
    if value == "":
        return '""'
    text = json.dumps(value) if not isinstance(value, str) else value
    return text[:12] + "..." if isinstance(value, str) and len(value) == 64 else text  # a sha256: its head


def check_template(cfg_template, data_template, where: Path) -> None:
    """ValueError unless the config's template is the one the data was made with (same vertices and faces)."""
    from pipeline.config import make_template

    own = make_template(cfg_template)
    if own.template_hash() == data_template.template_hash():
        return
    asked = f"{cfg_template.nx} x {cfg_template.ny} grid" if not cfg_template.path else str(cfg_template.path)
    raise ValueError(f"the config's template ({asked}, {own.num_vertices} vertices) is not the one the data at "
                     f"{where} was made with ({data_template.num_vertices} vertices, hash "
                     f"{data_template.template_hash()[:12]}...); use the config the data was made with")


def checkpoint_mismatches(ckpt: dict, path: Path, kind: str, inputs: dict[str, str],
                          config: dict | None = None, out_of_sample: bool = False) -> list[str]:
    """Why a `kind` checkpoint does not belong to a run whose inputs are `inputs` (the split's key, for the
    residual the prior file's sha256) and, when `config` is given, whose settings are this config's.
    `out_of_sample` (an evaluation of weights on data they were not trained on) accepts another split."""
    recorded = ckpt.get("inputs")
    if not isinstance(recorded, dict):
        return [f"{path} records no fingerprint of the data it was trained on (an older checkpoint)"]
    reasons = []
    if recorded.get("split") != inputs["split"] and not out_of_sample:
        reasons.append(f"{path} was trained on another split of the data than this run's data/splits (`mpd evaluate "
                       f"--out-of-sample` evaluates it on them)")
    if kind == "residual" and recorded.get("prior") != inputs.get("prior"):
        reasons.append(f"{path} was trained on another prior (sha256 {_show(recorded.get('prior'))}) than the "
                       f"run's checkpoints/prior/last.pt ({_show(inputs.get('prior'))})")
    if config is not None:
        reasons += differences(train_settings(config, kind), train_settings(ckpt["config"], kind), str(path))
    return reasons


def model_mismatches(ckpt: dict, path: Path, kind: str, config: dict) -> list[str]:
    """Why a `kind` checkpoint is not a model of the config's model settings (its `prior`, `residual` or `ddpm`
    section): what a warm start checks beyond the template and the weights' shapes."""
    section = MODEL_SECTION[kind]
    recorded = (ckpt.get("config") or {}).get(section)
    if not isinstance(recorded, dict):
        return [f"{path} records no {section} settings (an older checkpoint)"]
    return differences(flatten(config[section], section), flatten(recorded, section), str(path))


def check_checkpoint_inputs(ckpt: dict, path: Path, kind: str, inputs: dict[str, str],
                            config: dict | None = None, out_of_sample: bool = False) -> None:
    """ValueError (one line) naming every `checkpoint_mismatches` reason."""
    reasons = checkpoint_mismatches(ckpt, path, kind, inputs, config, out_of_sample)
    if reasons:
        raise ValueError(f"{'; '.join(reasons)}: use the config it was trained with, or retrain it "
                         f"(`mpd train {kind} --force`)")
