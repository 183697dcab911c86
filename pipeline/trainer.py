"""The shared training loop (prior, residual DiT, DDPM): AdamW, warmup + cosine, clipping, bf16, EMA, DDP.

A model is trainable if it exposes `loss(batch) -> (loss, metrics)`; a stage that needs more (the residual DiT with
its frozen prior) passes an `objective(model, batch) -> (loss, metrics)` instead. Data come from an in-memory window
dataset's `get_batch(indices)`; the sampler is a pure function of (seed, step), so a resume continues on exactly the
batch the interrupted run would have drawn.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol

import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from clothsim.fileio import write_text_atomic
from models.residual_dit import COMPILE_MODES
from pipeline.checkpoint import load_file, save_atomic, state_dict_to
from pipeline.distributed import DistContext, all_gather_objects, all_reduce_mean, barrier, broadcast_object
from pipeline.train_step import (
    GraphedStep,
    PlainStep,
    StepOutput,
    autocast_for,
    batch_to_device,
    make_optimizer,
    set_capturable,
)

Batch = dict[str, torch.Tensor]
# metrics: detached 0-d tensors (or numbers), read by the loop only when it logs
Objective = Callable[[nn.Module, Batch], tuple[torch.Tensor, dict[str, torch.Tensor | float]]]
# rollout probe: the (EMA) model in eval mode -> metrics of an autoregressive rollout (training_stages builds it)
Probe = Callable[[nn.Module], dict[str, float]]


class WindowSource(Protocol):
    """What the trainer reads: the loader's in-memory WindowDataset (or a wrapper adding cached tensors)."""

    def __len__(self) -> int: ...

    def get_batch(self, indices: torch.Tensor) -> Batch: ...


# ------------------------------------------------------------------------------------------------
#                                      Training config
# ------------------------------------------------------------------------------------------------

COMPILE_SCOPES = ("blocks", "full")


@dataclass(frozen=True)
class TrainConfig:
    """One training stage (prior, residual or ddpm): optimiser, schedule, logging and checkpoint cadence."""

    steps: int = 1000
    batch_size: int = 64            # global batch, split evenly over the ranks
    lr: float = 3e-4                # peak learning rate after warmup
    min_lr_ratio: float = 0.1       # cosine decays to lr * min_lr_ratio at the last step
    warmup_steps: int = 100
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.9, 0.999)
    grad_clip: float = 1.0          # max global grad norm; 0 disables clipping
    ema_decay: float = 0.0          # 0 disables the EMA of the weights
    bf16: bool = True               # bf16 autocast (CUDA only; CPU runs stay float32)
    log_every: int = 10
    val_every: int = 200            # 0 disables validation
    val_batches: int = 4
    ckpt_every: int = 500           # 0 = only at the end
    export_bf16: bool = False       # store the exported weights (last.pt) in bf16 to halve the file
    export_ema_only: bool = False   # with EMA on, last.pt keeps only the EMA weights (what sampling uses)
    scale_fit_batches: int = 8      # training batches that fix the Residual DiT's residual scale S
    time_budget_s: float = 0.0      # > 0: after a short probe, shorten the run (and its cosine) to end in this time
    cache_prior: bool = False       # residual stage: roll the frozen prior out once per window (= --cache-prior)
    compile: bool = False           # run the training forward (loss) through torch.compile; the weights are the same
    compile_scope: str = "blocks"   # "blocks": each block of the model's repeated stacks (compiled once, reused by
    #                                 every block: seconds, not minutes, for 15 GNN blocks); "full": the whole loss
    compile_mode: str = "default"   # torch.compile's mode (COMPILE_MODES; "max-autotune-no-cudagraphs" searches
    #                                 Triton matmuls with the pointwise work around them fused in: minutes of compiling)
    cuda_graph: bool = True         # on one CUDA device, replay the whole step as one CUDA graph (pipeline.train_step);
    #                                 CPU and DDP runs take the eager step. The update is the same either way
    probe_episodes: int = 0         # > 0: at every validation, roll this many val episodes out autoregressively with
    probe_horizon: int = 15         # the (EMA) model and log their probe_horizon-step Global MSE (the learning curve
    #                                 in the metric that matters, beside hold-still's); 0 = off
    init_from: str = ""             # a checkpoint of this kind and template to warm-start from (fresh optimizer and
    #                                 schedule; `--init-from` wins over it); "" = from scratch. Relative to the
    #                                 current directory, as the CLI's paths; a training setting (the stale check)

    def validate(self) -> None:
        if self.steps < 1:
            raise ValueError(f"train.steps must be >= 1, got {self.steps}")
        if self.batch_size < 1:
            raise ValueError(f"train.batch_size must be >= 1, got {self.batch_size}")
        if not self.lr > 0:
            raise ValueError(f"train.lr must be > 0, got {self.lr}")
        if not 0.0 <= self.min_lr_ratio <= 1.0:
            raise ValueError(f"train.min_lr_ratio must be in [0, 1], got {self.min_lr_ratio}")
        if self.warmup_steps < 0:
            raise ValueError(f"train.warmup_steps must be >= 0, got {self.warmup_steps}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"train.ema_decay must be in [0, 1), got {self.ema_decay}")
        if self.grad_clip < 0:
            raise ValueError(f"train.grad_clip must be >= 0, got {self.grad_clip}")
        if self.time_budget_s < 0:
            raise ValueError(f"train.time_budget_s must be >= 0, got {self.time_budget_s}")
        if self.compile_scope not in COMPILE_SCOPES:
            raise ValueError(f"train.compile_scope must be one of {COMPILE_SCOPES}, got {self.compile_scope!r}")
        if self.compile_mode not in COMPILE_MODES:
            raise ValueError(f"train.compile_mode must be one of {COMPILE_MODES}, got {self.compile_mode!r}")
        if self.cuda_graph and self.compile and self.compile_mode == "reduce-overhead":
            raise ValueError("train.compile_mode 'reduce-overhead' captures CUDA graphs of its own: set "
                             "train.cuda_graph = false to use it")
        if self.probe_horizon < 5 or self.probe_horizon % 5:
            raise ValueError(f"train.probe_horizon must be a positive multiple of 5, got {self.probe_horizon}")
        for name in ("log_every", "val_every", "val_batches", "ckpt_every", "scale_fit_batches", "probe_episodes"):
            if getattr(self, name) < 0:
                raise ValueError(f"train.{name} must be >= 0, got {getattr(self, name)}")


# ------------------------------------------------------------------------------------------------
#                                      Sampling and schedule
# ------------------------------------------------------------------------------------------------

class GlobalBatchSampler:
    """Indices of global batch `step` = a slice of an endless stream of seeded per-epoch permutations.

    Rank r takes rows [r * B / W, (r + 1) * B / W) of the global batch, so W ranks together see exactly the batch
    one process would see. Stateless: the position is the step, which makes resuming exact.
    """

    def __init__(self, num_items: int, global_batch: int, seed: int, rank: int = 0, world_size: int = 1):
        if num_items < 1:
            raise ValueError("the training split has no windows")
        if global_batch % world_size:
            raise ValueError(f"global batch {global_batch} is not divisible by the {world_size} ranks")
        self.num_items, self.global_batch, self.seed = num_items, global_batch, seed
        self.local_batch = global_batch // world_size
        self.rank = rank
        self._perms: dict[int, torch.Tensor] = {}

    def _perm(self, epoch: int) -> torch.Tensor:
        if epoch not in self._perms:
            if len(self._perms) > 4:
                self._perms.clear()
            gen = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
            self._perms[epoch] = torch.randperm(self.num_items, generator=gen)
        return self._perms[epoch]

    def indices(self, step: int) -> torch.Tensor:
        """This rank's window indices (local_batch,) int64 for global batch `step`."""
        start = step * self.global_batch + self.rank * self.local_batch
        pos = torch.arange(start, start + self.local_batch)
        epochs, offsets = pos // self.num_items, pos % self.num_items
        out = torch.empty_like(pos)
        for epoch in epochs.unique().tolist():
            sel = epochs == epoch
            out[sel] = self._perm(epoch)[offsets[sel]]
        return out


BUDGET_WARMUP_FRACTION = 0.05  # a run shortened by its time budget warms up over at most this share of its steps


def warmup_steps(cfg: TrainConfig, total: int | None = None) -> int:
    """The warmup of a run `total` steps long: the configured one, or at most 5 % of a run that a time budget made
    shorter than configured (a 300-step warmup must not eat a 317-step run)."""
    total = cfg.steps if total is None else total
    if total >= cfg.steps:
        return cfg.warmup_steps
    return min(cfg.warmup_steps, max(1, round(BUDGET_WARMUP_FRACTION * total)))


def lr_factor(step: int, cfg: TrainConfig, total: int | None = None) -> float:
    """Linear warmup to 1, then cosine from 1 to `min_lr_ratio` at `total` (default `cfg.steps`)."""
    total = cfg.steps if total is None else total
    warmup = warmup_steps(cfg, total)
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return cfg.min_lr_ratio + (1.0 - cfg.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


# ------------------------------------------------------------------------------------------------
#                                      EMA and the loss module
# ------------------------------------------------------------------------------------------------

class EMA:
    """Exponential moving average of a model's parameters (what the samplers use); buffers (normalizer statistics,
    counters) are copied, since an average of running statistics is not a statistic of anything.

    The decay ramps up as min(decay, (1 + n) / (10 + n)) over the first updates so that short runs are not
    dominated by the random initialisation.
    """

    def __init__(self, model: nn.Module, decay: float):
        self.decay = decay
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.updates = 0

    def next_weight(self) -> float:
        """Count one more update and return its lerp weight, 1 - the ramped decay."""
        self.updates += 1
        return 1.0 - min(self.decay, (1 + self.updates) / (10 + self.updates))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self._lerp(model, self.next_weight())

    @torch.no_grad()
    def update_with(self, model: nn.Module, weight: torch.Tensor) -> None:
        """The update with a device weight (0-d) that `next_weight` gave: what a captured step replays."""
        self._lerp(model, [weight] * len(list(self.model.parameters())))

    def _lerp(self, model: nn.Module, weight) -> None:
        ema_params = list(self.model.parameters())
        params = [p.detach() for p in model.parameters()]
        torch._foreach_lerp_(ema_params, params, weight)
        for ema_buf, buf in zip(self.model.buffers(), model.buffers(), strict=True):
            ema_buf.copy_(buf)

    def state_dict(self) -> dict[str, Any]:
        return {"model": state_dict_to(self.model.state_dict(), None), "updates": self.updates}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        self.updates = int(state["updates"])


class LossModule(nn.Module):
    """forward(batch) = the model's loss, so DDP's forward hook (gradient sync) wraps the whole objective."""

    def __init__(self, model: nn.Module, objective: Objective | None = None):
        super().__init__()
        self.model = model
        self.objective = objective

    def forward(self, batch: Batch) -> tuple[torch.Tensor, dict[str, torch.Tensor | float]]:
        if self.objective is not None:
            return self.objective(self.model, batch)
        return self.model.loss(batch)


# ------------------------------------------------------------------------------------------------
#                                      Logging
# ------------------------------------------------------------------------------------------------

class MetricsLog:
    """JSONL always (rank 0), TensorBoard when it is installed. On resume, records past the resumed step are dropped
    (they belong to the part of the interrupted run that no checkpoint kept)."""

    def __init__(self, out_dir: Path, enabled: bool, resume_step: int | None):
        self.enabled = enabled
        self.path = out_dir / "metrics.jsonl"
        self.tb = None
        if not enabled:
            return
        if resume_step is None:
            self.path.write_text("")
        elif self.path.exists():
            kept = [line for line in self.path.read_text().splitlines()
                    if line.strip() and json.loads(line).get("step", 0) <= resume_step]
            write_text_atomic(self.path, "".join(line + "\n" for line in kept))
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(out_dir / "tensorboard"), purge_step=resume_step)
        except ImportError:
            self.tb = None

    def write(self, record: dict[str, Any]) -> None:
        if not self.enabled:
            return
        with self.path.open("a") as fh:
            fh.write(json.dumps(record) + "\n")
        if self.tb is not None:
            for k, v in record.items():
                if k != "step" and isinstance(v, (int, float)):
                    self.tb.add_scalar(k, v, record["step"])

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def _progress_bar(enabled: bool):
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
        TextColumn("loss {task.fields[loss]}"), TextColumn("{task.fields[rate]} samples/s"),
        TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(), disable=not enabled,
    )


# ------------------------------------------------------------------------------------------------
#                                      The loop
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TrainResult:
    checkpoint: Path         # last.pt
    step: int
    train_loss: float        # rank-mean loss of the last logged step
    val_loss: float | None   # last validation loss (EMA weights if kept)


BUDGET_WARMUP_STEPS = 5   # not timed: compilation, allocator and cudnn warm-up
BUDGET_PROBE_STEPS = 20   # timed steps that set the run's length under a time budget


def budget_steps(step: int, total: int, seconds_per_step: float, elapsed_s: float, budget_s: float) -> int:
    """The run's new length so that it ends inside `budget_s` (10 % kept back for validation and checkpoints)."""
    remaining = max(0.0, 0.9 * budget_s - elapsed_s)
    return max(step, min(total, step + int(remaining / max(seconds_per_step, 1e-9))))


def train(
    model: nn.Module,
    train_data: WindowSource,
    val_data: WindowSource | None,
    cfg: TrainConfig,
    out_dir: str | Path,
    *,
    ctx: DistContext,
    seed: int,
    meta: dict[str, Any],
    objective: Objective | None = None,
    resume: bool = False,
    progress: bool = True,
    stop_at: int | None = None,
    stop_after_s: float = 0.0,
    probe: Probe | None = None,
    description: str = "train",
) -> TrainResult:
    """Train `model` for `cfg.steps` global batches and write `out_dir/{last,resume}.pt` and `metrics.jsonl`.

    meta: stored in every exported checkpoint (`kind`, `config`, `template_hash`, ...). `stop_at` ends the run
    early at that step with a checkpoint, as an interrupted job would (the schedule still spans `cfg.steps`);
    `stop_after_s` does the same after that many seconds of this invocation (checked at log steps), so a run longer
    than one job's wall-clock limit continues exactly with `resume` in the next job.
    With `cfg.time_budget_s`, the first steps are timed once and the run (and its cosine) is shortened to end in
    the budget; the shortened length is saved, so a resume continues the same schedule.
    On one CUDA device (and `cfg.cuda_graph`) every step after the first few is one replayed CUDA graph.
    """
    cfg.validate()
    if stop_after_s < 0:
        raise ValueError(f"stop_after_s must be >= 0, got {stop_after_s}")
    out_dir = Path(out_dir)
    device = ctx.device
    model.to(device).train()
    ema = EMA(model, cfg.ema_decay) if cfg.ema_decay > 0 else None
    graphed = cfg.cuda_graph and device.type == "cuda" and not ctx.enabled
    optimizer = make_optimizer(model, cfg, capturable=graphed)
    horizon = {"steps": cfg.steps}  # the schedule's length; a time budget may shorten it once
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, cfg, horizon["steps"]))
    sampler = GlobalBatchSampler(len(train_data), cfg.batch_size, seed, ctx.rank, ctx.world_size)

    step, budgeted = 0, None  # budgeted: the run's length once a time budget has set it
    clock = TrainClock()  # training seconds over every invocation of this run (resumes add to it)
    if resume:
        step, budgeted = _load_resume(out_dir / "resume.pt", model, ema, optimizer, scheduler, ctx, seed, clock)
        # A run shortened by its time budget keeps that schedule; otherwise the (possibly longer) config decides.
        horizon["steps"] = budgeted if budgeted is not None else cfg.steps
    else:
        torch.manual_seed(seed * 1_000_003 + 7 + ctx.rank)  # per-rank stream for training noise / flow times
    set_capturable(optimizer, graphed, device)
    if ctx.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
    barrier(ctx)
    log = MetricsLog(out_dir, ctx.is_main, step if resume else None)

    forward: Callable = LossModule(model, objective)
    if ctx.enabled:
        forward = DistributedDataParallel(forward, device_ids=[device] if device.type == "cuda" else None)
    autocast = autocast_for(device, cfg.bf16)
    last_step = horizon["steps"] if stop_at is None else min(stop_at, horizon["steps"])
    train_loss, val_loss = float("nan"), None
    rate = _Rate(step, cfg.batch_size)
    t_start = time.perf_counter()
    clock.start()
    budget = _BudgetProbe(cfg.time_budget_s, step, t_start, device) if cfg.time_budget_s > 0 and not resume else None
    # After the DDP wrap, as torch documents; checkpoints keep the plain module's names.
    scope = cfg.compile_scope if cfg.compile else None
    with _progress_bar(progress and ctx.is_main) as bar, compiled_forward(model, forward, scope, cfg.compile_mode) as forward:
        run_step = (GraphedStep(forward, model, optimizer, ema, cfg.grad_clip, train_data, device, cfg.bf16,
                                sampler.local_batch) if graphed
                    else PlainStep(forward, model, optimizer, ema, cfg.grad_clip, train_data, device, autocast))
        task = bar.add_task(description, total=horizon["steps"], completed=step, loss="-", rate="-")
        while step < last_step:
            out = run_step(sampler.indices(step))
            scheduler.step()
            step += 1
            if budget is not None and (new_total := budget.after(step, horizon["steps"])) is not None:
                horizon["steps"] = budgeted = broadcast_object(new_total, ctx)  # every rank stops at one step
                last_step = horizon["steps"] if stop_at is None else min(stop_at, horizon["steps"])
                budget = None
                bar.update(task, total=horizon["steps"])
                log.write({"step": step, "time_budget_s": cfg.time_budget_s, "scheduled_steps": horizon["steps"]})

            log_step = step % (cfg.log_every or STOP_CHECK_EVERY) == 0
            if stop_after_s and log_step and step < last_step:
                # Every rank stops at the same step: rank 0's clock decides.
                if broadcast_object(time.perf_counter() - t_start >= stop_after_s, ctx):
                    last_step = step
            if cfg.log_every and (step % cfg.log_every == 0 or step == last_step):
                record = {"step": step, **_step_metrics(out, ctx), "lr": float(scheduler.get_last_lr()[0]),
                          "samples_per_s": rate.samples_per_s(step), "train_s": clock.seconds()}
                train_loss = record["loss"]
                log.write(record)
                bar.update(task, loss=f"{train_loss:.4g}", rate=f"{record['samples_per_s']:,.0f}")
            if val_data is not None and cfg.val_every and (step % cfg.val_every == 0 or step == horizon["steps"]
                                                           or step == last_step):
                with clock.paused():  # validation is not training time
                    record = _validation(model, ema, val_data, cfg, ctx, seed, objective, autocast, probe)
                val_loss = record.get("val_loss_ema", record["val_loss"])
                log.write({"step": step, "train_s": clock.seconds(), **record})
            if (cfg.ckpt_every and step % cfg.ckpt_every == 0) or step == last_step:
                with clock.paused():
                    _save(out_dir, model, ema, optimizer, scheduler, ctx, cfg, step, meta, horizon["steps"],
                          budgeted, clock)
            bar.update(task, completed=step)
    log.close()
    return TrainResult(checkpoint=out_dir / "last.pt", step=step, train_loss=train_loss, val_loss=val_loss)


class _BudgetProbe:
    """Times BUDGET_PROBE_STEPS steps after BUDGET_WARMUP_STEPS (compilation and capture left out) once, and from
    them the run's length that ends inside the time budget."""

    def __init__(self, budget_s: float, first_step: int, t_start: float, device: torch.device):
        self.budget_s, self.first_step, self.t_start, self.device = budget_s, first_step, t_start, device
        self.t_probe = t_start

    def after(self, step: int, total: int) -> int | None:
        """After `step`: the new length once the probe is done, else None."""
        done = step - self.first_step
        if done == BUDGET_WARMUP_STEPS:
            _sync(self.device)
            self.t_probe = time.perf_counter()
        elif done == BUDGET_WARMUP_STEPS + BUDGET_PROBE_STEPS:
            _sync(self.device)
            now = time.perf_counter()
            return budget_steps(step, total, (now - self.t_probe) / BUDGET_PROBE_STEPS, now - self.t_start,
                                self.budget_s)
        return None


class _Rate:
    """Samples per second between successive log steps (what the log and the progress bar show)."""

    def __init__(self, step: int, batch_size: int):
        self.step, self.batch_size, self.time = step, batch_size, time.perf_counter()

    def samples_per_s(self, step: int) -> float:
        now = time.perf_counter()
        rate = (step - self.step) * self.batch_size / max(now - self.time, 1e-9)
        self.step, self.time = step, now
        return rate


def _step_metrics(out: StepOutput, ctx: DistContext) -> dict[str, float]:
    """The step's loss, gradient norm and scalar metrics, averaged over the ranks: the one host sync of a log step
    (the metrics stay on the device between log steps)."""
    keys = sorted(k for k, v in out.metrics.items()
                  if isinstance(v, (int, float)) or (torch.is_tensor(v) and v.numel() == 1))
    values = torch.stack([torch.as_tensor(v, dtype=torch.float64, device=ctx.device).reshape(())
                          for v in (out.loss.detach(), out.grad_norm, *[out.metrics[k] for k in keys])])
    values = all_reduce_mean(values, ctx).tolist()
    return {"loss": values[0], "grad_norm": values[1], **dict(zip(keys, values[2:], strict=True))}


def _validation(model: nn.Module, ema: EMA | None, val_data: WindowSource, cfg: TrainConfig, ctx: DistContext,
                seed: int, objective: Objective | None, autocast, probe: Probe | None) -> dict[str, float]:
    """One validation's record: the losses of the weights (and of the EMA), the rollout probe on rank 0, and
    val_s, its wall time (what a stage spends beside training)."""
    t_val = time.perf_counter()
    record = {f"val_{k}": v for k, v in validate(model, val_data, cfg, ctx, seed, objective, autocast).items()}
    if ema is not None:
        record.update({f"val_{k}_ema": v for k, v in validate(ema.model, val_data, cfg, ctx, seed, objective,
                                                               autocast).items()})
    if probe is not None and ctx.is_main:  # rank 0 only: a rollout is not a collective
        record.update({f"probe_{k}": v for k, v in run_probe(probe, ema.model if ema else model).items()})
    return {**record, "val_s": time.perf_counter() - t_val}


@contextlib.contextmanager
def compiled_forward(model: nn.Module, forward: Callable, scope: str | None, mode: str = "default"):
    """`forward` (the loss module of `model`, possibly DDP-wrapped) as training runs it in compile `scope`:
    None eager, "full" through one torch.compile, "blocks" with `model`'s repeated blocks compiled in place;
    torch.compile's `mode` either way."""
    if scope == "full":
        yield torch.compile(forward, mode=mode)
        return
    with compiled_blocks(model, scope == "blocks", mode):
        yield forward


@contextlib.contextmanager
def compiled_blocks(model: nn.Module, enabled: bool = True, mode: str = "default"):
    """torch.compile, in place, every block of the model's repeated stacks (the children of each nn.ModuleList:
    the prior's 15 GNN blocks, the DiTs' transformer blocks) for the duration of the context.

    Blocks of one stack share their code, so dynamo compiles it once and every block reuses it: seconds of
    compiling where the whole 15-block prior takes minutes. The model leaves as it came (later rollouts and
    sampling run it eagerly or through their own acceleration).
    """
    blocks = [b for stack in model.modules() if isinstance(stack, nn.ModuleList) for b in stack] if enabled else []
    for block in blocks:
        block.compile(mode=mode)
    try:
        yield blocks
    finally:
        for block in blocks:
            block._compiled_call_impl = None


@torch.no_grad()
def validate(model: nn.Module, data: WindowSource, cfg: TrainConfig, ctx: DistContext, seed: int,
             objective: Objective | None = None, autocast=contextlib.nullcontext) -> dict[str, float]:
    """Mean loss and scalar metrics over `cfg.val_batches` fixed global batches, with a fixed RNG (noise, flow
    times) so that the numbers are comparable across steps, and without disturbing the training RNG."""
    was_training = model.training
    model.eval()
    sampler = GlobalBatchSampler(len(data), cfg.batch_size, seed + 1, ctx.rank, ctx.world_size)
    module = LossModule(model, objective)
    devices = [ctx.device] if ctx.device.type == "cuda" else []
    totals: dict[str, torch.Tensor] = {}
    batches = max(1, cfg.val_batches)
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed * 1_000_003 + 11 + ctx.rank)
        for i in range(batches):
            with autocast():
                loss, metrics = module(batch_to_device(data.get_batch(sampler.indices(i)), ctx.device))
            scalars = {"loss": loss, **{k: v for k, v in metrics.items() if k != "loss"
                                        and (isinstance(v, (int, float)) or (torch.is_tensor(v) and v.numel() == 1))}}
            for k, v in scalars.items():
                value = torch.as_tensor(v, dtype=torch.float64, device=ctx.device).reshape(())
                totals[k] = totals.get(k, torch.zeros((), dtype=torch.float64, device=ctx.device)) + value
    model.train(was_training)
    keys = sorted(totals)
    means = all_reduce_mean(torch.stack([totals[k] for k in keys]) / batches, ctx).tolist()
    return dict(zip(keys, means, strict=True))


@torch.no_grad()
def run_probe(probe: Probe, model: nn.Module) -> dict[str, float]:
    """The probe on `model` in eval mode, with the training RNG untouched (sampling draws its own noise)."""
    was_training = model.training
    model.eval()
    devices = [torch.cuda.current_device()] if torch.cuda.is_available() else []
    try:
        with torch.random.fork_rng(devices=devices):
            return probe(model)
    finally:
        model.train(was_training)


class TrainClock:
    """Seconds spent training a run, summed over every invocation (kept in resume.pt), validation and checkpoints
    left out: the x axis of the learning curves against training time."""

    def __init__(self) -> None:
        self.before = 0.0          # seconds of earlier invocations
        self._since: float | None = None
        self._paused = 0.0

    def start(self) -> None:
        self._since = time.perf_counter()

    def seconds(self) -> float:
        if self._since is None:
            return self.before
        return self.before + time.perf_counter() - self._since - self._paused

    @contextlib.contextmanager
    def paused(self):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self._paused += time.perf_counter() - t0


STOP_CHECK_EVERY = 50  # steps between wall-clock checks of `stop_after_s` when logging is off


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


# ------------------------------------------------------------------------------------------------
#                                      Checkpoints
# ------------------------------------------------------------------------------------------------

def _rng_state(device: torch.device) -> dict[str, torch.Tensor]:
    state = {"cpu": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _save(out_dir: Path, model: nn.Module, ema: EMA | None, optimizer, scheduler, ctx: DistContext,
          cfg: TrainConfig, step: int, meta: dict[str, Any], total: int, budgeted: int | None,
          clock: TrainClock) -> None:
    rng = all_gather_objects(_rng_state(ctx.device), ctx)  # collective: every rank takes part
    if ctx.is_main:
        normalizers = model.normalizer_state() if hasattr(model, "normalizer_state") else {}
        export_dtype = torch.bfloat16 if cfg.export_bf16 else None
        params = {name for name, _ in model.named_parameters()}  # buffers (normalizer statistics) stay exact
        exported = {
            **meta,
            "model": (None if ema is not None and cfg.export_ema_only
                      else state_dict_to(model.state_dict(), export_dtype, params)),
            "normalizers": {k: v.detach().cpu() if isinstance(v, torch.Tensor) else v
                            for k, v in normalizers.items()},
            "step": step,
            "finished": step >= total,
            "scheduled_steps": total,
            "train_seconds": clock.seconds(),
            "train_config": asdict(cfg),
        }
        if ema is not None:
            exported["ema"] = state_dict_to(ema.model.state_dict(), export_dtype, params)
        resume_state = {
            "kind": meta.get("kind"),
            "step": step,
            "budgeted_steps": budgeted,
            "train_seconds": clock.seconds(),
            "model": state_dict_to(model.state_dict(), None),
            "ema": ema.state_dict() if ema is not None else None,
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "rng": [{k: v.cpu() for k, v in r.items()} for r in rng],
            "world_size": ctx.world_size,
        }
        save_atomic(resume_state, out_dir / "resume.pt")
        save_atomic(exported, out_dir / "last.pt")
    barrier(ctx)


def _load_resume(path: Path, model: nn.Module, ema: EMA | None, optimizer, scheduler, ctx: DistContext,
                 seed: int, clock: TrainClock) -> tuple[int, int | None]:
    """Restore everything and return (the step to continue from, the length a time budget set, if any)."""
    state = load_file(path, map_location="cpu")
    model.load_state_dict(state["model"])
    if ema is not None:
        if state.get("ema") is None:
            raise ValueError(f"{path} has no EMA state but the config asks for ema_decay > 0")
        ema.load_state_dict(state["ema"])
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    step = int(state["step"])
    if state["world_size"] == ctx.world_size:
        rng = state["rng"][ctx.rank]
        torch.set_rng_state(rng["cpu"])
        if "cuda" in rng and ctx.device.type == "cuda":
            torch.cuda.set_rng_state(rng["cuda"], ctx.device)
    else:  # a different number of ranks cannot continue the old per-rank streams: start fresh ones
        torch.manual_seed(seed * 1_000_003 + 7 + ctx.rank + 7919 * step)
    budgeted = state.get("budgeted_steps")
    clock.before = float(state.get("train_seconds", 0.0))
    return step, None if budgeted is None else int(budgeted)
