"""Training throughput per model: samples/s of the trainer's own optimizer steps, plain, compiled and graphed.

    python -m bench.train --device cpu            # the h100 config's models on the 40 x 40 cloth, small batches
    python -m bench.train --device cuda --batch 64 256 --modes plain compiled graphed compiled+graphed

One step is `pipeline.train_step`'s, as `mpd train` runs it: gather the batch from device-resident windows, forward
under bf16 autocast (CUDA), backward, clip the gradient norm, fused AdamW, EMA. "plain" is the eager `PlainStep`,
"compiled" the same with each repeated block through torch.compile (`compile_scope = "blocks"`), "graphed" the
`GraphedStep` replayed as one CUDA graph, "compiled+graphed" both (what the h100 config trains with). The prior's
sample is one single-step graph; the Residual DiT's is one window with its prior displacements precomputed (the
`--cache-prior` path, so the number is the DiT's own); the DDPM's is one window. FLOPs are counted with torch's
FlopCounterMode on one eager forward + backward; utilisation is against the card's dense bf16 peak. Each run replaces
its section of results/bench-train.md (bench/provenance.py), rewritten after every measured row.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time
from pathlib import Path

import torch

from bench.provenance import device_name, write_results
from bench.sdpa import SDPA_BACKENDS, sdpa_backend
from bench.synthetic import synthetic_windows
from models.decoder import future_displacements
from models.dit.flops import count_flops
from models.graph import MeshGraph
from pipeline.config import load_config, make_template
from pipeline.train_step import GraphedStep, PlainStep, autocast_for, make_optimizer, set_capturable
from pipeline.trainer import COMPILE_MODES, COMPILE_SCOPES, EMA, LossModule, compiled_forward
from pipeline.training_stages import build_model

ROOT = Path(__file__).resolve().parent.parent

# Dense bf16 tensor-core peaks (FLOP/s) by device-name fragment, for the utilisation column.
BF16_PEAK = {"H100": 989e12, "H200": 989e12, "A100": 312e12}
MODES = ("plain", "compiled", "graphed", "compiled+graphed")


class SyntheticWindows:
    """A WindowSource over `count` synthetic windows held on the device (what the memory loader serves)."""

    def __init__(self, windows: dict[str, torch.Tensor]):
        self.windows = windows
        self.count = next(iter(windows.values())).shape[0]

    def __len__(self) -> int:
        return self.count

    def get_batch(self, indices: torch.Tensor) -> dict[str, torch.Tensor]:
        device = next(iter(self.windows.values())).device
        idx = torch.as_tensor(indices, device=device).reshape(-1) % self.count
        return {k: v.index_select(0, idx) for k, v in self.windows.items()}


@contextlib.contextmanager
def trainer_step(kind: str, cfg, graph, template, batch: int, device: torch.device, mode: str = "plain",
                 compile_mode: str = "default", compile_scope: str = "blocks"):
    """Yield (model, step(i): run the i-th step, FLOPs per step) for `mode` steps on `batch` synthetic windows, built
    as the trainer builds them, inside their compile context."""
    torch.manual_seed(0)
    tcfg = cfg.train_config(kind)
    model = build_model(kind, cfg, graph).to(device).train()
    objective = (lambda m, b: m.loss(b, b["prior_disp"])) if kind == "residual" else None  # noqa: E731
    module = LossModule(model, objective)
    windows = synthetic_windows(template, batch, device)
    if kind == "residual":
        residual = future_displacements(windows["hist"], windows["future"])
        windows["prior_disp"] = 0.9 * residual
        model.fit_scale(residual - windows["prior_disp"], windows["grasp_mask"])
    data = SyntheticWindows(windows)
    graphed = "graphed" in mode and device.type == "cuda"
    optimizer = make_optimizer(model, tcfg, capturable=graphed)
    set_capturable(optimizer, graphed, device)
    ema = EMA(model, tcfg.ema_decay) if tcfg.ema_decay > 0 else None
    autocast = autocast_for(device, True)
    # FLOPs grow linearly with the batch: counted eagerly on a few windows, so a batch that only fits compiled can
    # still be measured.
    few = data.get_batch(torch.arange(min(batch, 4), device=device))
    with autocast():
        loss, _ = module(few)
    flops_per_step = count_flops(loss.backward) * batch // len(few["hist"])
    optimizer.zero_grad(set_to_none=True)
    order = torch.randperm(1 << 20)
    scope = compile_scope if "compiled" in mode else None
    with compiled_forward(model, module, scope, compile_mode) as forward:
        if graphed:
            step = GraphedStep(forward, model, optimizer, ema, tcfg.grad_clip, data, device, True, batch)
        else:
            step = PlainStep(forward, model, optimizer, ema, tcfg.grad_clip, data, device, autocast)
        yield model, lambda i: step(order[i * batch % len(order):][:batch]), flops_per_step


def bench_model(kind: str, cfg, graph, template, batch: int, steps: int, device: torch.device,
                mode: str = "plain", compile_mode: str = "default", compile_scope: str = "blocks") -> dict:
    warmup = 6 if device.type == "cuda" else 1  # compiling, capture, allocator, cuBLAS heuristics
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    with trainer_step(kind, cfg, graph, template, batch, device, mode, compile_mode, compile_scope) as (
            model, step, flops):
        t_warm = time.perf_counter()
        for i in range(warmup):
            step(i)
        sync()
        warmup_s = time.perf_counter() - t_warm
        t0 = time.perf_counter()
        for i in range(steps):
            step(warmup + i)
        sync()
        seconds = (time.perf_counter() - t0) / steps
    params = sum(p.numel() for p in model.parameters() if p.requires_grad)
    row = {"model": kind, "mode": mode, "params_m": params / 1e6, "batch": batch, "steps_per_s": 1 / seconds,
           "samples_per_s": batch / seconds, "tflops_per_s": flops / seconds / 1e12, "mfu": None,
           "warmup_s": warmup_s}
    peak = next((v for k, v in BF16_PEAK.items() if device.type == "cuda" and k in device_name(str(device))), None)
    if peak is not None:
        row["mfu"] = flops / seconds / peak
    return row


PREAMBLE = """# Training throughput

The trainer's optimizer steps (`pipeline/train_step.py`: batch gather, forward, backward, clipping, fused AdamW, EMA)
on synthetic windows held on the device; bf16 autocast on CUDA. plain = eager; compiled = each repeated block through
torch.compile; graphed = the whole step replayed as one CUDA graph; compiled+graphed = both (`mpd train` on one GPU).
prior: one sample = one single-step graph; residual: one window, prior displacements precomputed (`--cache-prior`);
ddpm: one window. MFU = model FLOP/s (FlopCounterMode) / dense bf16 peak."""


def render(rows: list[dict], config: str, vertices: int) -> str:
    lines = [f"- config: {config} ({vertices} vertices)", "",
             "| model | params (M) | step | batch | steps/s | samples/s | TFLOP/s | MFU | warm-up (s) |",
             "|---|---:|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        mfu = f"{100 * r['mfu']:.1f}%" if r["mfu"] is not None else "-"
        lines.append(f"| {r['model']} | {r['params_m']:.2f} | {r['mode']} | {r['batch']} | {r['steps_per_s']:.2f} | "
                     f"{r['samples_per_s']:,.1f} | {r['tflops_per_s']:.3f} | {mfu} | {r['warmup_s']:.1f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--config", default="h100", help="whose model sizes and template to time")
    parser.add_argument("--batch", type=int, nargs="+", default=None,
                        help="samples per step, several allowed (default 4 on CPU, 256 on CUDA)")
    parser.add_argument("--steps", type=int, default=None, help="timed steps (default 3 on CPU, 20 on CUDA)")
    parser.add_argument("--models", default="prior,residual,ddpm")
    parser.add_argument("--modes", nargs="+", default=None, choices=MODES,
                        help="steps to time (default: plain on CPU, every mode on CUDA)")
    parser.add_argument("--compile-mode", default="default", choices=COMPILE_MODES, help="torch.compile's mode")
    parser.add_argument("--compile-scope", default="blocks", choices=COMPILE_SCOPES,
                        help="compiled modes: each repeated block (the trainer's default) or the whole loss")
    parser.add_argument("--sdpa", default="auto", choices=sorted(SDPA_BACKENDS),
                        help="pin scaled_dot_product_attention to one kernel (default: torch's choice)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="config override, e.g. residual.backbone.hidden_dim=768 (repeatable)")
    parser.add_argument("--out", default=str(ROOT / "results" / "bench-train.md"))
    args = parser.parse_args()

    device = torch.device(args.device)
    cuda = device.type == "cuda"
    batches = args.batch or [256 if cuda else 4]
    steps = args.steps or (20 if cuda else 3)
    cfg = load_config(args.config, args.overrides)
    template = make_template(cfg.template)
    graph = MeshGraph.from_template(template, device)
    modes = args.modes or (list(MODES) if cuda else ["plain"])
    if not cuda and any("graphed" in m for m in modes):
        parser.error("graphed steps need --device cuda")
    compile_mode = "" if args.compile_mode == "default" else f"torch.compile {args.compile_mode}"
    compile_scope = "" if args.compile_scope == "blocks" else f"compile scope {args.compile_scope}"
    # The models, modes and batches are part of the key: a later run of other models keeps this run's section.
    settings = [f"{torch.get_num_threads()} threads" if not cuda else "", compile_mode, compile_scope, *args.overrides,
                "" if args.sdpa == "auto" else f"SDPA {args.sdpa}", args.models.replace(",", " + "),
                " / ".join(modes), "batch " + " / ".join(str(b) for b in batches)]
    out = Path(args.out)
    rows = []
    for kind in args.models.split(","):
        for batch, mode in [(b, m) for b in batches for m in modes]:
            with sdpa_backend(args.sdpa):
                row = bench_model(kind, cfg, graph, template, batch, steps, device, mode, args.compile_mode,
                                  args.compile_scope)
            print(json.dumps(row), flush=True)
            rows.append(row)
            if device.type == "cuda":
                torch.cuda.empty_cache()
            # Written after every row: a run ended by a timeout (the GPU calls have one) keeps what it measured.
            write_results(out, PREAMBLE, args.device, settings, render(rows, args.config, template.num_vertices))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
