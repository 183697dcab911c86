"""Experiment configuration: the layers' frozen dataclasses composed into one `ExperimentConfig`.

Each layer owns the dataclass of its own component (SimConfig in clothsim, the models' in models, ...); this module
only composes them, loads `configs/*.toml` with `--set key.sub=value` overrides and turns dicts back into dataclasses
(checkpoints store the config as a dict). The dict -> dataclass builder is generic: it reads the field types, so a
layer can add a field without touching this file.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import tomllib

from clothsim.config import SimConfig
from dataset.config import GenerateConfig, SplitConfig
from models.ddpm import DDPMConfig
from models.mesh_prior import MeshPriorConfig
from models.residual_dit import ResidualDiTConfig
from pipeline.evaluation_config import EvalConfig
from pipeline.trainer import TrainConfig

T = TypeVar("T")

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
CONFIGS: dict[str, Path] = {name: CONFIG_DIR / f"{name}.toml" for name in ("smoke", "cpu", "h100", "paper")}
# Options removed from the models (measured without gain, docs/model-options.md): a config that sets one is refused
# in one line with what to use instead. A removed key maps to (the value whose behaviour is now the only one, the
# advice); set to that value, as published checkpoints record it, the key is dropped (and pipeline.fingerprint
# compares an artifact recording it as one recording nothing).
REMOVED_KEYS: dict[str, tuple[Any, str]] = {
    "ddpm.target_scale": ("fixed", "the DiT-DDPM's targets are always dQ / ddpm.disp_scale (UniClothDiff's fixed "
                                   "scale, results/cpu/RUN.md); delete the key"),
}
REMOVED_VALUES: dict[tuple[str, str], str] = {
    ("residual.prediction", "preconditioned"): 'use "sample" (the configs\') or "velocity" (the paper\'s); '
                                               "results/studies/flow-head.md",
    ("residual.flow_loss", "balanced"): 'use "endpoint" (the configs\') or "velocity" (the paper\'s); '
                                        "results/studies/flow-head.md",
}


# ------------------------------------------------------------------------------------------------
#                                      Experiment config
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TemplateConfig:
    """Which cloth mesh the experiment simulates and learns on: a grid, or an OBJ/PLY file when `path` is set."""

    nx: int = 40                    # vertices along x (SoftGym's ClothFoldDiagonal: 40 x 40)
    ny: int = 40
    spacing: float = 0.00625        # metres between grid neighbours (SoftGym particle spacing)
    path: str = ""                  # OBJ/PLY template instead of the grid

    def validate(self) -> None:
        if not self.path and (self.nx < 2 or self.ny < 2 or not self.spacing > 0):
            raise ValueError(f"template grid needs nx, ny >= 2 and spacing > 0, got {self.nx}, {self.ny}, "
                             f"{self.spacing}")


def make_template(cfg: TemplateConfig):
    """The clothsim Template the config describes."""
    from clothsim.template import grid_template, load_template

    return load_template(cfg.path) if cfg.path else grid_template(cfg.nx, cfg.ny, cfg.spacing)


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything one experiment (`runs/<name>/`) needs, from the simulator to the evaluation."""

    name: str = "experiment"
    seed: int = 0
    device: str = "cpu"
    run_dir: str = ""               # "" = runs/<name>
    template: TemplateConfig = field(default_factory=TemplateConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    generate: GenerateConfig = field(default_factory=GenerateConfig)
    split: SplitConfig = field(default_factory=SplitConfig)
    prior: MeshPriorConfig = field(default_factory=MeshPriorConfig)
    residual: ResidualDiTConfig = field(default_factory=ResidualDiTConfig)
    ddpm: DDPMConfig = field(default_factory=DDPMConfig)
    train_prior: TrainConfig = field(default_factory=TrainConfig)
    train_residual: TrainConfig = field(default_factory=TrainConfig)
    train_ddpm: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def train_config(self, kind: str) -> TrainConfig:
        if kind not in ("prior", "residual", "ddpm"):
            raise ValueError(f"unknown model kind {kind!r}; expected prior, residual or ddpm")
        return getattr(self, f"train_{kind}")


def run_dir_for(cfg: ExperimentConfig, override: str | Path | None = None) -> Path:
    """The run directory: an explicit override, else the config's `run_dir`, else runs/<name>."""
    if override is not None:
        return Path(override)
    return Path(cfg.run_dir) if cfg.run_dir else Path("runs") / cfg.name


# ------------------------------------------------------------------------------------------------
#                                      dict <-> dataclass
# ------------------------------------------------------------------------------------------------

def config_to_dict(cfg: Any) -> dict:
    """A dataclass config as plain nested dicts (tuples stay tuples; TOML/JSON turn them into lists)."""
    return dataclasses.asdict(cfg)


def dataclass_from_dict(cls: type[T], data: dict, prefix: str = "", base: T | None = None) -> T:
    """Build a (nested, frozen) dataclass from a dict; keys not given keep the defaults.

    The defaults of a nested table are those of the enclosing default instance (so `[ddpm.backbone]` with one key
    changes that key of DDPMConfig's own default backbone, not of a bare DiTConfig()). Unknown keys and wrongly
    typed values raise ValueError naming the full dotted key, so a typo never passes silently; so do removed
    options (REMOVED_KEYS, REMOVED_VALUES).
    """
    if not isinstance(data, dict):
        raise ValueError(f"{prefix or 'config'} must be a table, got {type(data).__name__}")
    if base is None:
        try:
            base = cls()
        except TypeError:  # a field without default: build from the given keys only
            base = None
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    kwargs = {}
    for key, value in data.items():
        dotted = f"{prefix}.{key}" if prefix else key
        if key not in names:
            if dotted in REMOVED_KEYS:
                kept, advice = REMOVED_KEYS[dotted]
                if value == kept:
                    continue
                raise ValueError(f"config key {dotted!r} was removed: {advice}")
            raise ValueError(f"unknown config key {dotted!r} (valid: {', '.join(sorted(names))})")
        if isinstance(value, str) and (dotted, value) in REMOVED_VALUES:
            raise ValueError(f"config key {dotted!r} = {value!r} was removed: {REMOVED_VALUES[dotted, value]}")
        kwargs[key] = _coerce(hints[key], value, dotted, getattr(base, key, None))
    try:
        return dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)
    except TypeError as exc:
        raise ValueError(f"{prefix or 'config'}: {exc}") from None


def _coerce(tp: Any, value: Any, dotted: str, base: Any = None) -> Any:
    """`value` converted to the annotated type `tp`, or ValueError naming `dotted`."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return dataclass_from_dict(tp, value, dotted, base if isinstance(base, tp) else None)
    if origin in (typing.Union, types.UnionType):
        errors = []
        for option in typing.get_args(tp):
            if option is type(None):
                if value is None:
                    return None
                continue
            try:
                return _coerce(option, value, dotted)
            except ValueError as exc:
                errors.append(str(exc))
        raise ValueError(errors[0] if errors else f"config key {dotted!r} must not be None")
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise ValueError(f"config key {dotted!r} must be one of {typing.get_args(tp)}, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"config key {dotted!r} must be a list, got {value!r}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, f"{dotted}[{i}]") for i, v in enumerate(value))
        if args and len(args) != len(value):
            raise ValueError(f"config key {dotted!r} must have {len(args)} entries, got {len(value)}")
        return tuple(_coerce(a, v, f"{dotted}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ValueError(f"config key {dotted!r} must be a bool, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"config key {dotted!r} must be an int, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"config key {dotted!r} must be a float, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ValueError(f"config key {dotted!r} must be a string, got {value!r}")
        return value
    raise ValueError(f"config key {dotted!r} has an unsupported type {tp!r}")


# ------------------------------------------------------------------------------------------------
#                                      TOML files and overrides
# ------------------------------------------------------------------------------------------------

def parse_override(text: str) -> tuple[list[str], Any]:
    """`a.b.c=value` -> (["a", "b", "c"], value); the value in TOML literal syntax, a bare word as a string."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ValueError(f"override {text!r} must look like key.sub=value")
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw  # `--set device=cuda` without TOML quotes
    return key.split("."), value


def apply_overrides(data: dict, overrides: list[str] | tuple[str, ...]) -> dict:
    """A copy of the nested dict `data` with each `key.sub=value` override set (tables created on the way)."""
    data = _deep_copy(data)
    for text in overrides:
        path, value = parse_override(text)
        node = data
        for i, part in enumerate(path[:-1]):
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ValueError(f"override {text!r}: {'.'.join(path[: i + 1])!r} is a value, not a table")
            node = child
        node[path[-1]] = value
    return data


def _deep_copy(data: dict) -> dict:
    return {k: _deep_copy(v) if isinstance(v, dict) else v for k, v in data.items()}


def resolve_config_path(name_or_path: str | Path) -> Path:
    """A registry name (smoke, h100, paper) or a path to a TOML file."""
    if str(name_or_path) in CONFIGS:
        return CONFIGS[str(name_or_path)]
    path = Path(name_or_path)
    if not path.is_file():
        raise FileNotFoundError(f"config {str(name_or_path)!r} is neither a registry name "
                                f"({', '.join(CONFIGS)}) nor a TOML file")
    return path


# What a config file must set itself unless it names a `base` to start from: without them a file would silently run
# the defaults (the paper's 31,034 episodes of the 40 x 40 cloth) into runs/experiment.
REQUIRED_KEYS = (("name",), ("generate", "episodes"))


def read_config_file(path: Path, seen: tuple[Path, ...] = ()) -> dict:
    """A config file's tables, merged onto those of its `base` (a registry name or a path relative to the file)
    when it names one; a file without a base must set REQUIRED_KEYS. One line naming the file otherwise."""
    try:
        data = tomllib.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError:
        raise ValueError(f"config {path} is not a TOML file (not UTF-8 text)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"config {path} is not valid TOML: {exc}") from None
    base = data.pop("base", None)
    if base is None:
        missing = [".".join(key) for key in REQUIRED_KEYS if _lookup(data, key) is None]
        if missing:
            raise ValueError(f"config {path} sets no {' and no '.join(missing)}: name a config to start from "
                             f"(base = \"smoke\", or {', '.join(c for c in CONFIGS if c != 'smoke')} or a path) or set "
                             f"them, rather than run the defaults (the paper's data set)")
        return data
    if not isinstance(base, str) or not base:
        raise ValueError(f"config {path}: base must be a config name or a TOML path, got {base!r}")
    base_path = CONFIGS.get(base) or (path.parent / base)
    if base_path.resolve() in seen or base_path.resolve() == path.resolve():
        raise ValueError(f"config {path}: base {base!r} leads back to itself")
    if not base_path.is_file():
        raise FileNotFoundError(f"config {path}: base {base!r} is neither a registry name ({', '.join(CONFIGS)}) "
                                f"nor a TOML file beside it")
    merged = _merge(read_config_file(base_path, (*seen, path.resolve())), data)
    if "name" not in data:  # its own run directory, never the base's
        merged["name"] = path.stem
    return merged


def _lookup(data: dict, key: tuple[str, ...]):
    for part in key:
        if not isinstance(data, dict) or part not in data:
            return None
        data = data[part]
    return data


def _merge(base: dict, top: dict) -> dict:
    """`top`'s tables over `base`'s, key by key (a value in `top` wins; tables merge)."""
    out = _deep_copy(base)
    for key, value in top.items():
        out[key] = _merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def load_config(name_or_path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> ExperimentConfig:
    """Load `configs/<name>.toml` (or a path, merged onto its `base`), apply `--set` overrides, build and validate
    the config."""
    path = resolve_config_path(name_or_path)
    data = read_config_file(path)
    cfg = dataclass_from_dict(ExperimentConfig, apply_overrides(data, list(overrides)))
    validate_config(cfg)
    return cfg


def validate_config(cfg: Any) -> None:
    """Call `validate()` on every component config that defines one."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            validate_config(value)
    validate = getattr(cfg, "validate", None)
    if callable(validate):
        validate()
