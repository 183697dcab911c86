"""The training step: the static-tensor step computes the plain step's update, its optimizer state moves between the
two kinds, and (on a GPU) the captured CUDA graph replays the eager step with fresh random draws every time."""

from __future__ import annotations

import pytest
import torch
from trainer_toy import ToyModel, ToyWindows

from bench.synthetic import synthetic_windows
from models.graph import MeshGraph
from pipeline.config import load_config, make_template
from pipeline.distributed import DistContext
from pipeline.train_step import GraphedStep, PlainStep, autocast_for, make_optimizer, set_capturable
from pipeline.trainer import EMA, LossModule, TrainConfig, lr_factor, train
from pipeline.training_stages import build_model

CUDA = torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(not CUDA, reason="CUDA graphs need a GPU (run with CUDA_VISIBLE_DEVICES set)")


class DeviceWindows:
    """Synthetic windows of the smoke template held on `device`, gathered there (as the memory loader does)."""

    def __init__(self, template, count: int, device: torch.device):
        self.windows = synthetic_windows(template, count, device, seed=4)
        self.windows["actions"] = self.windows["actions"] + 1e-3  # grasped vertices that move

    def __len__(self) -> int:
        return self.windows["hist"].shape[0]

    def get_batch(self, indices: torch.Tensor) -> dict[str, torch.Tensor]:
        idx = torch.as_tensor(indices, device=self.windows["hist"].device).reshape(-1)
        return {k: v.index_select(0, idx) for k, v in self.windows.items()}


def _setup(kind: str, device: torch.device, graphed: bool, **prior_overrides):
    cfg = load_config("smoke", [f"prior.{k}={v}" for k, v in prior_overrides.items()])
    template = make_template(cfg.template)
    graph = MeshGraph.from_template(template, device)
    torch.manual_seed(0)
    model = build_model(kind, cfg, graph).to(device).train()
    tcfg = TrainConfig(steps=8, batch_size=6, lr=2e-3, warmup_steps=3, grad_clip=0.02, ema_decay=0.9)
    optimizer = make_optimizer(model, tcfg, capturable=graphed)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, tcfg))
    set_capturable(optimizer, graphed, device)
    return model, optimizer, scheduler, EMA(model, tcfg.ema_decay), tcfg, DeviceWindows(template, 24, device)


def _run(kind: str, device: torch.device, graphed: bool, capture: bool = False, steps: int = 6, **prior):
    """The weights, EMA weights and per-step (loss, grad norm) after `steps` steps of one step kind."""
    model, optimizer, scheduler, ema, tcfg, data = _setup(kind, device, graphed, **prior)
    forward = LossModule(model)
    if graphed:
        step = GraphedStep(forward, model, optimizer, ema, tcfg.grad_clip, data, device, bf16=False,
                           local_batch=tcfg.batch_size, capture=capture)
    else:
        step = PlainStep(forward, model, optimizer, ema, tcfg.grad_clip, data, device, autocast_for(device, False))
    torch.manual_seed(7)
    trace = []
    for i in range(steps):
        out = step(torch.arange(i * 6, i * 6 + 6) % len(data))
        scheduler.step()
        trace.append((float(out.loss.detach()), float(out.grad_norm)))
    return [p.detach().clone() for p in model.parameters()], [p.clone() for p in ema.model.parameters()], trace


@pytest.mark.parametrize("kind", ["prior", "ddpm"])
def test_static_step_computes_the_plain_update(kind):
    """Capturable fused AdamW with device learning rates, the device EMA weight and the in-step gather give the
    plain step's weights, EMA and losses (to float rounding), clipping active and the learning rate changing."""
    cpu = torch.device("cpu")
    plain_w, plain_ema, plain_trace = _run(kind, cpu, graphed=False)
    static_w, static_ema, static_trace = _run(kind, cpu, graphed=True)
    assert any(norm > 0.02 for _, norm in plain_trace)  # clipping took part
    assert plain_trace[-1][0] != plain_trace[0][0]       # the weights moved
    for (la, na), (lb, nb) in zip(plain_trace, static_trace, strict=True):
        assert lb == pytest.approx(la, rel=1e-5) and nb == pytest.approx(na, rel=1e-4)
    for a, b in zip(plain_w + plain_ema, static_w + static_ema, strict=True):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-6)


def test_optimizer_state_moves_between_step_kinds():
    """A capturable optimizer's state loads into a plain one (and back) and continues the same run."""
    cpu = torch.device("cpu")
    torch.manual_seed(0)
    model = ToyModel()
    cfg = TrainConfig(lr=1e-2)
    data = ToyWindows()

    def steps(optimizer, n, start):
        for i in range(start, start + n):
            batch = data.get_batch(torch.arange(i * 8, i * 8 + 8) % len(data))
            optimizer.zero_grad()
            model.loss(batch)[0].backward()
            optimizer.step()

    reference = ToyModel()
    reference.load_state_dict(model.state_dict())
    start = {k: v.clone() for k, v in model.state_dict().items()}
    for first, second in [(True, False), (False, True)]:
        model.load_state_dict(start)
        opt = make_optimizer(model, cfg, capturable=first)
        set_capturable(opt, first, cpu)
        torch.manual_seed(1)
        steps(opt, 3, 0)
        state = opt.state_dict()
        moved = make_optimizer(model, cfg, capturable=second)
        moved.load_state_dict(state)
        set_capturable(moved, second, cpu)
        assert all(isinstance(g["lr"], torch.Tensor) == second for g in moved.param_groups)
        steps(moved, 3, 3)
        reference.load_state_dict(start)
        ref_opt = make_optimizer(reference, cfg)
        torch.manual_seed(1)
        for i in range(6):
            batch = data.get_batch(torch.arange(i * 8, i * 8 + 8) % len(data))
            ref_opt.zero_grad()
            reference.loss(batch)[0].backward()
            ref_opt.step()
        for a, b in zip(reference.parameters(), model.parameters(), strict=True):
            torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-6)


def test_reduce_overhead_compile_is_refused_with_graphs():
    with pytest.raises(ValueError, match="cuda_graph"):
        TrainConfig(compile=True, compile_mode="reduce-overhead").validate()
    TrainConfig(compile=True, compile_mode="reduce-overhead", cuda_graph=False).validate()


@needs_cuda
def test_captured_step_replays_the_eager_step():
    """The prior without training noise (a deterministic step): 8 captured steps end where 8 eager ones do."""
    cuda = torch.device("cuda")
    eager_w, eager_ema, eager_trace = _run("prior", cuda, graphed=False, steps=8, noise_std=0.0)
    graph_w, graph_ema, graph_trace = _run("prior", cuda, graphed=True, capture=True, steps=8, noise_std=0.0)
    for (la, _), (lb, _) in zip(eager_trace, graph_trace, strict=True):
        assert lb == pytest.approx(la, rel=1e-4)
    for a, b in zip(eager_w + eager_ema, graph_w + graph_ema, strict=True):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5)


@needs_cuda
def test_captured_step_draws_fresh_noise_every_replay():
    """With input noise and the learning rate at 0, replays of one batch give different losses: the graph draws
    new numbers every replay instead of replaying the capture's."""
    cuda = torch.device("cuda")
    torch.manual_seed(0)
    model = ToyModel(noise=0.5).to(cuda)
    optimizer = make_optimizer(model, TrainConfig(lr=1e-3), capturable=True)
    set_capturable(optimizer, True, cuda)
    for group in optimizer.param_groups:
        group["lr"].fill_(0.0)  # weights fixed: only the draws can change the loss
    step = GraphedStep(LossModule(model), model, optimizer, None, 0.0, ToyWindows(), cuda, bf16=False,
                       local_batch=8)
    losses = [float(step(torch.arange(8)).loss) for _ in range(8)]
    assert step.graph is not None
    assert len(set(losses[4:])) == 4  # the replays


@needs_cuda
def test_train_with_cuda_graph_matches_eager_and_resumes_across_kinds(tmp_path):
    """`train` on one GPU: graphed and eager runs of a deterministic model end at the same weights, and a graphed
    run cut at step 5 continues eagerly to the same place."""
    ctx = DistContext(rank=0, local_rank=0, world_size=1, device=torch.device("cuda"))
    meta = {"kind": "prior", "config": {"name": "toy"}, "template_hash": "abc", "seed": 0}
    cfg = dict(steps=12, batch_size=8, lr=3e-3, warmup_steps=2, log_every=1, val_every=0, ckpt_every=0,
               ema_decay=0.9, bf16=False)
    runs = {}
    for name, graph in [("graphed", True), ("eager", False)]:
        torch.manual_seed(0)
        model = ToyModel(noise=0.0)
        train(model, ToyWindows(), None, TrainConfig(**cfg, cuda_graph=graph), tmp_path / name, ctx=ctx, seed=1,
              meta=meta, progress=False)
        runs[name] = model
    torch.manual_seed(0)
    cut = ToyModel(noise=0.0)
    train(cut, ToyWindows(), None, TrainConfig(**cfg, cuda_graph=True), tmp_path / "cut", ctx=ctx, seed=1,
          meta=meta, progress=False, stop_at=5)
    train(cut, ToyWindows(), None, TrainConfig(**cfg, cuda_graph=False), tmp_path / "cut", ctx=ctx, seed=1,
          meta=meta, progress=False, resume=True)
    for a, b, c in zip(runs["eager"].parameters(), runs["graphed"].parameters(), cut.parameters(), strict=True):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(c, a, rtol=1e-4, atol=1e-6)
