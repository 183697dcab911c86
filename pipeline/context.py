"""One run directory opened for evaluation (`RunContext`), and the trained models of a run directory.

What the stages after training (pipeline.evaluation_stages), the NFE study (pipeline.nfe) and the report
(pipeline.report) share: the config, the device, the split's template and mesh graph, and each trained model loaded
once (`ModelCache`, through pipeline.training_stages.load_trained, which refuses a checkpoint of another kind,
template, split or prior).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from clothsim.tasks import TASK_NAMES
from pipeline.config import ExperimentConfig, config_to_dict, load_config, run_dir_for
from pipeline.damaged_data import naming_damaged_chunks
from pipeline.distributed import device_name, use_tensor_cores
from pipeline.evaluation_config import SPLITS
from pipeline.fingerprint import check_template, file_digest, split_key
from pipeline.predictors import MODEL_NAMES, REQUIRED_CHECKPOINTS, build_predictor
from pipeline.rollout import select_episodes
from pipeline.training_stages import checkpoint_path, load_trained

# ------------------------------------------------------------------------------------------------
#                                      The trained models of a run directory
# ------------------------------------------------------------------------------------------------

def trained_kinds(run_dir: Path) -> set[str]:
    """Stages whose exported checkpoint exists."""
    return {kind for kind in ("prior", "residual", "ddpm") if checkpoint_path(run_dir, kind).is_file()}


def require_checkpoints(run_dir: Path, model: str) -> None:
    """FileNotFoundError naming the first checkpoint `model` needs that is missing."""
    if model not in MODEL_NAMES:
        raise ValueError(f"unknown model {model!r}; choose one of {', '.join(MODEL_NAMES)}")
    for kind in REQUIRED_CHECKPOINTS[model]:
        path = checkpoint_path(run_dir, kind)
        if not path.is_file():
            raise FileNotFoundError(f"model {model!r} needs the {kind} checkpoint {path}; run `mpd train {kind}` first")


class ModelCache:
    """Loads each trained model of a run once. pipeline.training_stages.load_trained refuses another kind, template
    or split (another split accepted when `out_of_sample`), a residual of another prior, and (given `config`) a
    checkpoint trained with other settings than it."""

    def __init__(self, run_dir: Path, device: str | torch.device, graph, config=None, out_of_sample: bool = False):
        self.run_dir, self.device, self.graph, self.config = Path(run_dir), torch.device(device), graph, config
        self.out_of_sample = out_of_sample
        self._models: dict[str, nn.Module] = {}

    def get(self, kind: str) -> nn.Module:
        if kind not in self._models:
            path = checkpoint_path(self.run_dir, kind)
            if not path.is_file():
                raise FileNotFoundError(f"no {kind} checkpoint at {path}; run `mpd train {kind}` first")
            self._models[kind] = load_trained(self.run_dir, kind, self.device, ema=True, graph=self.graph,
                                              config=self.config, out_of_sample=self.out_of_sample)
        return self._models[kind]


# ------------------------------------------------------------------------------------------------
#                                      Run context
# ------------------------------------------------------------------------------------------------

@dataclass
class RunContext:
    """One run directory opened for evaluation: config, device, template, mesh graph, trained models.
    `out_of_sample`: its models may have been trained on another split of the data (`mpd evaluate --out-of-sample`)."""

    cfg: ExperimentConfig
    run_dir: Path
    device: torch.device
    out_of_sample: bool = False
    _template: object = field(default=None, repr=False)
    _graph: object = field(default=None, repr=False)
    _models: ModelCache | None = field(default=None, repr=False)

    @property
    def split_dir(self) -> Path:
        return self.run_dir / "data" / "splits"

    @property
    def results_dir(self) -> Path:
        return self.run_dir / "results"

    def split_path(self, split: str) -> Path:
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
        path = self.split_dir / f"{split}.zarr"
        if not path.exists():
            raise FileNotFoundError(f"no {split} split at {path}; run `mpd split` (or `mpd run`) first")
        return path

    @property
    def template(self):
        if self._template is None:
            from dataset.loader import load_split_template

            if not self.split_dir.is_dir():
                raise FileNotFoundError(f"no split directory {self.split_dir}; run `mpd split` (or `mpd run`) first")
            template = load_split_template(self.split_dir)
            check_template(self.cfg.template, template, self.split_dir)
            self._template = template
        return self._template

    @property
    def graph(self):
        if self._graph is None:
            from models.graph import MeshGraph

            self._graph = MeshGraph.from_template(self.template, self.device)
        return self._graph

    @property
    def models(self) -> ModelCache:
        if self._models is None:
            self._models = ModelCache(self.run_dir, self.device, self.graph, self.cfg, self.out_of_sample)
        return self._models

    def split_tasks(self, split: str) -> np.ndarray:
        """(E,) task id of every episode row of the split, read without loading positions."""
        return self._episode_dataset(split).tasks

    def split_episode_ids(self, split: str) -> np.ndarray:
        return np.asarray(self._episode_dataset(split).episode_ids, dtype=np.int64)

    def episodes(self, split: str, max_episodes: int = 0, rows=None) -> dict[str, torch.Tensor]:
        """Episode `rows` of the split (default: a task-balanced subset of `max_episodes`, 0 = all) on the device."""
        path = self.split_path(split)
        dataset = self._episode_dataset(split)
        if len(dataset) == 0:
            raise ValueError(f"the {split} split has no episodes")
        if rows is None and max_episodes:
            rows = select_episodes(dataset.tasks, max_episodes, len(TASK_NAMES))
        with naming_damaged_chunks(path):
            return dataset.as_tensors(self.device, rows=rows)

    def _episode_dataset(self, split: str):
        """The split's EpisodeDataset (its episode ids and tasks read; positions only when asked for)."""
        from dataset.loader import EpisodeDataset

        path = self.split_path(split)
        with naming_damaged_chunks(path):
            return EpisodeDataset(path)

    def predictor(self, model: str, gamma: float | None = None, lam: float | None = None,
                  episodes: dict[str, torch.Tensor] | None = None):
        require_checkpoints(self.run_dir, model)
        return build_predictor(model, self.models, self.graph, gamma=gamma, lam=lam,
                               residual_steps=self.cfg.eval.residual_steps, ddpm_steps=self.cfg.eval.ddpm_steps,
                               episodes=episodes)

    def model_inputs(self, kinds) -> dict:
        """The split's key and the sha256 of each of `kinds`' checkpoints: the inputs of a stage that rolls them out
        (pipeline.evaluation_stages names which kinds and what else it reads)."""
        return {"split": split_key(self.split_dir), **{k: file_digest(checkpoint_path(self.run_dir, k)) for k in kinds}}

    def provenance(self) -> dict:
        """What every artifact records: config (as a dict), seed, where and when."""
        return {"config": config_to_dict(self.cfg), "config_name": self.cfg.name, "seed": self.cfg.seed,
                "run_dir": str(self.run_dir), "device": str(self.device), "device_name": device_name(self.device),
                "created": time.strftime("%Y-%m-%dT%H:%M:%S")}


def resolve_device(device: str | None, cfg: ExperimentConfig) -> torch.device:
    name = device or cfg.device
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise ValueError(f"unknown device {name!r}; use cpu, cuda or cuda:N") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} requested but CUDA is not available")
    use_tensor_cores(dev)
    return dev


def open_run(config: str | ExperimentConfig, overrides: list[str] | tuple[str, ...] = (),
             run_dir: Path | str | None = None, device: str | None = None, out_of_sample: bool = False) -> RunContext:
    cfg = config if isinstance(config, ExperimentConfig) else load_config(config, list(overrides))
    cfg.eval.validate()
    return RunContext(cfg, run_dir_for(cfg, run_dir), resolve_device(device, cfg), out_of_sample)
