"""The shared trainer: learning, exact resume, sampler partitioning, schedule and checkpoint contents."""

from __future__ import annotations

import json
import math
import time

import pytest
import torch
from trainer_toy import ToyModel, ToyWindows

from pipeline.checkpoint import load_file
from pipeline.distributed import DistContext
from pipeline.trainer import EMA, GlobalBatchSampler, TrainConfig, compiled_forward, lr_factor, train

CPU = DistContext(rank=0, local_rank=0, world_size=1, device=torch.device("cpu"))
META = {"kind": "prior", "config": {"name": "toy"}, "template_hash": "abc123", "seed": 0}


def _cfg(**kw) -> TrainConfig:
    base = dict(steps=12, batch_size=8, lr=3e-3, warmup_steps=2, log_every=1, val_every=4, val_batches=2,
                ckpt_every=4, ema_decay=0.9)
    return TrainConfig(**{**base, **kw})


def _losses(path) -> dict[int, float]:
    return {r["step"]: r["loss"] for r in map(json.loads, path.read_text().splitlines()) if "loss" in r}


def test_loss_falls_tenfold(tmp_path):
    torch.manual_seed(0)
    model = ToyModel()
    cfg = _cfg(steps=300, batch_size=16, lr=1e-2, warmup_steps=10, val_every=300, ckpt_every=0, log_every=10)
    result = train(model, ToyWindows(), ToyWindows(num=32, seed=1), cfg, tmp_path, ctx=CPU, seed=0, meta=META,
                   progress=False)
    losses = _losses(tmp_path / "metrics.jsonl")
    assert losses[300] < losses[10] / 10
    assert result.val_loss is not None and result.val_loss < losses[10] / 10
    # The model's metrics (0-d tensors) are logged as numbers with the loss: rmse = sqrt(loss) at each step.
    records = [r for r in map(json.loads, (tmp_path / "metrics.jsonl").read_text().splitlines()) if "loss" in r]
    assert len(records) == 30 and all(r["rmse"] == pytest.approx(r["loss"] ** 0.5, rel=1e-6) for r in records)


def _uninterrupted(cfg: TrainConfig, out_dir) -> ToyModel:
    """The reference run a cut-and-resumed run must equal."""
    torch.manual_seed(0)
    full = ToyModel()
    train(full, ToyWindows(), ToyWindows(num=16, seed=1), cfg, out_dir, ctx=CPU, seed=3, meta=META, progress=False)
    return full


def test_resume_continues_exactly(tmp_path):
    cfg = _cfg()
    full = _uninterrupted(cfg, tmp_path / "full")

    torch.manual_seed(0)
    part = ToyModel()
    train(part, ToyWindows(), ToyWindows(num=16, seed=1), cfg, tmp_path / "part", ctx=CPU, seed=3, meta=META,
          progress=False, stop_at=5)  # "killed" after step 5; its last checkpoint is the one written at stop
    torch.manual_seed(999)  # a fresh process: different global RNG, different init
    resumed = ToyModel(hidden=32)
    train(resumed, ToyWindows(), ToyWindows(num=16, seed=1), cfg, tmp_path / "part", ctx=CPU, seed=3, meta=META,
          progress=False, resume=True)

    full_losses, part_losses = _losses(tmp_path / "full" / "metrics.jsonl"), _losses(tmp_path / "part" / "metrics.jsonl")
    assert sorted(part_losses) == list(range(1, 13))  # no duplicated or missing steps in the log
    for step in range(6, 13):
        assert part_losses[step] == full_losses[step], step
    for a, b in zip(full.state_dict().values(), resumed.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    last_full, last_part = load_file(tmp_path / "full" / "last.pt"), load_file(tmp_path / "part" / "last.pt")
    for k in last_full["ema"]:
        assert torch.equal(last_full["ema"][k], last_part["ema"][k])


def test_resume_without_checkpoint_names_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="resume.pt"):
        train(ToyModel(), ToyWindows(), None, _cfg(), tmp_path, ctx=CPU, seed=0, meta=META, progress=False,
              resume=True)


def test_exported_checkpoint_contents(tmp_path):
    cfg = _cfg(steps=4, export_bf16=True)
    train(ToyModel(), ToyWindows(), None, cfg, tmp_path, ctx=CPU, seed=0, meta=META, progress=False)
    ckpt = load_file(tmp_path / "last.pt")
    assert ckpt["kind"] == "prior" and ckpt["template_hash"] == "abc123" and ckpt["step"] == 4 and ckpt["finished"]
    assert ckpt["config"] == {"name": "toy"} and ckpt["train_config"]["steps"] == 4
    assert ckpt["model"]["net.0.weight"].dtype == torch.bfloat16
    assert ckpt["model"]["calls"].dtype == torch.int64 and ckpt["model"]["calls"].item() == 4
    resume = load_file(tmp_path / "resume.pt")
    assert resume["model"]["net.0.weight"].dtype == torch.float32 and resume["step"] == 4
    assert not list(tmp_path.glob(".*tmp*"))  # atomic writes leave no temp files
    train(ToyModel(), ToyWindows(), None, _cfg(steps=2, export_ema_only=True), tmp_path / "ema", ctx=CPU, seed=0,
          meta=META, progress=False)
    ema_only = load_file(tmp_path / "ema" / "last.pt")
    assert ema_only["model"] is None and ema_only["ema"]["net.0.weight"].dtype == torch.float32


def test_sampler_ranks_partition_the_global_batch():
    one = GlobalBatchSampler(num_items=10, global_batch=4, seed=5)
    ranks = [GlobalBatchSampler(num_items=10, global_batch=4, seed=5, rank=r, world_size=2) for r in range(2)]
    for step in range(7):
        assert torch.equal(torch.cat([s.indices(step) for s in ranks]), one.indices(step))
    # every epoch is a permutation: 5 global batches of 4 cover 2 epochs of 10 items exactly twice each
    seen = torch.cat([one.indices(s) for s in range(5)])
    assert torch.equal(torch.bincount(seen, minlength=10), torch.full((10,), 2))
    assert not torch.equal(one.indices(0), GlobalBatchSampler(10, 4, seed=6).indices(0))
    with pytest.raises(ValueError, match="not divisible"):
        GlobalBatchSampler(10, 5, seed=0, rank=0, world_size=2)


def test_lr_schedule_warmup_then_cosine():
    cfg = TrainConfig(steps=110, warmup_steps=10, min_lr_ratio=0.1)
    assert lr_factor(0, cfg) == pytest.approx(0.1)
    assert lr_factor(9, cfg) == pytest.approx(1.0)
    assert lr_factor(60, cfg) == pytest.approx(0.1 + 0.9 * 0.5)
    assert lr_factor(110, cfg) == pytest.approx(0.1)
    factors = [lr_factor(s, cfg) for s in range(10, 111)]
    assert all(a >= b for a, b in zip(factors, factors[1:], strict=False))


def test_ema_tracks_the_weights():
    model = torch.nn.Linear(2, 1, bias=False)
    ema = EMA(model, decay=0.5)
    with torch.no_grad():
        model.weight.fill_(1.0)
    start = ema.model.weight.clone()
    ema.update(model)  # decay ramps: min(0.5, 2/11)
    d = 2 / 11
    assert torch.allclose(ema.model.weight, d * start + (1 - d) * 1.0)


def test_bad_train_config_is_rejected(tmp_path):
    with pytest.raises(ValueError, match="ema_decay"):
        train(ToyModel(), ToyWindows(), None, _cfg(ema_decay=1.0), tmp_path, ctx=CPU, seed=0, meta=META,
              progress=False)
    assert math.isfinite(lr_factor(0, TrainConfig(warmup_steps=0)))


def test_time_budget_shortens_run_and_schedule(tmp_path):
    from pipeline.trainer import BUDGET_PROBE_STEPS, BUDGET_WARMUP_STEPS, budget_steps

    assert budget_steps(25, 1000, 0.01, 1.0, 10.0) == 25 + int((9.0 - 1.0) / 0.01)
    assert budget_steps(25, 100, 0.01, 1.0, 10.0) == 100  # never longer than configured
    assert budget_steps(25, 1000, 0.01, 20.0, 10.0) == 25  # over budget already: stop now
    probe = BUDGET_WARMUP_STEPS + BUDGET_PROBE_STEPS
    cfg = _cfg(steps=200, time_budget_s=1e-6, ckpt_every=0, val_every=0)
    result = train(ToyModel(), ToyWindows(), None, cfg, tmp_path, ctx=CPU, seed=0, meta=META, progress=False)
    assert result.step == probe
    ckpt = load_file(tmp_path / "last.pt")
    assert ckpt["finished"] and ckpt["scheduled_steps"] == probe
    assert lr_factor(probe, cfg, probe) == pytest.approx(cfg.min_lr_ratio)  # the cosine ends with the run
    assert lr_factor(probe, cfg) > 2 * cfg.min_lr_ratio  # (the configured 200-step cosine would not have)


def test_compile_scope_and_mode_are_checked():
    with pytest.raises(ValueError, match="compile_scope"):
        TrainConfig(compile_scope="everything").validate()
    with pytest.raises(ValueError, match="compile_mode"):
        TrainConfig(compile_mode="fastest").validate()


@pytest.mark.parametrize("scope", ["blocks", "full"])
def test_compiled_forward_passes_the_compile_mode(monkeypatch, scope):
    seen = []

    def fake_compile(fn=None, **kwargs):
        seen.append(kwargs.get("mode"))
        return fn

    monkeypatch.setattr(torch, "compile", fake_compile)
    model = ToyModel(noise=0.0, blocks=2)
    with compiled_forward(model, model, scope, "max-autotune-no-cudagraphs"):
        pass
    assert seen and set(seen) == {"max-autotune-no-cudagraphs"}, seen


@pytest.mark.parametrize("scope", ["blocks", "full"])
def test_compiled_forward_trains_like_eager(tmp_path, scope):
    """cfg.compile runs the loss (or each repeated block) through torch.compile: same losses as eager (to float
    tolerance), same weights. No input noise: compiled random ops draw from their own generator."""
    from torch._dynamo.utils import counters

    cfg = _cfg(steps=6, val_every=0, ckpt_every=0, compile_scope=scope)
    runs = {}
    for name, compiled in (("eager", False), ("compiled", True)):
        torch.manual_seed(0)
        model = ToyModel(noise=0.0, blocks=3)
        torch._dynamo.reset()
        counters.clear()
        train(model, ToyWindows(), None, TrainConfig(**{**cfg.__dict__, "compile": compiled}), tmp_path / name,
              ctx=CPU, seed=0, meta=META, progress=False)
        runs[name] = (_losses(tmp_path / name / "metrics.jsonl"), model.state_dict())
        assert all(block._compiled_call_impl is None for block in model.blocks)  # leaves training as it came
        graphs = counters["stats"]["unique_graphs"]
        if not compiled:
            assert graphs == 0
        elif scope == "blocks":  # one graph serves the three blocks (a second where grad mode differs at most)
            assert 1 <= graphs <= 2, graphs
        else:
            assert graphs >= 1
    (eager_losses, eager_state), (compiled_losses, compiled_state) = runs["eager"], runs["compiled"]
    assert sorted(compiled_losses) == list(range(1, 7))
    for step, loss in eager_losses.items():
        assert compiled_losses[step] == pytest.approx(loss, rel=1e-4, abs=1e-6), step
    assert set(compiled_state) == set(eager_state)  # no "_orig_mod." prefixes in what gets saved
    for key, value in eager_state.items():
        torch.testing.assert_close(compiled_state[key], value, rtol=1e-4, atol=1e-5)


def test_a_budget_shortened_run_scales_its_warmup():
    """The run that issue #19 found: steps 40,000 with a 300-step warmup, cut by its time budget to 317 steps, must
    warm up over ~5 % of them and spend the rest on the cosine (not peak at step 300 and decay in 17)."""
    from pipeline.trainer import warmup_steps

    cfg = TrainConfig(steps=40_000, warmup_steps=300, min_lr_ratio=0.05)
    assert warmup_steps(cfg) == 300 and warmup_steps(cfg, 40_000) == 300  # the configured run keeps its warmup
    assert warmup_steps(cfg, 317) == 16 and warmup_steps(cfg, 10_000) == 300 and warmup_steps(cfg, 3) == 1
    assert lr_factor(15, cfg, 317) == pytest.approx(1.0)
    factors = [lr_factor(s, cfg, 317) for s in range(16, 318)]
    assert all(a >= b for a, b in zip(factors, factors[1:], strict=False))
    assert factors[0] == pytest.approx(1.0) and factors[-1] == pytest.approx(0.05)
    assert lr_factor(158, cfg, 317) == pytest.approx(0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * 142 / 301)))


def test_stop_after_ends_with_a_checkpoint_that_resumes_exactly(tmp_path):
    """A run cut by `stop_after_s` (a job's wall-clock limit) and resumed equals the uninterrupted run; the
    training clock carries over and the metrics log records it."""
    cfg = _cfg(steps=12, log_every=2)
    full = _uninterrupted(cfg, tmp_path / "full")
    torch.manual_seed(0)
    part = ToyModel()
    first = train(part, ToyWindows(), ToyWindows(num=16, seed=1), cfg, tmp_path / "part", ctx=CPU, seed=3,
                  meta=META, progress=False, stop_after_s=1e-9)
    assert first.step == 2  # the first wall-clock check (a log step) stops it
    stopped = load_file(tmp_path / "part" / "last.pt")
    assert not stopped["finished"] and stopped["step"] == 2 and stopped["train_seconds"] > 0
    resumed = ToyModel()
    train(resumed, ToyWindows(), ToyWindows(num=16, seed=1), cfg, tmp_path / "part", ctx=CPU, seed=3, meta=META,
          progress=False, resume=True)
    for a, b in zip(full.state_dict().values(), resumed.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    records = [json.loads(line) for line in (tmp_path / "part" / "metrics.jsonl").read_text().splitlines()]
    clock = [r["train_s"] for r in records if "loss" in r]
    assert clock == sorted(clock) and clock[0] > 0 and load_file(tmp_path / "part" / "last.pt")["finished"]
    assert [r["step"] for r in records if "val_loss" in r] == [2, 4, 8, 12]  # a stop also validates
    with pytest.raises(ValueError, match="stop_after_s"):
        train(ToyModel(), ToyWindows(), None, cfg, tmp_path / "bad", ctx=CPU, seed=0, meta=META, progress=False,
              stop_after_s=-1.0)


def test_validation_logs_every_metric_and_the_probe(tmp_path):
    calls = []

    def probe(model):
        calls.append(model.training)
        time.sleep(0.05)  # a probe's rollout takes time: the record's val_s counts it, train_s does not
        return {"rollout15_mse": 0.5}

    cfg = _cfg(steps=8, val_every=4, ema_decay=0.9)
    train(ToyModel(), ToyWindows(), ToyWindows(num=16, seed=1), cfg, tmp_path, ctx=CPU, seed=0, meta=META,
          progress=False, probe=probe)
    vals = [r for r in map(json.loads, (tmp_path / "metrics.jsonl").read_text().splitlines()) if "val_loss" in r]
    assert [r["step"] for r in vals] == [4, 8] and calls == [False, False]  # the probe sees the model in eval mode
    for r in vals:
        assert r["val_rmse"] == pytest.approx(r["val_loss"] ** 0.5, rel=0.2) and "val_rmse_ema" in r
        assert r["probe_rollout15_mse"] == 0.5 and r["train_s"] > 0 and r["val_s"] >= 0.05
