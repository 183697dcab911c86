"""Where a training step's GPU time goes: device time per CUDA kernel of one model's optimizer step.

    python -m bench.profile.train --device cuda --model prior --batch 256
    python -m bench.profile.train --device cuda --model residual --batch 256 --mode compiled+graphed

Builds the step exactly as bench/train.py times it (the trainer's step in one of its modes, on synthetic windows),
warms it up, then records `--steps` steps with torch.profiler and sums self device time by kernel name. Prints the table and writes it
to results/profile-train.md (bench/provenance.py: one section per device, model, batch and compile scope).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

from bench.provenance import write_results
from bench.train import MODES, trainer_step
from models.graph import MeshGraph
from pipeline.config import load_config, make_template

ROOT = Path(__file__).resolve().parents[2]

TITLE = "# Training step: device time per kernel"


def kernel_markdown(rows: list[tuple[str, int, float]], total_ms: float, per: str, digits: int = 2) -> list[str]:
    """The markdown table of `kernel_table`'s rows, times per `per` (a step, an evaluation); names shortened."""
    def cell(name: str, width: int = 100) -> str:
        return (name if len(name) <= width else name[:width - 3] + "...").replace("|", "/")

    return [f"| kernel | calls/{per} | ms/{per} | share |", "|---|---:|---:|---:|",
            *[f"| `{cell(k)}` | {calls} | {ms:.{digits}f} | {100 * ms / total_ms:.1f}% |" for k, calls, ms in rows]]


def kernel_table(prof, steps: int, top: int) -> tuple[list[tuple[str, int, float]], float]:
    """[(kernel, calls per step, ms per step)] of the `top` most expensive kernels, and all kernels' ms per step."""
    rows = []
    for event in prof.key_averages():
        us = getattr(event, "self_device_time_total", None) or getattr(event, "self_cuda_time_total", 0.0)
        ms = us / 1e3 / steps
        if ms > 0 and str(event.device_type).endswith("CUDA"):
            rows.append((event.key, round(event.count / steps), ms))
    rows.sort(key=lambda row: -row[2])
    return rows[:top], sum(row[2] for row in rows)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--config", default="h100")
    parser.add_argument("--model", default="prior", choices=["prior", "residual", "ddpm"])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--steps", type=int, default=3, help="profiled steps")
    parser.add_argument("--mode", default="plain", choices=MODES,
                        help="the step's mode (bench/train.py); a replayed graph's kernels are not listed, only its time")
    parser.add_argument("--top", type=int, default=25)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "profile-train.md")
    args = parser.parse_args()
    device = torch.device(args.device)
    if device.type != "cuda" or not torch.cuda.is_available():
        print("error: the kernel profile needs --device cuda on a machine with a GPU", file=sys.stderr)
        return 2

    cfg = load_config(args.config)
    template = make_template(cfg.template)
    graph = MeshGraph.from_template(template, device)
    with trainer_step(args.model, cfg, graph, template, args.batch, device, args.mode) as (_, step, _flops):
        for i in range(6):
            step(i)
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        for i in range(args.steps):
            step(6 + i)
        torch.cuda.synchronize()
        wall_ms = (time.perf_counter() - t0) / args.steps * 1e3
        with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
            for i in range(args.steps):
                step(6 + args.steps + i)
            torch.cuda.synchronize()
    rows, device_ms = kernel_table(prof, args.steps, args.top)

    lines = [f"- torch {torch.__version__}; step wall time {wall_ms:.1f} ms (unprofiled), kernels' device time "
             f"{device_ms:.1f} ms per step ({args.batch / wall_ms * 1e3:,.0f} samples/s)", "",
             *kernel_markdown(rows, device_ms, "step")]
    body = "\n".join(lines) + "\n"
    print(body)
    write_results(args.out, TITLE, args.device, [args.model, f"batch {args.batch}", args.mode], body)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
