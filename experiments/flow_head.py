"""Does the Residual DiT's flow matching find the residual's conditional mean? Fresh Residual DiTs of a finished
run's size, one per variant of its output head and loss, trained for the same time on the same windows and prior,
against a regressor of the same backbone; one-window errors on the run's validation windows.

Variants, "<head>[/<loss>]" (`ResidualDiTConfig.prediction`, `.flow_loss`):
- head "velocity" (the paper's) outputs v_phi; head "sample" outputs the endpoint R_hat, and
  v_phi = (R_hat - X_tau) / max(1 - tau, floor). A velocity head at tau = 0 must output E[R | c] - eps, i.e. copy the
  unit-variance noise to well within the residual's ~0.2 rms before its output says anything about the residual; an
  endpoint head at tau = 0 is a regressor of E[R | c].
- loss "velocity" (the paper's L_flow, the default), or "endpoint": |X_tau + (1 - tau) v_hat - R_bar|^2, the same
  loss weighted by (1 - tau)^2.
- "regressor": the backbone trained as a plain regressor of R_bar from X = 0, tau = 0 (`experiments/residual_bound.py`):
  what a flow whose samples sat at the conditional mean would reach in this time.
`--tau-logit-mean m` trains the flows on tau = sigmoid(m + std z) instead of U(0, 1) (`residual.tau_sampling`):
with m < 0 more of training sits near the noise, where the flow's target is the conditional mean.
All are sampled by the paper's Heun ODE. Scored as Global MSE over the window's 5 steps (1e-5 m^2, `window_mse` of
`experiments/residual_bound.py`): the prior plus one sample at gamma 1 and 0.5, plus the mean of K samples, plus the
solve from X_0 = 0 (the source's mean: deterministic, but a start the flow never trained from), plus the flow's own
estimate of the conditional mean, X_0 + v(X_0, 0) averaged over K draws of X_0 (at tau = 0 flow matching's optimum
velocity is E[R_bar | c] - X_0: the regressor's target); against the prior alone (GNN-Only) and Hold-still.

    python -m experiments.flow_head --config cpu --run-dir runs/cpu3k --budget 360

writes results/studies/flow-head.md (one section per run, variants, budget and device). It runs on the CPU.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import textwrap
from pathlib import Path

import torch

from bench.provenance import write_results
from dataset.loader import load_split_template
from experiments.residual_bound import (
    baseline_scores,
    chunks,
    drawn_samples,
    first_windows,
    load_run,
    sampled_windows,
    train_regressor,
    train_timed,
    window_mse,
)
from models.graph import MeshGraph
from models.residual_dit import FLOW_LOSSES, PREDICTIONS, ResidualDiT, ResidualDiTConfig
from pipeline.training_stages import splits_dir

ROOT = Path(__file__).resolve().parents[1]

CHUNK = 256
# "<head>/<loss>" (the loss "velocity" may be left out), and "regressor": the same backbone trained as a plain
# regressor of R_bar (`experiments/residual_bound.py`), what a head that found the conditional mean would reach.
VARIANTS = (*[h if loss == "velocity" else f"{h}/{loss}" for h in PREDICTIONS for loss in FLOW_LOSSES], "regressor")
# The results file also records variants measured before their options left the model (the preamble says so).
REMOVED_VARIANTS = ("The sections below also hold two variants that were removed from the model after this study, "
                    "their code kept in git history: head \"preconditioned\" (EDM's preconditioning for the linear "
                    "path: it feeds X_tau / s, s^2 = (1 - tau)^2 + tau^2 sigma^2, sigma the rms of R_bar, and outputs "
                    "F with R_hat = c_skip X_tau + c_out F) and loss \"balanced\" (the velocity loss weighted by "
                    "s^2 / sigma^2, i.e. |F - F*|^2); neither did better than the endpoint head with the endpoint "
                    "loss.")


def variant_config(config: ResidualDiTConfig, variant: str, tau_logit: tuple[float, float] | None = None
                   ) -> ResidualDiTConfig:
    """The config of `variant` on top of the run's; `tau_logit` (mean, std): draw tau logit-normal, else U(0, 1)."""
    if variant == "regressor":
        return config
    head, _, loss = variant.partition("/")
    tau = ({"tau_sampling": "logit_normal", "tau_logit_mean": tau_logit[0], "tau_logit_std": tau_logit[1]}
           if tau_logit else {"tau_sampling": "uniform"})
    return dataclasses.replace(config, prediction=head, flow_loss=loss or "velocity", **tau)


# --------------------------------------------------------------------------------------------------------------------
#                                                    Scores
# --------------------------------------------------------------------------------------------------------------------

def sampled_residuals(net: ResidualDiT, windows: dict[str, torch.Tensor], samples: int, steps: int,
                      generator: torch.Generator) -> tuple[list[torch.Tensor], torch.Tensor]:
    """`samples` sampled physical residuals (each (W, H, N, 3)) and the solve from X_0 = 0, over all windows."""
    drawn = drawn_samples(net, windows, samples, steps, generator, CHUNK)
    zero = torch.cat([net.sample(b, b["prior_disp"], steps=steps, acceleration="none",
                                 x0=torch.zeros_like(b["prior_disp"])) for b in chunks(windows, CHUNK)])
    return drawn, zero


@torch.no_grad()
def endpoint_at_zero(net: ResidualDiT, windows: dict[str, torch.Tensor], noises: int,
                     generator: torch.Generator) -> torch.Tensor:
    """The flow's own estimate of E[R | c]: X_0 + v(X_0, 0) (the endpoint its velocity points to at tau = 0, where
    flow matching's optimum is exactly E[R_bar | c] - eps), averaged over `noises` draws of X_0; physical (W, H, N, 3)."""
    out = []
    for b in chunks(windows, CHUNK):
        ctx = net.context(b, b["prior_disp"])
        free4 = ctx.free[:, None, :, None]
        tau = torch.zeros(b["hist"].shape[0])
        total = torch.zeros_like(b["prior_disp"])
        for _ in range(noises):
            x0 = torch.randn(b["prior_disp"].shape, generator=generator) * free4
            total += x0 + net.velocity(x0, tau, ctx)
        out.append(total / noises * net.residual_scale)
    return torch.cat(out)


def head_scores(windows: dict[str, torch.Tensor], drawn: list[torch.Tensor], zero: torch.Tensor) -> dict[str, float]:
    """Window Global MSE of the prior plus: one sample (gamma 1, 0.5), the mean of the samples, the X_0 = 0 solve."""
    prior_disp = windows["prior_disp"]
    scores = {"one sample, gamma 1": window_mse(windows, prior_disp + drawn[0]),
              "one sample, gamma 0.5": window_mse(windows, prior_disp + 0.5 * drawn[0])}
    if len(drawn) > 1:
        scores[f"mean of {len(drawn)} samples"] = window_mse(windows, prior_disp + torch.stack(drawn).mean(0))
    scores["solve from X_0 = 0"] = window_mse(windows, prior_disp + zero)
    return scores


# --------------------------------------------------------------------------------------------------------------------
#                                                     Main
# --------------------------------------------------------------------------------------------------------------------

def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", default="cpu", help="the finished run's config (its run directory is read)")
    parser.add_argument("--run-dir", type=Path, default=None, help="default: the config's run directory")
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated, of " + ", ".join(VARIANTS))
    parser.add_argument("--budget", type=float, default=360.0, help="seconds of training per variant")
    parser.add_argument("--max-steps", type=int, default=0, help="also stop at this many steps (0: budget only)")
    parser.add_argument("--windows", type=int, default=512, help="validation windows scored")
    parser.add_argument("--train-windows", type=int, default=7680, help="training windows (0: all)")
    parser.add_argument("--samples", type=int, default=4, help="K, the samples averaged for the mean row")
    parser.add_argument("--heun-steps", type=int, default=10, help="Heun steps per sample (NFE = 2 x steps)")
    parser.add_argument("--eval-every", type=int, default=1000, help="steps between the curve's points")
    parser.add_argument("--threads", type=int, default=0, help="CPU intra-op threads (0 = torch default)")
    parser.add_argument("--tau-logit-mean", type=float, default=None,
                        help="train the flows on logit-normal tau of this location (default: tau ~ U(0, 1))")
    parser.add_argument("--tau-logit-std", type=float, default=1.0, help="its scale")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "studies" / "flow-head.md")
    args = parser.parse_args(argv)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if not variants or unknown:
        print(f"error: --variants must name some of {', '.join(VARIANTS)}, got {args.variants!r}", file=sys.stderr)
        return 2
    if (args.budget <= 0 or args.windows < 1 or args.train_windows < 0 or args.samples < 1 or args.heun_steps < 1
            or args.eval_every < 1 or args.max_steps < 0 or args.tau_logit_std <= 0):
        print("error: --budget, --windows, --samples, --heun-steps, --eval-every and --tau-logit-std must be "
              "positive, --train-windows and --max-steps at least 0", file=sys.stderr)
        return 2
    tau_logit = None if args.tau_logit_mean is None else (args.tau_logit_mean, args.tau_logit_std)
    try:
        cfg, run_dir, prior, trained = load_run(args.config, args.run_dir)   # trained: its size and residual scale S
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}".splitlines()[0], file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    tcfg = cfg.train_config("residual")

    val_data, val = sampled_windows(run_dir, "val", prior, args.windows, args.seed, CHUNK)
    val = first_windows(val)
    base = baseline_scores(val)
    train_data, train = sampled_windows(run_dir, "train", prior, args.train_windows, args.seed + 3, CHUNK)
    graph = MeshGraph.from_template(load_split_template(splits_dir(run_dir)), "cpu")

    finals, curves = {}, {}
    for variant in variants:
        torch.manual_seed(args.seed)   # every variant starts from the same initial weights
        net = ResidualDiT(variant_config(trained.config, variant, tau_logit), graph)
        net.residual_scale.copy_(trained.residual_scale)
        net.scale_fitted.fill_(True)
        if variant == "regressor":
            curves[variant] = [{**p, "mean": p["mse"]} for p in train_regressor(
                net, train, val, tcfg, args.budget, args.eval_every, args.seed + 2, CHUNK, args.max_steps or None)]
            finals[variant] = {"regressed mean": curves[variant][-1]["mean"]}
            continue

        def evaluate(net: ResidualDiT = net) -> dict:   # the curve's points: one sample, the flow's E[R | c]
            drawn, _ = sampled_residuals(net, val, 1, args.heun_steps, torch.Generator().manual_seed(args.seed + 1))
            mean = endpoint_at_zero(net, val, args.samples, torch.Generator().manual_seed(args.seed + 4))
            return {"one sample": window_mse(val, val["prior_disp"] + drawn[0]),
                    "mean": window_mse(val, val["prior_disp"] + mean)}

        curves[variant] = train_timed(net, train, tcfg, args.budget, args.eval_every, args.seed + 2,
                                      lambda net, batch: net.loss(batch, batch["prior_disp"])[0], evaluate,
                                      args.max_steps or None, label=variant)
        net.eval()
        drawn, zero = sampled_residuals(net, val, args.samples, args.heun_steps,
                                        torch.Generator().manual_seed(args.seed + 1))
        finals[variant] = head_scores(val, drawn, zero)
        finals[variant][f"X_0 + v(X_0, 0), mean over {args.samples} X_0"] = window_mse(
            val, val["prior_disp"] + endpoint_at_zero(net, val, args.samples,
                                                      torch.Generator().manual_seed(args.seed + 4)))
        print(variant, finals[variant], flush=True)

    prior_mse = base["GNN-Only (the prior)"]
    rows_out = list(dict.fromkeys(row for scores in finals.values() for row in scores))

    def cell(variant: str, row: str) -> str:
        value = finals[variant].get(row)
        return "" if value is None else f"{value:.3f} ({100 * (value / prior_mse - 1):+.1f} %)"

    table = ["| predictor | " + " | ".join(variants) + " |", "|---|" + "---:|" * len(variants)]
    table += [f"| {name} | {base[name]:.3f} |" + " |" * (len(variants) - 1) for name in base]
    table += [f"| prior + {row} | " + " | ".join(cell(v, row) for v in variants) + " |" for row in rows_out]
    curve_lines = []
    for variant in variants:
        sampled = variant != "regressor"
        curve_lines += ["", f"`{variant}`: " + ("one sample and the flow's E[R | c] (X_0 + v(X_0, 0))" if sampled else "regressed mean")
                        + " along training", "",
                        "| step | minutes | " + ("one sample | X_0 + v(X_0, 0) |" if sampled else "regressed mean |"),
                        "|---:|---:|---:|" + ("---:|" if sampled else "")]
        curve_lines += [f"| {p['step']} | {p['minutes']:.1f} | "
                        + (f"{p['one sample']:.3f} | {p['mean']:.3f} |" if sampled else f"{p['mean']:.3f} |")
                        for p in curves[variant]]
    body = "\n".join([
        f"- run: `{run_dir}` (config `{args.config}`), {len(val['hist'])} validation windows of {len(val_data)}, "
        f"{len(train)} of {len(train_data)} training windows, seed {args.seed}",
        f"- each variant: {args.budget:.0f} s of training from the same initial weights (batch {tcfg.batch_size}, lr "
        f"{tcfg.lr}, no EMA), " + ", ".join(f"`{v}` {curves[v][-1]['step']} steps" for v in variants)
        + f"; samples: Heun {args.heun_steps} steps (NFE {2 * args.heun_steps}), eager float32; training tau "
        + (f"logit-normal, logit(tau) ~ N({tau_logit[0]:g}, {tau_logit[1]:g}^2)" if tau_logit else "~ U(0, 1)"),
        "- window Global MSE (1e-5 m^2); in brackets against the prior alone",
        "",
        *table,
        *curve_lines,
    ])
    tau_text = f"tau logit-normal({tau_logit[0]:g}, {tau_logit[1]:g})" if tau_logit else ""
    settings = [f"run {run_dir.name}", " ".join(variants), tau_text, f"{args.budget:.0f} s per variant",
                f"{torch.get_num_threads()} threads"]
    preamble = ("# Flow-matching head: velocity or endpoint\n\n" + __doc__.split("\n\n    python")[0] + "\n\n"
                + textwrap.fill(REMOVED_VARIANTS, 116))
    write_results(args.out, preamble, "cpu", settings, body, argv)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
