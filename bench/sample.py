"""Residual DiT sampling speed: latency and windows/s of a full Heun solve (default 50 steps = NFE 100).

    python -m bench.sample --device cpu                         # small: size S, 2 windows
    python -m bench.sample --device cuda --batch 1024 --size B  # the H100 target: 1,024 windows in < 1 s

Compares the eager sampler with the CUDA-graph velocity and torch.compile (CUDA only), bf16 autocast on CUDA.
Each mode is warmed up once (capture / compilation), then timed over --repeats solves. Also reports the model
FLOPs per window (forward FLOPs x NFE, from torch's FlopCounterMode) and the achieved FLOP/s. Results replace this
device's section of results/bench-sample.md (bench/provenance.py; config and seed recorded).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch

from bench.profile.train import kernel_markdown, kernel_table
from bench.provenance import write_results
from bench.sdpa import SDPA_BACKENDS, sdpa_backend
from bench.synthetic import synthetic_windows
from clothsim.template import grid_template
from models.decoder import future_displacements
from models.dit.flops import count_flops
from models.graph import MeshGraph
from models.residual_dit import COMPILE_MODES, PRIOR_TOKEN_LAYOUTS, RESIDUAL_DIT_SIZES, ResidualDiT

ROOT = Path(__file__).resolve().parents[1]


def wake_zero_init(model: torch.nn.Module, seed: int, std: float = 0.02) -> None:
    """Give every all-zero weight (DiT's zero-initialised adaLN modulation and output layers) N(0, std) values.

    A freshly initialised DiT outputs exactly 0, so every sampler mode would return its starting noise unchanged and
    the "vs first" column could never show an accelerated mode drifting; with these weights the sample depends on
    every block, as a trained network's does. Timing and FLOPs are unaffected (same shapes, same kernels)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for param in model.parameters():
            if param.dim() > 1 and not bool(param.any()):
                param.copy_(torch.randn(param.shape, generator=gen) * std)


def timed_solves(model: ResidualDiT, batch, prior, steps: int, mode: str, repeats: int, cuda: bool) -> list[float]:
    model.sample(batch, prior, steps=steps, acceleration=mode)                      # warm-up: capture / compile
    times = []
    for _ in range(repeats):
        if cuda:
            torch.cuda.synchronize()
        start = time.perf_counter()
        model.sample(batch, prior, steps=steps, acceleration=mode)
        if cuda:
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return times


def profiled_solve(model: ResidualDiT, batch, prior, mode: str, steps: int = 2) -> list[str]:
    """Markdown lines: device time per kernel and network evaluation of a `steps`-step solve in `mode` (warm)."""
    from torch.profiler import ProfilerActivity, profile

    model.sample(batch, prior, steps=steps, acceleration=mode)
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        model.sample(batch, prior, steps=steps, acceleration=mode)
        torch.cuda.synchronize()
    nfe = 2 * steps
    rows, total_ms = kernel_table(prof, nfe, top=20)
    return ["", f"Device time per network evaluation, `{mode}` ({nfe} evaluations profiled): {total_ms:.2f} ms", "",
            *kernel_markdown(rows, total_ms, "eval", digits=3)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--batch", type=int, default=None, help="windows per solve (default 1024 on CUDA, 4 on CPU)")
    parser.add_argument("--size", default=None, choices=sorted(RESIDUAL_DIT_SIZES), help="default B on CUDA, S on CPU")
    parser.add_argument("--steps", type=int, default=50, help="Heun steps (NFE = 2 x steps)")
    parser.add_argument("--modes", default=None, help="comma list of none,cuda_graph,compile (CUDA default: all)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--grid", type=int, default=40, help="cloth is grid x grid vertices")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=0, help="CPU intra-op threads (0 = torch default)")
    parser.add_argument("--compile-mode", default="default", choices=COMPILE_MODES,
                        help="torch.compile's mode for the compile mode (e.g. max-autotune-no-cudagraphs)")
    parser.add_argument("--prior-tokens", default="joint", choices=PRIOR_TOKEN_LAYOUTS,
                        help="prior-token layout: own tokens (joint) or summed into the patch tokens")
    parser.add_argument("--sdpa", default="auto", choices=sorted(SDPA_BACKENDS),
                        help="pin scaled_dot_product_attention to one kernel (default: torch's choice)")
    parser.add_argument("--profile", action="store_true",
                        help="also record a 2-step solve of the last mode with torch.profiler: device time per kernel")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "bench-sample.md")
    args = parser.parse_args()

    device = torch.device(args.device)
    cuda = device.type == "cuda"
    if cuda and not torch.cuda.is_available():
        raise SystemExit("error: --device cuda but CUDA is not available")
    batch_size = args.batch or (1024 if cuda else 2)
    size = args.size or ("B" if cuda else "S")
    modes = (args.modes or ("none,cuda_graph,compile" if cuda else "none")).split(",")
    if not cuda and modes != ["none"]:
        raise SystemExit("error: cuda_graph and compile modes need --device cuda")
    torch.manual_seed(args.seed)
    if args.threads:
        torch.set_num_threads(args.threads)
    if cuda:
        torch.backends.cuda.matmul.allow_tf32 = True

    template = grid_template(args.grid, args.grid)
    graph = MeshGraph.from_template(template, device)
    config = dataclasses.replace(RESIDUAL_DIT_SIZES[size], compile_mode=args.compile_mode,
                                 prior_tokens=args.prior_tokens)
    model = ResidualDiT(config, graph).to(device).eval()
    wake_zero_init(model, args.seed + 3)
    batch = synthetic_windows(template, batch_size, device, args.seed)
    # A prior that is the truth minus a small residual at the free vertices.
    truth = future_displacements(batch["hist"], batch["future"])                   # (B, H, N, 3)
    noise = torch.randn(truth.shape, generator=torch.Generator().manual_seed(args.seed + 1)).to(device)
    prior = truth + 1e-3 * noise * (~batch["grasp_mask"])[:, None, :, None]
    model.fit_scale(truth - prior, batch["grasp_mask"])

    one = {k: v[:1] for k, v in batch.items()}
    with torch.no_grad():
        ctx = model.context(one, prior[:1])
        fwd_flops = count_flops(lambda: model.velocity(prior[:1], torch.zeros(1, device=device), ctx))
    nfe = 2 * args.steps
    flops_per_window = fwd_flops * nfe
    params = sum(p.numel() for p in model.parameters())
    tokens = model.net.num_patches * model.net.num_tubelets + ctx.cond_tokens.shape[1]

    rows, reference = [], None
    with sdpa_backend(args.sdpa):
        for mode in modes:
            times = timed_solves(model, batch, prior, args.steps, mode, args.repeats, cuda)
            best = min(times)
            # The same noise through every mode: how far an accelerated sample is from the first mode's (bf16).
            residual = model.sample(batch, prior, steps=args.steps, acceleration=mode,
                                    generator=torch.Generator(device).manual_seed(args.seed + 2))
            reference = residual if reference is None else reference
            diff = float((residual - reference).abs().max() / reference.abs().max().clamp_min(1e-30))
            rows.append(f"| {mode} | {batch_size} | {nfe} | {best:.3f} | {sum(times) / len(times):.3f} | "
                        f"{batch_size / best:,.2f} | {flops_per_window * batch_size / best / 1e12:.2f} | {diff:.1e} |")
            print(rows[-1], flush=True)

        profile_lines = []
        if args.profile and cuda:
            profile_lines = profiled_solve(model, batch, prior, modes[-1])
            print("\n".join(profile_lines), flush=True)

    body = "\n".join([
        f"- model: size {size}, {params / 1e6:.1f} M parameters, {tokens} tokens per window "
        f"(patches x tubelets + action + prior tokens), {args.grid}x{args.grid} cloth; seed {args.seed}",
        f"- model FLOPs per window: {fwd_flops / 1e9:.2f} GFLOP per evaluation, {flops_per_window / 1e9:.1f} GFLOP "
        f"at NFE {nfe}" + (" (bf16 autocast)" if cuda else " (fp32)"),
        "",
        f"- max |sample - sample of `{modes[0]}`| / max |sample of `{modes[0]}`|, same noise: last column",
        "",
        "| mode | windows | NFE | best latency (s) | mean latency (s) | windows/s | achieved TFLOP/s | vs first |",
        "|---|---|---|---|---|---|---|---|",
        *rows,
        *profile_lines,
        "",
        "<details><summary>config</summary>",
        "",
        "```json",
        json.dumps(dataclasses.asdict(config), indent=1),
        "```",
        "</details>",
        "",
    ])
    settings = ["" if cuda else f"{torch.get_num_threads()} threads", f"size {size}",
                "" if args.compile_mode == "default" else f"compile {args.compile_mode}",
                "" if args.sdpa == "auto" else f"SDPA {args.sdpa}",
                "" if args.prior_tokens == "joint" else f"{args.prior_tokens} prior tokens"]
    write_results(args.out, "# Residual DiT sampling benchmark", args.device, settings, body)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
