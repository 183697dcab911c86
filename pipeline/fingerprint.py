"""What made an artifact, and whether it matches the config and inputs it is about to be used with.

Every artifact of a run records a fingerprint: the config settings its stage reads (`settings`, flat dotted keys)
and the identity of the artifacts it was made from (`inputs`: the split's key, the sha256 of a checkpoint file, ...).
`differences` turns two fingerprints into the lines a refusal shows ("prior.hidden: 16 in the config, 32 in ...").
Each stage names what it reads beside its own code: the raw dataset and the split (pipeline.run, recorded through
the dataset layer as manifest `params` and split.json `params`), the training stages (pipeline.training_stages,
`train_settings`), and the stages after training (pipeline.evaluation_stages, `SWEEP_KEYS` ...).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from pipeline.config import REMOVED_KEYS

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


def section_settings(config: dict, section: str, keys: tuple[str, ...]) -> dict[str, Any]:
    """The experiment seed and the `keys` of one config `section`, flat: the settings of a stage that reads them."""
    return flatten({"seed": config["seed"], section: {k: config[section][k] for k in keys}})


def split_key(split_dir: str | Path) -> str:
    """Identity of a split: its params (fractions, stride, seed, and the raw data's generation key)."""
    from clothsim.fileio import read_json

    meta = read_json(Path(split_dir) / "split.json", "split description")
    return digest({"params": meta.get("params"), "template_hash": meta.get("template_hash")})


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
    lines = [f"{k}: {shown(expected.get(k))} {ours}, {shown(recorded.get(k))} in {what}" for k in keys[:limit]]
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


def shown(value: Any) -> str:
    """A value as a difference line shows it: unset, "", its JSON, or a sha256's head."""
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
