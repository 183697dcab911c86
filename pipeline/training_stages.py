"""Training stages: the mesh prior, the Residual DiT on top of the frozen prior, and the DiT-DDPM baseline.

Reads `<run>/data/splits/` and writes `<run>/checkpoints/<kind>/{last.pt,resume.pt,metrics.jsonl}` (DESIGN.md,
Workspace). `load_trained` is the one way a trained model comes back (template hash and kind checked).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from clothsim.fileio import require_free_space
from dataset.loader import WindowDataset, load_split_template, load_stats
from dataset.progress import ProgressLines, on_terminal
from models.ddpm import DiTDDPM
from models.decoder import future_displacements
from models.graph import MeshGraph
from models.mesh_prior import MeshPriorGNN
from models.residual_dit import ResidualDiT
from pipeline.checkpoint import MODEL_KINDS, load_file, load_model_checkpoint
from pipeline.config import ExperimentConfig, config_to_dict, dataclass_from_dict
from pipeline.damaged_data import naming_damaged_chunks
from pipeline.distributed import DistContext, cleanup_distributed, init_distributed
from pipeline.fingerprint import check_template, differences, digest, file_digest, flatten, shown, split_key
from pipeline.learning import origin_nodes
from pipeline.trainer import Batch, GlobalBatchSampler, batch_to_device, train

STAGE_SEED_OFFSET = {"prior": 0, "residual": 1, "ddpm": 2}  # distinct data order / noise streams per stage


# ------------------------------------------------------------------------------------------------
#                                      Paths
# ------------------------------------------------------------------------------------------------

def splits_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / "data" / "splits"


def checkpoint_dir(run_dir: str | Path, kind: str) -> Path:
    return Path(run_dir) / "checkpoints" / kind


def checkpoint_path(run_dir: str | Path, kind: str) -> Path:
    """The exported checkpoint of a stage: <run>/checkpoints/<kind>/last.pt."""
    return checkpoint_dir(run_dir, kind) / "last.pt"


def is_trained(run_dir: str | Path, kind: str) -> bool:
    """True once the stage ran to its last step (what `mpd run` checks to skip it)."""
    path = checkpoint_path(run_dir, kind)
    if not path.is_file():
        return False
    return bool(load_file(path).get("finished", False))


def _require_splits(run_dir: Path) -> Path:
    splits = splits_dir(run_dir)
    for name in ("train.zarr", "val.zarr", "template.npz", "stats.json"):
        if not (splits / name).exists():
            raise FileNotFoundError(f"{splits / name} is missing: run `mpd generate` and `mpd split` "
                                    f"(or `mpd run`) for {run_dir} first")
    return splits


# ------------------------------------------------------------------------------------------------
#                                      What a trained model is made from
# ------------------------------------------------------------------------------------------------

# Train-config keys that change what is logged or how fast, not the weights: never a reason to retrain.
OBSERVATION_KEYS = ("log_every", "ckpt_every", "val_every", "val_batches", "compile", "compile_scope", "compile_mode",
                    "cache_prior", "cuda_graph")
MODEL_SECTION = {"prior": "prior", "residual": "residual", "ddpm": "ddpm"}


def train_settings(config: dict, kind: str) -> dict[str, Any]:
    """The settings that determine a trained `kind` model: the seed, its model section and its training config."""
    train = {k: v for k, v in config[f"train_{kind}"].items() if k not in OBSERVATION_KEYS}
    return flatten({"seed": config["seed"], MODEL_SECTION[kind]: config[MODEL_SECTION[kind]], f"train_{kind}": train})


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
        reasons.append(f"{path} was trained on another prior (sha256 {shown(recorded.get('prior'))}) than the "
                       f"run's checkpoints/prior/last.pt ({shown(inputs.get('prior'))})")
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


# ------------------------------------------------------------------------------------------------
#                                      Models
# ------------------------------------------------------------------------------------------------

def build_model(kind: str, exp_cfg: ExperimentConfig, graph: MeshGraph) -> nn.Module:
    """A freshly initialised model of `kind` for the template behind `graph`."""
    if kind == "prior":
        return MeshPriorGNN(exp_cfg.prior, graph)
    if kind == "residual":
        return ResidualDiT(exp_cfg.residual, graph)
    if kind == "ddpm":
        return DiTDDPM(exp_cfg.ddpm, graph)
    raise ValueError(f"unknown model kind {kind!r}; expected one of {', '.join(MODEL_KINDS)}")


def stage_inputs(run_dir: str | Path, kind: str) -> dict[str, str]:
    """What a `kind` model is trained on: the split's key, and for the residual the sha256 of the prior's file."""
    inputs = {"split": split_key(splits_dir(run_dir))}
    if kind == "residual":
        inputs["prior"] = file_digest(checkpoint_path(run_dir, "prior"))
    return inputs


def load_trained(run_dir: str | Path, kind: str, device: str | torch.device = "cpu", ema: bool = True,
                 graph: MeshGraph | None = None, config: ExperimentConfig | None = None,
                 out_of_sample: bool = False) -> nn.Module:
    """The trained `kind` model of a run in eval mode (EMA weights when kept and `ema`), built from the config
    stored in its checkpoint. Refuses a checkpoint of another kind, of another template or split than the run's, a
    residual trained on another prior than the run's, and (given `config`) one trained with other settings;
    `out_of_sample` (evaluating weights on data they were not trained on) accepts another split."""
    run_dir = Path(run_dir)
    if graph is None:
        graph = MeshGraph.from_template(load_split_template(splits_dir(run_dir)), device)
    ckpt, path = load_run_checkpoint(run_dir, kind, graph, config, out_of_sample)
    return model_from_checkpoint(ckpt, path, kind, graph, device, ema)


def load_run_checkpoint(run_dir: Path, kind: str, graph: MeshGraph, config: ExperimentConfig | None = None,
                        out_of_sample: bool = False) -> tuple[dict, Path]:
    """A run's `kind` checkpoint, loaded and checked as `load_trained` checks it, with its path."""
    path = checkpoint_path(run_dir, kind)
    ckpt = load_model_checkpoint(path, kind, graph.template_hash)
    inputs = stage_inputs(run_dir, kind)
    check_checkpoint_inputs(ckpt, path, kind, inputs, None if config is None else config_to_dict(config),
                            out_of_sample)
    return ckpt, path


def model_from_checkpoint(ckpt: dict, path: str | Path, kind: str, graph: MeshGraph,
                          device: str | torch.device = "cpu", ema: bool = True) -> nn.Module:
    """The `kind` model of a loaded checkpoint in eval mode, built from the config it stores (EMA weights when kept
    and `ema`). No check of what it was trained on: `load_trained` makes those for a run's checkpoints."""
    model = build_model(kind, dataclass_from_dict(ExperimentConfig, ckpt["config"]), graph.to(device))
    problem = weights_mismatch(checkpoint_weights(ckpt, path, ema), model, path, kind)
    if problem:
        raise ValueError(problem)
    model.load_state_dict(checkpoint_weights(ckpt, path, ema))
    return model.to(device).eval().requires_grad_(False)


def weights_mismatch(weights: dict, model: nn.Module, path: str | Path, kind: str) -> str | None:
    """Why the state dict `weights` from `path` cannot be loaded into `model` (missing, extra or differently shaped
    entries), in one line; None when it fits."""
    if not isinstance(weights, dict):
        return f"{path} holds no {kind} weights"
    reference = model.state_dict()
    wrong = sorted(set(reference) ^ set(weights)) + sorted(
        k for k in set(reference) & set(weights)
        if not torch.is_tensor(weights[k]) or tuple(weights[k].shape) != tuple(reference[k].shape))
    if not wrong:
        return None
    more = f" and {len(wrong) - 1} more" if len(wrong) > 1 else ""
    return f"{path} does not fit this {kind} model (another model or size): {wrong[0]}{more}"


def resume_mismatch(path: Path, kind: str, model: nn.Module) -> str | None:
    """Why `path` (a resume.pt) cannot continue a `kind` run of `model`: another kind's state, other weights, or a
    file that is not one (load_file's one line). None when it can."""
    try:
        state = load_file(path)
    except ValueError as exc:
        return str(exc)
    if state.get("kind") not in (kind, None):  # None: written before resume states recorded their kind
        return f"{path} holds the resume state of a {state.get('kind')!r} run, expected {kind!r}"
    return weights_mismatch(state.get("model"), model, path, kind)


def checkpoint_problems(run_dir: Path, kind: str, config: ExperimentConfig) -> list[str]:
    """What `mpd run` finds wrong with a stage's checkpoints before it skips or resumes them, as the stage's own
    commands would find it: a damaged or foreign file (another kind, template or model size), or one trained on
    other inputs or settings than this run's. [] = fit to use."""
    folder = checkpoint_dir(run_dir, kind)
    # Without the split's template (the split stage finds that) only what needs no model is checked.
    graph = (MeshGraph.from_template(load_split_template(splits_dir(run_dir)))
             if (splits_dir(run_dir) / "template.npz").is_file() else None)
    problems = []
    if (folder / "last.pt").is_file():
        path = folder / "last.pt"
        try:
            ckpt = load_model_checkpoint(path, kind, None if graph is None else graph.template_hash)
            problems += checkpoint_mismatches(ckpt, path, kind, stage_inputs(run_dir, kind), config_to_dict(config))
            if graph is not None:
                model_from_checkpoint(ckpt, path, kind, graph)
        except ValueError as exc:
            problems.append(str(exc))
    if (folder / "resume.pt").is_file() and graph is not None and not problems:
        problem = resume_mismatch(folder / "resume.pt", kind, build_model(kind, config, graph))
        problems += [problem] if problem else []
    return problems


def checkpoint_weights(ckpt: dict, path: str | Path, ema: bool = True) -> dict:
    """The state dict a loaded checkpoint's model is built from: its EMA weights where kept (and `ema`), else the
    model's; one line naming the file when it has neither (or only EMA weights and not `ema`)."""
    if ema and ckpt.get("ema") is not None:
        return ckpt["ema"]
    if ckpt.get("model") is not None:
        return ckpt["model"]
    if ckpt.get("ema") is not None:
        raise ValueError(f"checkpoint {path} keeps only EMA weights (export_ema_only); load it with ema=True")
    raise ValueError(f"checkpoint {path} holds no weights")


def warm_start(model: nn.Module, path: str | Path, kind: str, template_hash: str, config: dict | None = None,
               setting: str = "--init-from") -> dict:
    """Load the weights (EMA where kept) of a `kind` checkpoint of this template into `model`, in float32, and
    return the checkpoint. Given `config` (the experiment config as a dict), the checkpoint must also record the
    same model settings: weights of the same shapes can still belong to another model (another activation, other
    input features). `setting` names where the path came from in errors."""
    ckpt = load_model_checkpoint(path, kind, template_hash)
    reasons = [] if config is None else model_mismatches(ckpt, Path(path), kind, config)
    if reasons:
        raise ValueError(f"{setting} {path} does not fit this {kind} model: {'; '.join(reasons)}")
    weights = checkpoint_weights(ckpt, path)
    reference = model.state_dict()
    try:
        model.load_state_dict({k: v.to(reference[k].dtype) if k in reference else v for k, v in weights.items()})
    except RuntimeError as exc:  # another model size: name it in one line
        raise ValueError(f"{setting} {path} does not fit this {kind} model (another size?): "
                         f"{str(exc).splitlines()[0]}") from None
    return ckpt


# ------------------------------------------------------------------------------------------------
#                                      Warm starts: where from, and what the origin was
# ------------------------------------------------------------------------------------------------

CURVE_TIME_TOLERANCE_S = 1.0  # a metrics log is a checkpoint's own when it logged the checkpoint's step at its time


@dataclass(frozen=True)
class WarmStart:
    path: Path
    setting: str    # where the path came from: "--init-from" or "train_<kind>.init_from"


def warm_start_source(exp_cfg: ExperimentConfig, kind: str, init_from: str | Path | None, resume: bool,
                      out_dir: Path) -> WarmStart | None:
    """The checkpoint a new run of `kind` starts from: `--init-from`, else the config's train_<kind>.init_from.
    None for a run from scratch, and for a resume (its weights come back from resume.pt)."""
    if init_from is not None:
        if resume:
            raise ValueError("--resume continues a run exactly and --init-from starts a new one from weights: "
                             "pick one")
        if not Path(init_from).is_file():
            raise FileNotFoundError(f"--init-from checkpoint not found: {init_from}")
        return WarmStart(Path(init_from), "--init-from")
    configured, setting = exp_cfg.train_config(kind).init_from, f"train_{kind}.init_from"
    if resume or not configured:
        return None
    path = Path(configured)
    if not path.is_file():
        where = "" if path.is_absolute() else f" (relative to the current directory {Path.cwd()})"
        raise FileNotFoundError(f"{setting} checkpoint not found: {configured}{where}")
    if path.resolve().parent == out_dir.resolve():  # a new run replaces it before it has been read
        raise ValueError(f"{setting} {configured} lies in the folder a new {kind} run replaces: copy it elsewhere "
                         f"(as results/<name>/checkpoints/ keeps published weights) and point the setting there")
    return WarmStart(path, setting)


def origin_record(path: Path, ckpt: dict, kind: str, split: str) -> dict:
    """What a warm-started run began from, kept in its checkpoints as "origin": the file (and its sha256), its steps
    and training seconds, the same summed over its own chain of warm starts ("total_*"), the split it was trained
    on, the checkpoints of the chain trained on another split than this run's `split`, and the origin's logged
    curve (the learning-curve figure draws it before the run's own) where its metrics log is found."""
    earlier = ckpt.get("origin") or {}
    steps, seconds = int(ckpt.get("step") or 0), float(ckpt.get("train_seconds") or 0.0)
    return {
        "path": str(path),
        "sha256": file_digest(path),
        "step": steps,
        "train_seconds": seconds,
        "total_steps": steps + int(earlier.get("total_steps", 0)),
        "total_train_seconds": seconds + float(earlier.get("total_train_seconds", 0.0)),
        "split": (ckpt.get("inputs") or {}).get("split"),
        "other_data": chain_on_other_data(path, ckpt, split),
        "origin": {k: v for k, v in earlier.items() if k != "curve"} or None,  # one curve is enough to keep
        "curve": logged_curve(path, kind, ckpt),
    }


def chain_on_other_data(path: Path, ckpt: dict, split: str) -> list[str]:
    """The checkpoints of a warm-start chain (`path`, then the origins it records) trained on another split than
    `split`: weights that have seen other data, which the report says."""
    other = [] if (ckpt.get("inputs") or {}).get("split") == split else [str(path)]
    return other + [str(node.get("path")) for node in origin_nodes(ckpt.get("origin")) if node.get("split") != split]


def logged_curve(path: Path, kind: str, ckpt: dict) -> list[dict] | None:
    """The metrics records of the run that wrote checkpoint `path`, up to its step: `metrics.jsonl` beside it (a
    run directory's checkpoints/<kind>/) or results/<name>/metrics/<kind>.jsonl for published weights
    (results/<name>/checkpoints/<kind>.pt). None where neither log is that run's: it must have logged the
    checkpoint's step at the checkpoint's training time (a later run's log may have replaced it)."""
    step, seconds = ckpt.get("step"), ckpt.get("train_seconds")
    if step is None or seconds is None:
        return None
    for log in (path.parent / "metrics.jsonl", path.parent.parent / "metrics" / f"{kind}.jsonl"):
        try:
            records = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
        except (OSError, ValueError):  # missing or damaged: the figure goes without the origin's curve
            continue
        if any(r.get("step") == step and abs(r.get("train_s", float("inf")) - seconds) <= CURVE_TIME_TOLERANCE_S
               for r in records):
            return [r for r in records if r.get("step", 0) <= step]
    return None


def recorded_origin(out_dir: Path) -> dict | None:
    """The origin a resumed run recorded in its exported checkpoint (None: it started from scratch, or it never
    exported one)."""
    last = out_dir / "last.pt"
    return load_file(last).get("origin") if last.is_file() else None


# ------------------------------------------------------------------------------------------------
#                                      The frozen prior inside the residual stage
# ------------------------------------------------------------------------------------------------

@torch.no_grad()
def prior_rollout(prior: MeshPriorGNN, batch: Batch, bf16: bool = False) -> torch.Tensor:
    """P^G (B, H, N, 3) of the frozen prior: the network in bf16 autocast on CUDA when `bf16` (as the training step
    runs it; the integration stays float32 inside MeshPriorGNN.step), else float32. Cached and on-the-fly rollouts
    of one stage use the same setting, so they give the same numbers."""
    cuda = batch["hist"].device.type == "cuda"
    with torch.autocast("cuda", dtype=torch.bfloat16, enabled=bf16 and cuda):
        return prior.rollout(batch["hist"].float(), batch["actions"].float(), batch["grasp_mask"]).float()


class PriorCachedWindows:
    """A window dataset whose batches also carry `prior_disp`, computed once per window (`--cache-prior`).

    Holds W x H x N x 3 float32 on the data's device (400k paper windows of a 1,600-vertex cloth would be 38 GB:
    use the on-the-fly prior there). On CUDA the prior's blocks are compiled while the cache is filled.
    """

    def __init__(self, data: WindowDataset, prior: MeshPriorGNN, batch_size: int, progress: bool = False,
                 bf16: bool = False):
        from pipeline.trainer import compiled_blocks

        self.data = data
        first = data.get_batch(torch.arange(1))
        h, n = first["future"].shape[1], first["future"].shape[2]
        device = first["hist"].device
        need = len(data) * h * n * 3 * 4
        if device.type == "cuda":
            free, _ = torch.cuda.mem_get_info(device)
            if need > 0.5 * free:
                raise ValueError(f"--cache-prior needs {need / 2**30:.1f} GiB on {device} but only "
                                 f"{free / 2**30:.1f} GiB are free; train without --cache-prior")
        self.prior_disp = torch.empty(len(data), h, n, 3, device=device)  # (W, H, N, 3)
        prior_device = next(prior.parameters()).device
        with compiled_blocks(prior, enabled=prior_device.type == "cuda"):
            for start in range(0, len(data), batch_size):
                idx = torch.arange(start, min(start + batch_size, len(data)), device=device)
                batch = data.get_batch(idx)
                self.prior_disp[idx] = prior_rollout(prior, batch_to_device(batch, prior_device), bf16).to(device)

    def __len__(self) -> int:
        return len(self.data)

    def get_batch(self, indices: torch.Tensor) -> Batch:
        batch = self.data.get_batch(indices)
        idx = torch.as_tensor(indices, device=self.prior_disp.device).reshape(-1)
        return {**batch, "prior_disp": self.prior_disp.index_select(0, idx)}


def batch_prior_disp(prior: MeshPriorGNN, batch: Batch, bf16: bool = False) -> torch.Tensor:
    """P^G of a batch: from the cache (`PriorCachedWindows`) when the batch carries it, else rolled out now."""
    return batch["prior_disp"] if "prior_disp" in batch else prior_rollout(prior, batch, bf16)


def residual_objective(prior: MeshPriorGNN, bf16: bool = False):
    """loss(dit, batch) with the prior's displacements taken from the cache or rolled out on the fly."""

    def objective(dit: ResidualDiT, batch: Batch):
        return dit.loss(batch, batch_prior_disp(prior, batch, bf16))

    return objective


def seeded_batches(data, batch_size: int, batches: int, seed: int, device: torch.device):
    """The first `batches` (at least one) training batches of a seeded order, on `device`: the same on every rank,
    for fitting a model's scale before training."""
    sampler = GlobalBatchSampler(len(data), batch_size, seed)
    for i in range(max(1, batches)):
        yield batch_to_device(data.get_batch(sampler.indices(i)), device)


@torch.no_grad()
def fit_residual_scale(dit: ResidualDiT, prior: MeshPriorGNN, data, batch_size: int, batches: int, seed: int,
                       device: torch.device, bf16: bool = False) -> torch.Tensor:
    """S from R* = dQ* - P^G over `batches` seeded training batches (the same on every rank). Returns S (3,)."""
    residuals, masks = [], []
    for batch in seeded_batches(data, batch_size, batches, seed, device):
        residuals.append(future_displacements(batch["hist"], batch["future"]) - batch_prior_disp(prior, batch, bf16))
        masks.append(batch["grasp_mask"])
    return dit.fit_scale(torch.cat(residuals), torch.cat(masks))


# ------------------------------------------------------------------------------------------------
#                                      The rollout probe (learning curves in rollout error)
# ------------------------------------------------------------------------------------------------

def rollout_probe(exp_cfg: ExperimentConfig, splits: Path, kind: str, graph: MeshGraph, device: torch.device,
                  seed: int, prior: MeshPriorGNN | None = None):
    """probe(model) -> {"rollout<h>_mse": ..., "hold_rollout<h>_mse": ...}: the model's h-step Global MSE over a
    fixed task-balanced set of validation episodes, rolled out as `mpd evaluate` does (the residual at gamma = 1,
    lambda = 0; samplers at the evaluation's steps, without CUDA graphs), beside Hold-still's on the same episodes."""
    from clothsim.tasks import TASK_NAMES
    from dataset.loader import EpisodeDataset
    from pipeline.evaluate import score_predictor
    from pipeline.predictors import DDPMPredictor, KinematicPredictor, MeshPriorDiTPredictor
    from pipeline.rollout import select_episodes

    tcfg, ev = exp_cfg.train_config(kind), exp_cfg.eval
    data = EpisodeDataset(splits / "val.zarr")
    episodes = data.as_tensors(device, rows=select_episodes(data.tasks, tcfg.probe_episodes, len(TASK_NAMES)))
    horizon = min(tcfg.probe_horizon, (episodes["positions"].shape[1] - ev.start_frame - 3) // 5 * 5)
    if horizon < 5:
        raise ValueError(f"validation episodes are too short for a rollout probe of {tcfg.probe_horizon} steps")
    edges, rest = graph.mesh_edges.to(device), graph.rest_lengths.to(device)

    def score(predictor) -> float:
        summary = score_predictor(predictor, episodes, edges, rest, horizon, [horizon], TASK_NAMES,
                                  ev.batch_size, ev.start_frame, seed)
        return summary["overall"]["global_mse"][str(horizon)]

    hold = score(KinematicPredictor(0.0))

    def probe(model: nn.Module) -> dict[str, float]:
        if kind == "prior":
            predictor = MeshPriorDiTPredictor(model, None, graph, 0.0, 0.0)
        elif kind == "residual":
            predictor = MeshPriorDiTPredictor(prior, model, graph, 1.0, 0.0, ev.residual_steps, acceleration="none")
        else:
            predictor = DDPMPredictor(model, ev.ddpm_steps)
        return {f"rollout{horizon}_mse": score(predictor), f"hold_rollout{horizon}_mse": hold}

    return probe


# ------------------------------------------------------------------------------------------------
#                                      One stage
# ------------------------------------------------------------------------------------------------

def train_stage(exp_cfg: ExperimentConfig, run_dir: str | Path, kind: str, resume: bool = False,
                cache_prior: bool = False, progress: bool = True, init_from: str | Path | None = None,
                stop_after_s: float = 0.0, force: bool = False) -> Path:
    """Train one stage of a run and return its exported checkpoint <run>/checkpoints/<kind>/last.pt.

    An existing run of the stage is continued only with `resume` and replaced only with `force`; otherwise refused.
    init_from: start from the weights (EMA where kept) of another checkpoint of this kind, template and model
    settings, with a fresh optimizer and schedule (a warm start; `resume` instead continues a run exactly); when
    None, the config's train_<kind>.init_from ("" = from scratch). The checkpoint records what it started from
    ("origin", see `origin_record`). stop_after_s: end this invocation with a checkpoint after that many seconds,
    counted from this call (loading the data, the prior's cache and compilation included, so that a caller's
    wall-clock limit bounds the whole stage); `resume` continues it. Joins the process group when a launcher
    (torchrun, srun) started this process as one of several ranks.
    """
    started = time.monotonic()
    if kind not in MODEL_KINDS:
        raise ValueError(f"unknown model kind {kind!r}; expected one of {', '.join(MODEL_KINDS)}")
    if cache_prior and kind != "residual":
        raise ValueError("--cache-prior only applies to the residual stage")
    run_dir = Path(run_dir)
    out_dir = checkpoint_dir(run_dir, kind)
    warm = warm_start_source(exp_cfg, kind, init_from, resume, out_dir)  # before anything slow
    splits = _require_splits(run_dir)
    if stop_after_s < 0:
        raise ValueError(f"--stop-after must be >= 0 seconds, got {stop_after_s}")
    claim_checkpoint_dir(out_dir, kind, resume, force)
    ctx = init_distributed(exp_cfg.device)
    try:
        return _train_stage(exp_cfg, run_dir, splits, out_dir, kind, resume, cache_prior, progress, ctx,
                            warm, stop_after_s, force, started)
    finally:
        cleanup_distributed()


# float32 copies of the weights on disk at a save: last.pt (model, EMA) and resume.pt (model, EMA, two Adam moments),
# with the temporary file of the larger one beside its previous version while it is written.
CHECKPOINT_COPIES = 2 + 4 + 4


def checkpoint_bytes(model: nn.Module) -> int:
    """About how many bytes a stage's checkpoints of `model` take on disk at their largest."""
    return CHECKPOINT_COPIES * sum(v.numel() * 4 for v in model.state_dict().values())


def claim_checkpoint_dir(out_dir: Path, kind: str, resume: bool, force: bool) -> None:
    """Refuse to overwrite a stage's checkpoints unless resuming them (`resume`) or replacing them (`force`; the new
    run then trains in `replacement_dir` and `replace_checkpoints` swaps it in only once it has ended)."""
    if resume and force:
        raise ValueError("--resume continues the existing run and --force replaces it: pass one of them")
    existing = [out_dir / name for name in ("last.pt", "resume.pt") if (out_dir / name).is_file()]
    if resume:
        if not (out_dir / "resume.pt").is_file():
            raise FileNotFoundError(f"nothing to resume: {out_dir / 'resume.pt'} does not exist")
        return
    if existing and not force:
        raise ValueError(f"{out_dir} already holds a {kind} run ({', '.join(p.name for p in existing)}); pass "
                         f"--resume to continue it or --force to replace it (models trained on it are then refused)")


RUN_FILES = ("metrics.jsonl", "tensorboard", "resume.pt", "last.pt")  # what a stage's run writes; last.pt last


def replacement_dir(out_dir: Path) -> Path:
    """Where a `--force` run of a stage trains, beside the checkpoints it replaces (the same name on every rank)."""
    return out_dir.parent / f".{out_dir.name}.replacement"


def replace_checkpoints(new_dir: Path, out_dir: Path) -> None:
    """Move a replacement run's files over the replaced run's (resume.pt before last.pt, as the trainer writes
    them) and drop what is left of the replaced run: until here a failed or killed `--force` run left the previous
    checkpoints as they were."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for name in RUN_FILES:
        new, old = new_dir / name, out_dir / name
        if old.is_dir() and not old.is_symlink():
            shutil.rmtree(old)
        if new.exists():
            os.replace(new, old)
        else:
            old.unlink(missing_ok=True)
    shutil.rmtree(new_dir)


@contextlib.contextmanager
def logged_progress(log: Path, description: str, total: int, enabled: bool):
    """Progress lines for a training run whose output is not a terminal (the trainer's bar draws only there): the
    last step and loss its metrics log holds, every ProgressLines.every_s seconds and once at the end."""
    if not enabled:
        yield
        return
    lines = ProgressLines(description, total, "steps")
    stop = threading.Event()

    def report() -> None:
        try:
            records = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
        except (OSError, ValueError):
            return
        last = next((r for r in reversed(records) if "loss" in r), None)
        if last is not None:
            lines.report(int(last["step"]), f"loss {last['loss']:.4g}")

    def watch() -> None:
        while not stop.wait(lines.every_s):
            report()

    watcher = threading.Thread(target=watch, name="progress-lines", daemon=True)
    watcher.start()
    try:
        yield
    finally:
        stop.set()
        watcher.join()
        report()


def seconds_left(stop_after_s: float, started: float) -> float:
    """What is left of a stage's `stop_after_s` (0 = no limit) since `started` (time.monotonic()): never 0, which
    would lift the limit, so a stage whose set-up ate it all stops at its first check."""
    if not stop_after_s:
        return 0.0
    return max(stop_after_s - (time.monotonic() - started), 1e-3)


def _train_stage(exp_cfg: ExperimentConfig, run_dir: Path, splits: Path, out_dir: Path, kind: str, resume: bool,
                 cache_prior: bool, progress: bool, ctx: DistContext, warm: WarmStart | None = None,
                 stop_after_s: float = 0.0, force: bool = False, started: float | None = None) -> Path:
    started = time.monotonic() if started is None else started  # where the stage's stop_after_s counts from
    device = ctx.device
    tcfg = exp_cfg.train_config(kind)
    seed = exp_cfg.seed + STAGE_SEED_OFFSET[kind]
    template = load_split_template(splits)
    check_template(exp_cfg.template, template, splits)
    inputs = stage_inputs(run_dir, kind)
    if resume and (out_dir / "last.pt").is_file():  # the run continued must have these inputs (split, frozen prior)
        check_checkpoint_inputs(load_file(out_dir / "last.pt"), out_dir / "last.pt", kind, inputs)
    graph = MeshGraph.from_template(template, device)
    with naming_damaged_chunks(splits / "train.zarr"):
        train_data = WindowDataset(splits / "train.zarr", mode="memory", device=device)
    with naming_damaged_chunks(splits / "val.zarr"):
        val_data = WindowDataset(splits / "val.zarr", mode="memory", device=device)
    if tcfg.batch_size > len(train_data):  # every batch would repeat windows (and may not fit in memory)
        raise ValueError(f"train_{kind}.batch_size {tcfg.batch_size:,} is larger than the {len(train_data):,} windows "
                         f"of {splits / 'train.zarr'}: a batch of at most {len(train_data):,} fits")

    torch.manual_seed(seed)  # identical initial weights on every rank (DDP also broadcasts rank 0's)
    model = build_model(kind, exp_cfg, graph).to(device)
    problem = resume_mismatch(out_dir / "resume.pt", kind, model) if resume else None
    if problem:
        raise ValueError(f"{problem}; --force replaces it with a new run")
    objective = None
    if kind == "prior":
        model.fit_normalizers(load_stats(splits))
    origin = recorded_origin(out_dir) if resume else None  # a resumed warm start keeps what it began from
    if warm is not None:
        ckpt = warm_start(model, warm.path, kind, graph.template_hash, config_to_dict(exp_cfg), warm.setting)
        origin = origin_record(warm.path, ckpt, kind, inputs["split"])
    if kind == "residual":  # a warm-started residual still trains on the frozen prior
        prior = load_trained(run_dir, "prior", device, ema=True, graph=graph, config=exp_cfg)
        bf16 = tcfg.bf16 and device.type == "cuda"
        if cache_prior or tcfg.cache_prior:
            train_data = PriorCachedWindows(train_data, prior, tcfg.batch_size, bf16=bf16)
            val_data = PriorCachedWindows(val_data, prior, tcfg.batch_size, bf16=bf16)
        if not resume and warm is None:  # on resume or a warm start S comes back with the weights
            fit_residual_scale(model, prior, train_data, tcfg.batch_size, tcfg.scale_fit_batches, seed, device,
                               bf16)
        objective = residual_objective(prior, bf16)

    if ctx.is_main:  # before any step: a run that cannot write its checkpoints would train for nothing
        require_free_space(out_dir, checkpoint_bytes(model), f"training {kind} (its checkpoints)")
    probe = rollout_probe(exp_cfg, splits, kind, graph, device, seed, prior if kind == "residual" else None) \
        if tcfg.probe_episodes and tcfg.val_every else None
    meta = {
        "kind": kind,
        "config": config_to_dict(exp_cfg),
        "template_hash": graph.template_hash,
        "inputs": inputs,                        # what it was trained on (pipeline.fingerprint)
        "settings_hash": digest(train_settings(config_to_dict(exp_cfg), kind)),
        "seed": seed,
        "world_size": ctx.world_size,
        "init_from": None if origin is None else origin["path"],
        "origin": origin,                        # what a warm start began from (origin_record), else None
    }
    train_dir = replacement_dir(out_dir) if force else out_dir
    if force and ctx.is_main:
        shutil.rmtree(train_dir, ignore_errors=True)  # an earlier replacement that never ended
    lines = progress and ctx.is_main and not on_terminal()
    with logged_progress(train_dir / "metrics.jsonl", f"train {kind}", tcfg.steps, lines):
        train(model, train_data, val_data, tcfg, train_dir, ctx=ctx, seed=seed, meta=meta, objective=objective,
              resume=resume, progress=progress and not lines, probe=probe,
              stop_after_s=seconds_left(stop_after_s, started), description=f"train {kind}")
    if force and ctx.is_main:
        replace_checkpoints(train_dir, out_dir)
    return checkpoint_path(run_dir, kind)
