"""One optimizer step of the training loop — batch gather, forward, backward, clipping, AdamW, EMA — eager or as one
replayed CUDA graph.

Eagerly a step is hundreds of kernel launches and the Python that issues them, repeated for every block of the
model; for the models here (2-5 M parameters) the host, not the GPU, then sets the step time. `GraphedStep` records
the whole step once and replays it with one launch, so the host queues the next step while the GPU runs this one.
Capture needs every tensor the step touches at a fixed address and no host synchronisation inside the step:

- the batch is gathered inside the graph from the device-resident windows by a static index buffer, which each
  step fills from the sampler with one non-blocking copy (windows held on another device are gathered eagerly and
  copied into a static batch instead);
- AdamW runs fused and `capturable`, its learning rate a device tensor per group that the scheduler fills;
- the EMA's decay ramp is a device scalar filled before each replay (`EMA.next_weight`);
- random draws (training noise, flow times) come from CUDA's graph-safe Philox state, new numbers every replay;
- the loss's metrics are 0-d device tensors, read only at log steps.

The first `WARMUP_STEPS` steps run eagerly on a side stream (compilation, allocator, cuBLAS workspaces) and are
real steps of the run; the graph is captured at the next one and replayed from then on. Without capture (`capture
=False`, the CPU) `GraphedStep` runs the same static-tensor step eagerly, which is how its update is tested against
`PlainStep`'s.

Limitations: one process (DDP's gradient hooks run outside any graph, so several ranks take `PlainStep`);
torch.compile modes that capture graphs of their own ("reduce-overhead") are refused; the batch shape is fixed
(the sampler always draws full batches).

Example::

    step = make_step(forward, model, optimizer, ema, cfg, data, ctx)   # GraphedStep on one CUDA device
    out = step(sampler.indices(i))                                     # StepOutput of 0-d device tensors
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any

import torch
from torch import nn

WARMUP_STEPS = 3  # eager steps before the capture: dynamo compiles, the allocator and cuBLAS settle

Batch = dict[str, torch.Tensor]


@dataclass
class StepOutput:
    """What a step leaves for the loop's logging: device tensors, read only when it logs."""

    loss: torch.Tensor                          # () the batch's loss
    grad_norm: torch.Tensor                     # () global gradient norm before clipping (0 when clipping is off)
    metrics: dict[str, torch.Tensor | float]    # the objective's scalar metrics


def autocast_for(device: torch.device, bf16: bool, cache: bool = True) -> Callable[[], contextlib.AbstractContextManager]:
    """The training autocast: bf16 on CUDA when asked (CPU runs stay float32). A captured step needs `cache=False`:
    autocast's cache of cast weights must not outlive the capture."""
    if bf16 and device.type == "cuda":
        return partial(torch.autocast, "cuda", dtype=torch.bfloat16, cache_enabled=cache)
    return contextlib.nullcontext


def make_optimizer(model: nn.Module, cfg, capturable: bool = False) -> torch.optim.AdamW:
    """AdamW (cfg: lr, betas, weight_decay) with weight decay on matrices only (not on biases, norms or embeddings'
    scalars); fused on CUDA. `capturable`: fused and capturable on any device, what `GraphedStep` replays; its
    learning rates become device tensors in `set_capturable`, after the scheduler has read them as floats."""
    params = [p for p in model.parameters() if p.requires_grad]
    groups = [
        {"params": [p for p in params if p.dim() >= 2], "weight_decay": cfg.weight_decay},
        {"params": [p for p in params if p.dim() < 2], "weight_decay": 0.0},
    ]
    if capturable:
        return torch.optim.AdamW(groups, lr=cfg.lr, betas=cfg.betas, fused=True, capturable=True)
    fused = bool(params) and all(p.is_cuda for p in params)
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=cfg.betas, fused=fused or None)


def set_capturable(optimizer: torch.optim.Optimizer, capturable: bool, device: torch.device) -> None:
    """Put an AdamW (fresh or just loaded from a checkpoint of either kind) in the mode a step runs it: capturable
    and fused with device learning rates and step counts, or plain with float learning rates. The scheduler keeps
    float base rates either way and fills a tensor rate in place."""
    fused = capturable or device.type == "cuda"
    for group in optimizer.param_groups:
        lr = float(group["lr"])
        group["lr"] = torch.tensor(lr, dtype=torch.float32, device=device) if capturable else lr
        group["capturable"], group["fused"] = capturable, fused or None
        group["foreach"] = None
        if isinstance(group.get("initial_lr"), torch.Tensor):
            group["initial_lr"] = float(group["initial_lr"])
        for p in group["params"]:
            state = optimizer.state.get(p)
            if state and "step" in state:
                step = state["step"].float().reshape(())
                state["step"] = step.to(p.device) if fused else step.cpu()


class PlainStep:
    """The eager step; also what every rank of a DDP run takes (gradients sync in DDP's backward hooks)."""

    def __init__(self, forward: Callable[[Batch], tuple[torch.Tensor, dict]], model: nn.Module,
                 optimizer: torch.optim.Optimizer, ema, grad_clip: float, data, device: torch.device,
                 autocast: Callable[[], contextlib.AbstractContextManager]):
        self.forward, self.model, self.optimizer, self.ema = forward, model, optimizer, ema
        self.grad_clip, self.data, self.device, self.autocast = grad_clip, data, device, autocast
        self.params = [p for p in model.parameters() if p.requires_grad]

    def __call__(self, indices: torch.Tensor) -> StepOutput:
        batch = batch_to_device(self.data.get_batch(indices), self.device)
        with self.autocast():
            loss, metrics = self.forward(batch)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = clip_gradients(self.params, self.grad_clip, self.device)
        self.optimizer.step()
        if self.ema is not None:
            self.ema.update(self.model)
        return StepOutput(loss.detach(), grad_norm, metrics)


class GraphedStep:
    """The step on static tensors, captured as one CUDA graph after `WARMUP_STEPS` eager steps (`capture`)."""

    def __init__(self, forward: Callable[[Batch], tuple[torch.Tensor, dict]], model: nn.Module,
                 optimizer: torch.optim.Optimizer, ema, grad_clip: float, data, device: torch.device,
                 bf16: bool, local_batch: int, capture: bool = True):
        if capture and device.type != "cuda":
            raise ValueError(f"a captured training step needs a CUDA device, got {device}")
        if not all(g.get("capturable") for g in optimizer.param_groups):
            raise ValueError("GraphedStep needs a capturable optimizer (set_capturable)")
        self.forward, self.model, self.optimizer, self.ema = forward, model, optimizer, ema
        self.grad_clip, self.data, self.device, self.capture = grad_clip, data, device, capture
        self.autocast = autocast_for(device, bf16, cache=False)
        self.params = [p for p in model.parameters() if p.requires_grad]
        self.indices = torch.zeros(local_batch, dtype=torch.int64, device=device)           # (B,) static
        probe = data.get_batch(torch.zeros(1, dtype=torch.int64))  # host indices: what every source takes
        self.gather_in_graph = all(v.device == device for v in probe.values() if torch.is_tensor(v))
        self.batch: Batch | None = None        # the static batch, when the windows live elsewhere
        self.ema_weight = torch.zeros((), device=device)
        self.steps = 0
        self.graph: torch.cuda.CUDAGraph | None = None
        self.output: StepOutput | None = None  # the graph's static outputs

    def __call__(self, indices: torch.Tensor) -> StepOutput:
        if self.gather_in_graph:
            self.indices.copy_(_pinned(indices), non_blocking=True)
        else:
            fresh = batch_to_device(self.data.get_batch(indices), self.device)
            if self.batch is None:
                self.batch = {k: v.clone() if torch.is_tensor(v) else v for k, v in fresh.items()}
            for k, v in fresh.items():
                if torch.is_tensor(v):
                    self.batch[k].copy_(v, non_blocking=True)
        if self.ema is not None:
            self.ema_weight.fill_(self.ema.next_weight())
        self.steps += 1
        if not self.capture:
            return self._eager_step()
        if self.steps <= WARMUP_STEPS:
            return self._on_side_stream(self._eager_step)
        if self.graph is None:
            self._record()
        self.graph.replay()
        return self.output

    def _body(self) -> StepOutput:
        batch = self.data.get_batch(self.indices) if self.gather_in_graph else self.batch
        with self.autocast():
            loss, metrics = self.forward(batch)
        loss.backward()
        grad_norm = clip_gradients(self.params, self.grad_clip, self.device)
        self.optimizer.step()
        if self.ema is not None:
            self.ema.update_with(self.model, self.ema_weight)
        # Detached: an output that kept the autograd graph alive would hold the warm-up's gradient nodes on their
        # side stream into the capture.
        return StepOutput(loss.detach(), grad_norm, metrics)

    def _eager_step(self) -> StepOutput:
        """The body run now: a warm-up step, or every step without capture."""
        self.optimizer.zero_grad(set_to_none=True)
        return self._body()

    def _record(self) -> None:
        """Capture one step (nothing runs while recording); the caller replays it as this step."""
        self.optimizer.zero_grad(set_to_none=True)  # backward allocates the gradients in the graph's pool
        torch.cuda.synchronize(self.device)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph):
            self.output = self._body()

    def _on_side_stream(self, fn: Callable[[], StepOutput]) -> StepOutput:
        stream = torch.cuda.Stream(self.device)
        stream.wait_stream(torch.cuda.current_stream(self.device))
        with torch.cuda.stream(stream):
            out = fn()
        torch.cuda.current_stream(self.device).wait_stream(stream)
        return out


def clip_gradients(params: list[torch.Tensor], max_norm: float, device: torch.device) -> torch.Tensor:
    """Clip the global gradient norm to `max_norm` on the device (no host sync); returns the norm before clipping,
    or a 0 tensor when clipping is off (max_norm = 0)."""
    if max_norm > 0:
        return torch.nn.utils.clip_grad_norm_(params, max_norm)
    return torch.zeros((), device=device)


def batch_to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    """The batch's tensors on `device` (non-blocking; other values as they are)."""
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def _pinned(indices: torch.Tensor) -> torch.Tensor:
    """A host tensor in pinned memory (so its copy to the GPU is asynchronous); device tensors as they are."""
    indices = torch.as_tensor(indices, dtype=torch.int64)
    if indices.device.type == "cpu" and torch.cuda.is_available():
        return indices.pin_memory()
    return indices
