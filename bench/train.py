"""Training throughput per model: samples/s of full optimizer steps, and for the DiTs the model FLOP utilisation.

    python bench/train.py --device cpu            # the h100 config's models on the 40 x 40 cloth, small batches
    python bench/train.py --device cuda --batch 256

One step = forward + backward + AdamW step on synthetic windows of the config's template, exactly as the trainer
runs it (bf16 autocast on CUDA). The prior's sample is one single-step graph; the Residual DiT's is one window with
its prior displacements precomputed (the `--cache-prior` path, so the number is the DiT's own); the DDPM's is one
window. FLOPs are counted with torch's FlopCounterMode on one step; utilisation is against the card's dense bf16 peak.
Each run replaces its section of results/bench-train.md (bench/provenance.py: keyed by the device's name and the
settings: compile scope and mode, overrides, SDPA kernel, models, batches), rewritten after every measured row.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from functools import partial
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.provenance import device_name, write_results  # noqa: E402
from bench.sdpa import SDPA_BACKENDS, sdpa_backend  # noqa: E402
from bench.synthetic import synthetic_windows  # noqa: E402
from models.decoder import future_displacements  # noqa: E402
from models.dit.flops import count_flops  # noqa: E402
from models.graph import MeshGraph  # noqa: E402
from pipeline.config import load_config, make_template  # noqa: E402
from pipeline.stages import build_model  # noqa: E402
from pipeline.trainer import COMPILE_MODES, COMPILE_SCOPES, LossModule, compiled_forward, make_optimizer  # noqa: E402

# Dense bf16 tensor-core peaks (FLOP/s) by device-name fragment, for the utilisation column.
BF16_PEAK = {"H100": 989e12, "H200": 989e12, "A100": 312e12}


def build_step(kind: str, cfg, graph, template, batch: int, device: torch.device):
    """(model, loss module, synthetic data, make_step) for full optimizer steps on `batch` windows, as the trainer
    runs them (make_step(data, forward) -> a step closure)."""
    torch.manual_seed(0)
    model = build_model(kind, cfg, graph).to(device).train()
    objective = None
    if kind == "residual":
        objective = lambda m, b: m.loss(b, b["prior_disp"])  # noqa: E731
    module = LossModule(model, objective)
    optimizer = make_optimizer(model, cfg.train_config(kind))
    autocast = (partial(torch.autocast, "cuda", dtype=torch.bfloat16) if device.type == "cuda"
                else contextlib.nullcontext)

    data = synthetic_windows(template, batch, device)
    if kind == "residual":
        residual = future_displacements(data["hist"], data["future"])
        data["prior_disp"] = 0.9 * residual
        model.fit_scale(residual - data["prior_disp"], data["grasp_mask"])

    def make_step(batch_data: dict, forward):
        def step():
            with autocast():
                loss, _ = forward(batch_data)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        return step

    return model, module, data, make_step


def bench_model(kind: str, cfg, graph, template, batch: int, steps: int, device: torch.device,
                compile_scope: str | None = None, compile_mode: str = "default") -> dict:
    model, module, data, make_step = build_step(kind, cfg, graph, template, batch, device)
    # FLOPs grow linearly with the batch: count them eagerly on a few windows, so that a batch that only fits
    # compiled (the prior at 256 on an 80 GB card) can still be measured.
    counted = min(batch, 4)
    few = {k: v[:counted] for k, v in data.items()}
    flops_per_step = count_flops(make_step(few, module)) * batch / counted
    with compiled_forward(model, module, compile_scope, compile_mode) as forward:
        step = make_step(data, forward)
        t_compile = time.perf_counter()
        for _ in range(2 + 2 * bool(compile_scope)):  # warm-up (allocator, cuBLAS heuristics, compiling)
            step()
        sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
        sync()
        warmup_s = time.perf_counter() - t_compile
        t0 = time.perf_counter()
        for _ in range(steps):
            step()
        sync()
        seconds = (time.perf_counter() - t0) / steps
    params = sum(p.numel() for p in model.parameters() if p.requires_grad)
    row = {"model": kind, "params_m": params / 1e6, "batch": batch, "steps_per_s": 1 / seconds,
           "samples_per_s": batch / seconds, "tflops_per_s": flops_per_step / seconds / 1e12, "mfu": None,
           "warmup_s": warmup_s}
    peak = next((v for k, v in BF16_PEAK.items() if device.type == "cuda" and k in device_name(str(device))), None)
    if peak is not None:
        row["mfu"] = flops_per_step / seconds / peak
    return row


PREAMBLE = """# Training throughput

Full optimizer steps (forward + backward + AdamW) on synthetic windows; bf16 autocast on CUDA.
prior: one sample = one single-step graph; residual: one window, prior displacements precomputed (`--cache-prior`);
ddpm: one window. MFU = model FLOP/s (FlopCounterMode) / dense bf16 peak."""


def render(rows: list[dict], config: str, vertices: int) -> str:
    lines = [f"- config: {config} ({vertices} vertices)", "",
             "| model | params (M) | batch | steps/s | samples/s | TFLOP/s | MFU | warm-up (s) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        mfu = f"{100 * r['mfu']:.1f}%" if r["mfu"] is not None else "-"
        lines.append(f"| {r['model']} | {r['params_m']:.2f} | {r['batch']} | {r['steps_per_s']:.2f} | "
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
    parser.add_argument("--compile", nargs="?", const="blocks", default=None, choices=COMPILE_SCOPES,
                        help="time through torch.compile: each repeated block (default) or the whole loss")
    parser.add_argument("--compile-mode", default="default", choices=COMPILE_MODES, help="torch.compile's mode")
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
    compiled = "" if not args.compile else f"torch.compile ({args.compile}" + (
        f", {args.compile_mode})" if args.compile_mode != "default" else ")")
    # The models and batches are part of the key: a later run of other models keeps this run's section.
    settings = [f"{torch.get_num_threads()} threads" if not cuda else "", compiled, *args.overrides,
                "" if args.sdpa == "auto" else f"SDPA {args.sdpa}", args.models.replace(",", " + "),
                "batch " + " / ".join(str(b) for b in batches)]
    out = Path(args.out)
    rows = []
    for kind in args.models.split(","):
        for batch in batches:
            with sdpa_backend(args.sdpa):
                row = bench_model(kind, cfg, graph, template, batch, steps, device, compile_scope=args.compile,
                                  compile_mode=args.compile_mode)
            print(json.dumps(row))
            rows.append(row)
            if device.type == "cuda":
                torch.cuda.empty_cache()
            # Written after every row: a run ended by a timeout (the GPU calls have one) keeps what it measured.
            write_results(out, PREAMBLE, args.device, settings, render(rows, args.config, template.num_vertices))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
