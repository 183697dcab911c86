"""How much of a trained mesh prior's error can the Residual DiT's backbone explain, and how much does the trained
Residual DiT recover? One-window errors on validation windows of a finished run.

For each window (the true 3-frame history, the 5 planned actions) the script scores, as Global MSE over the 5 steps
(mean squared coordinate error over all vertices, in 1e-5 m^2, as `mpd evaluate` at horizon 5 but from every
window's true history, not only the rollout's start):

- Hold-still (free vertices stay put, grasped ones on the command) and the mesh prior (GNN-Only);
- the prior plus the trained Residual DiT's samples at gamma 1 and 0.5 (lambda 0), and plus the mean of K samples;
- the **regression bound**: a fresh network of the Residual DiT's exact architecture trained for `--budget` seconds
  as a plain regressor of the normalized residual R_bar = clip((dQ* - P^G) / S, -1, 1) (its input X = 0, tau = 0,
  squared error on free vertices), on the same training windows and prior. Its error is what this backbone, at this
  training time, can take off the prior by predicting the conditional mean; `explained` = 1 - its error / prior's.

Why it matters: under squared error a sample from a calibrated generative residual costs its own spread on top of
its mean's error, so sampling helps only where the residual is mostly explainable; the mean of K samples shrinks the
spread K-fold. The regression bound says how much there is to explain.

    python -m experiments.residual_bound --config cpu --budget 600

writes results/studies/residual-bound.md (one section per run and device). It runs on the CPU.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

from bench.provenance import write_results
from dataset.loader import WindowDataset, load_split_template
from models.decoder import future_displacements, integrate_displacements
from models.graph import MeshGraph
from models.residual_dit import ResidualDiT
from pipeline.config import load_config, run_dir_for
from pipeline.metrics import per_step_mse
from pipeline.predictors import KinematicPredictor
from pipeline.trainer import lr_factor, make_optimizer
from pipeline.training_stages import PriorCachedWindows, load_trained, splits_dir

ROOT = Path(__file__).resolve().parents[1]

UNIT = 1e-5  # m^2, the evaluation's Global MSE unit


# --------------------------------------------------------------------------------------------------------------------
#                                                 Window errors
# --------------------------------------------------------------------------------------------------------------------

def window_mse(batch: dict[str, torch.Tensor], disp: torch.Tensor) -> float:
    """Global MSE (1e-5 m^2) of per-step displacements disp (B, H, N, 3) over the window's H steps and windows."""
    q_t = batch["hist"][:, -1]
    pred = integrate_displacements(q_t, disp)                                     # (B, H, N, 3)
    return float(per_step_mse(pred, batch["future"]).mean()) / UNIT


def calibrated_gamma(explained: float) -> float:
    """The gamma at which a sampler exact to the residual's conditional distribution gains most: the explained share,
    clamped to [0, 1] (`sampled_error_ratio`)."""
    return min(max(explained, 0.0), 1.0)


def sampled_error_ratio(explained: float, gamma: float) -> float:
    """E|R - gamma S|^2 / E|R|^2 for a residual R and an independent draw S from R's conditional distribution, when a
    fraction `explained` of E|R|^2 is the conditional mean's (m) and the rest the spread (sigma^2):
    (1 - gamma)^2 |m|^2 + (1 + gamma^2) sigma^2. A perfect sampler thus gains at most explained^2 (at gamma =
    explained), and at gamma 1 it doubles the unexplained part: it pays only where most of the residual is explained."""
    f = calibrated_gamma(explained)
    return (1.0 - gamma) ** 2 * f + (1.0 + gamma**2) * (1.0 - f)


def regressed_residual(net: ResidualDiT, batch: dict[str, torch.Tensor], prior_disp: torch.Tensor) -> torch.Tensor:
    """The regressor's normalized residual (B, H, N, 3): the velocity head read at X = 0, tau = 0."""
    ctx = net.context(batch, prior_disp)
    x = torch.zeros_like(prior_disp)
    return net.velocity(x, torch.zeros(x.shape[0], device=x.device), ctx)


class WindowSubset:
    """The rows `rows` of a window dataset, as a dataset (so the prior is cached for those windows only)."""

    def __init__(self, data: WindowDataset, rows: torch.Tensor):
        self.data, self.rows = data, rows

    def __len__(self) -> int:
        return len(self.rows)

    def get_batch(self, indices: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.data.get_batch(self.rows[torch.as_tensor(indices).cpu()])


def load_run(config: str, run_dir: Path | None):
    """(config, run directory, trained prior, trained Residual DiT) of a finished run; FileNotFoundError or
    ValueError (one line) where it lacks them or they were trained under other settings."""
    cfg = load_config(config)
    run_dir = run_dir or run_dir_for(cfg)
    return cfg, run_dir, load_trained(run_dir, "prior", config=cfg), load_trained(run_dir, "residual", config=cfg)


def sampled_windows(run_dir: Path, split: str, prior, count: int, seed: int, chunk: int):
    """(the split's window dataset, `count` of its windows drawn with `seed` (0: all) with the prior cached)."""
    data = WindowDataset(splits_dir(run_dir) / f"{split}.zarr")
    rows = torch.randperm(len(data), generator=torch.Generator().manual_seed(seed))[:count or len(data)]
    return data, PriorCachedWindows(WindowSubset(data, rows.sort().values), prior, chunk)


def first_windows(windows: PriorCachedWindows, count: int | None = None) -> dict[str, torch.Tensor]:
    """The first `count` windows (default: all) of a cached subset as one batch of tensors."""
    total = len(windows) if count is None else min(count, len(windows))
    return {k: v for k, v in windows.get_batch(torch.arange(total)).items() if torch.is_tensor(v)}


def drawn_samples(net: ResidualDiT, windows: dict[str, torch.Tensor], count: int, steps: int,
                  generator: torch.Generator, chunk: int) -> list[torch.Tensor]:
    """`count` sampled physical residuals of the Residual DiT (each (W, H, N, 3), Heun `steps`, eager), over all
    windows in chunks of `chunk`."""
    return [torch.cat([net.sample(b, b["prior_disp"], steps=steps, generator=generator, acceleration="none")
                       for b in chunks(windows, chunk)]) for _ in range(count)]


def baseline_scores(windows: dict[str, torch.Tensor]) -> dict[str, float]:
    """Window Global MSE of Hold-still (free vertices stay, grasped ones follow the command) and the prior alone."""
    hold_disp = future_displacements(windows["hist"], KinematicPredictor(0.0).predict(windows))
    scores = {"Hold-still": window_mse(windows, hold_disp),
              "GNN-Only (the prior)": window_mse(windows, windows["prior_disp"])}
    print(f"prior {scores['GNN-Only (the prior)']:.3f}, hold-still {scores['Hold-still']:.3f}", flush=True)
    return scores


def chunks(batch: dict[str, torch.Tensor], size: int):
    total = batch["hist"].shape[0]
    for start in range(0, total, size):
        yield {k: v[start:start + size] for k, v in batch.items()}


# --------------------------------------------------------------------------------------------------------------------
#                                                 Regression bound
# --------------------------------------------------------------------------------------------------------------------

def regression_loss(net: ResidualDiT, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """Squared error of the regressed R_bar on free vertices, pooled over the batch's free coordinates."""
    target = net.normalized_residual(batch, batch["prior_disp"])                   # (B, H, N, 3)
    free = (~batch["grasp_mask"].bool()).float()[:, None, :, None]
    pred = regressed_residual(net, batch, batch["prior_disp"])
    return ((pred - target).pow(2) * free).sum() / (free.sum() * target.shape[1] * 3)


def train_timed(net: ResidualDiT, train: PriorCachedWindows, tcfg, budget_s: float, eval_every: int, seed: int,
                step_loss: Callable[[ResidualDiT, dict[str, torch.Tensor]], torch.Tensor],
                evaluate: Callable[[], dict], max_steps: int | None = None, label: str = "") -> list[dict]:
    """Train `net` on `step_loss` for budget_s seconds or max_steps steps, whichever ends first (the residual
    stage's optimizer, batch, warmup and cosine, the cosine's length the given steps or estimated from the first 50
    steps' rate); `evaluate()` (in eval mode) returns a dict of scores, logged at step 0, every `eval_every` steps
    and at the end. Returns the curve: one dict per evaluation with its step and minutes."""
    opt = make_optimizer(net, tcfg)
    generator = torch.Generator().manual_seed(seed)
    curve, step, total, start = [], 0, max_steps, time.perf_counter()

    def record() -> None:
        net.eval()
        with torch.no_grad():
            scores = evaluate()
        net.train()
        curve.append({"step": step, "minutes": (time.perf_counter() - start) / 60, **scores})
        shown = "  ".join(f"{k} {v:.3f}" for k, v in scores.items())
        print(f"  {label} step {step:>6}  {curve[-1]['minutes']:5.1f} min  {shown}", flush=True)

    record()
    net.train()
    while (elapsed := time.perf_counter() - start) < budget_s and (max_steps is None or step < max_steps):
        if step == 50 and max_steps is None:
            total = max(100, int(50 * budget_s / elapsed))
        for group in opt.param_groups:
            group["lr"] = tcfg.lr * lr_factor(step, tcfg, total if total else 10**9)
        batch = train.get_batch(torch.randint(0, len(train), (tcfg.batch_size,), generator=generator))
        loss = step_loss(net, batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        if step % eval_every == 0:
            record()
    if curve[-1]["step"] != step:
        record()
    return curve


def train_regressor(net: ResidualDiT, train: PriorCachedWindows, val: dict[str, torch.Tensor], tcfg, budget_s: float,
                    eval_every: int, seed: int, chunk: int, max_steps: int | None = None,
                    train_probe: dict[str, torch.Tensor] | None = None) -> list[dict]:
    """Train `net` as a regressor of R_bar (`train_timed` on `regression_loss`); returns its validation curve
    (`mse`, and `train_mse` on `train_probe`, training windows, where given: a validation error that stalls while
    the training error falls is a regressor short of data). Step 0 is the prior's own error (a fresh network
    outputs 0, adaLN-Zero)."""

    def corrected(windows: dict[str, torch.Tensor]) -> float:
        disp = torch.cat([b["prior_disp"] + regressed_residual(net, b, b["prior_disp"]) * net.residual_scale
                          for b in chunks(windows, chunk)])
        return window_mse(windows, disp)

    def evaluate() -> dict:
        return {"mse": corrected(val), "train_mse": corrected(train_probe) if train_probe is not None else math.nan}

    return train_timed(net, train, tcfg, budget_s, eval_every, seed, regression_loss, evaluate, max_steps,
                       label="regressor")


# --------------------------------------------------------------------------------------------------------------------
#                                                     Main
# --------------------------------------------------------------------------------------------------------------------

def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", default="cpu", help="the finished run's config (its run directory is read)")
    parser.add_argument("--run-dir", type=Path, default=None, help="default: the config's run directory")
    parser.add_argument("--budget", type=float, default=600.0, help="seconds of regressor training")
    parser.add_argument("--windows", type=int, default=512, help="validation windows scored")
    parser.add_argument("--train-windows", type=int, default=0, help="regressor's training windows (0: all)")
    parser.add_argument("--samples", type=int, default=4, help="K, the samples averaged for the mean row")
    parser.add_argument("--heun-steps", type=int, default=10, help="Heun steps per sample (NFE = 2 x steps)")
    parser.add_argument("--eval-every", type=int, default=500)
    parser.add_argument("--threads", type=int, default=0, help="CPU intra-op threads (0 = torch default)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "studies" / "residual-bound.md")
    args = parser.parse_args(argv)
    if (args.budget <= 0 or args.windows < 1 or args.train_windows < 0 or args.samples < 1 or args.heun_steps < 1
            or args.eval_every < 1):
        print("error: --budget, --windows, --samples, --heun-steps and --eval-every must be positive, "
              "--train-windows at least 0", file=sys.stderr)
        return 2
    try:
        cfg, run_dir, prior, dit = load_run(args.config, args.run_dir)
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}".splitlines()[0], file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    tcfg = cfg.train_config("residual")
    chunk = 256

    val_data, val = sampled_windows(run_dir, "val", prior, args.windows, args.seed, chunk)
    val = first_windows(val)
    prior_disp = val["prior_disp"]
    scores = baseline_scores(val)

    generator = torch.Generator().manual_seed(args.seed + 1)
    samples = drawn_samples(dit, val, args.samples, args.heun_steps, generator, chunk)
    one = samples[0]
    scores["Residual DiT sample, gamma 1"] = window_mse(val, prior_disp + one)
    scores["Residual DiT sample, gamma 0.5"] = window_mse(val, prior_disp + 0.5 * one)
    scores[f"mean of {args.samples} samples, gamma 1"] = window_mse(val, prior_disp + torch.stack(samples).mean(0))
    spread = float(torch.stack(samples).std(0).pow(2).mean().sqrt()) if args.samples > 1 else math.nan
    print(json.dumps(scores, indent=1), flush=True)

    started = time.perf_counter()
    train_data, train = sampled_windows(run_dir, "train", prior, args.train_windows, args.seed + 3, chunk)
    train_probe = first_windows(train, args.windows)
    cache_s = time.perf_counter() - started
    net = ResidualDiT(dit.config, MeshGraph.from_template(load_split_template(splits_dir(run_dir)), "cpu"))
    net.residual_scale.copy_(dit.residual_scale)
    net.scale_fitted.fill_(True)
    curve = train_regressor(net, train, val, tcfg, args.budget, args.eval_every, args.seed + 2, chunk,
                            train_probe=train_probe)
    best = min(point["mse"] for point in curve)
    scores["regression bound (same backbone)"] = curve[-1]["mse"]

    base = scores["GNN-Only (the prior)"]
    explained = 1 - curve[-1]["mse"] / base
    gamma_best = calibrated_gamma(explained)
    table = ["| predictor | window Global MSE (1e-5 m^2) | vs the prior |", "|---|---:|---:|"]
    table += [f"| {name} | {value:.3f} | {100 * (value / base - 1):+.1f} % |" for name, value in scores.items()]
    fifth = [p for p in curve if p["minutes"] >= 0.8 * curve[-1]["minutes"]]
    body = "\n".join([
        f"- run: `{run_dir}` (config `{args.config}`), {args.windows} validation windows of {len(val_data)}, seed "
        f"{args.seed}; samples: Heun {args.heun_steps} steps (NFE {2 * args.heun_steps}), eager float32",
        f"- residual rms over vertices, steps and coordinates: "
        f"{float((future_displacements(val['hist'], val['future']) - prior_disp).pow(2).mean().sqrt()):.2e} m; "
        f"the DiT's sample spread (std over {args.samples} samples, rms): {spread:.2e} m",
        f"- regressor: {len(train)} of {len(train_data)} training windows (prior cached in {cache_s:.0f} s), "
        f"{curve[-1]['step']} steps x {tcfg.batch_size} in {curve[-1]['minutes']:.1f} min, lr {tcfg.lr}; "
        f"best {best:.3f}; over its last fifth "
        f"{fifth[0]['mse']:.3f} -> {fifth[-1]['mse']:.3f}",
        f"- **explained by the backbone's regression: {100 * explained:.1f} %** of the prior's window error",
        f"- what that allows a sampler exact to the residual's conditional distribution (its mean the regressor's, the "
        f"rest spread; `sampled_error_ratio`): at best {100 * (sampled_error_ratio(explained, gamma_best) - 1):+.1f} "
        f"% at gamma = {gamma_best:.2f}, {100 * (sampled_error_ratio(explained, 1.0) - 1):+.1f} % at gamma 1",
        "",
        *table,
        "",
        f"| regressor step | minutes | validation window Global MSE | on {len(train_probe['hist'])} of its training "
        "windows |",
        "|---:|---:|---:|---:|",
        *[f"| {p['step']} | {p['minutes']:.1f} | {p['mse']:.3f} | {p['train_mse']:.3f} |" for p in curve],
    ])
    settings = [f"run {run_dir.name}", f"{len(train)} training windows" if args.train_windows else "",
                f"{torch.get_num_threads()} threads"]
    preamble = ("# The residual bound: what the Residual DiT could take off the prior\n\n"
                + __doc__.split("\n\n    python")[0])
    write_results(args.out, preamble, "cpu", settings, body, argv)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
