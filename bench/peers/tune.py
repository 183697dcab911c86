"""Tune one of the comparison's Newton rows (bench/peers/rows.py) as a user would: the row with some of its settings
varied, each variant run over whole scripted episodes and judged by the comparison's own metrics and verdict, episode
by episode.

    python -m bench.peers.tune --device cuda --row 10 --episodes 0 1 2 --vary stretch_ke=2e4,5e4 iterations=16,32

Every combination of the `--vary` values is one variant (their cartesian product; the row itself when none). All of a
variant's episodes step as one batch; its rate is env-steps/s of that batch, setup (build, solver, capture) apart.
results/bench-peers.md's summary quotes these tables where it says how a row was tuned.
"""

import argparse
import dataclasses
import itertools
import sys
from pathlib import Path

import warp as wp

from bench.peers import engines, report, timing
from bench.peers.engines import NewtonSetup
from bench.peers.problem import Problem, episode_metrics, verdict
from bench.peers.rows import newton_setups
from bench.provenance import write_results
from clothsim.config import SimConfig
from clothsim.tasks import TASK_NAMES

ROOT = Path(__file__).resolve().parents[2]

INTEGER_FIELDS = ("substeps", "iterations")
PREAMBLE = """# Tuning Newton's rows for bench/peers

`python -m bench.peers.tune`: one of the comparison's Newton rows with settings varied, over whole scripted episodes,
each episode judged by the comparison's metrics and verdict. These are the tuning runs the summary of
[bench-peers.md](bench-peers.md) quotes; `python -m bench.peers`'s own tables time the rows chosen from them."""


def parse_vary(items: list[str]) -> dict[str, list]:
    """["stretch_ke=2e4,5e4", "iterations=32"] -> {"stretch_ke": [20000.0, 50000.0], "iterations": [32]}."""
    fields = {f.name for f in dataclasses.fields(NewtonSetup)} - {"solver", "self_contact", "name"}
    out = {}
    for item in items:
        key, sep, values = item.partition("=")
        if not sep or key not in fields or not values:
            raise ValueError(f"--vary takes FIELD=V[,V...] with FIELD one of {', '.join(sorted(fields))}: {item!r}")
        cast = int if key in INTEGER_FIELDS else float
        try:
            out[key] = [cast(v) for v in values.split(",")]
        except ValueError:
            raise ValueError(f"--vary {key}: not a number in {values!r}") from None
    return out


def variants(base: NewtonSetup, vary: dict[str, list]) -> list[tuple[dict, NewtonSetup]]:
    """(the changed fields, the setup) for every combination of the values."""
    keys = list(vary)
    combos = itertools.product(*(vary[k] for k in keys)) if keys else [()]
    return [(dict(zip(keys, c, strict=True)), dataclasses.replace(base, **dict(zip(keys, c, strict=True))))
            for c in combos]


def run_variant(setup: NewtonSetup, episodes: list[int], device: str, config: SimConfig,
                stop: timing.StopOnTerm | None = None) -> list[dict]:
    """One row per episode: the metrics of its run, its verdict, and the batch's rate and setup time. Once `stop`
    is requested (SIGTERM) the run ends after its current step and is judged over the steps it did; SIGTERM in the
    build raises `timing.Terminated` at once."""
    scripted = Problem.scripted(max(episodes) + 1, config=config)
    problem = dataclasses.replace(scripted, plans=tuple(scripted.plans[e] for e in episodes),
                                  tasks=tuple(scripted.tasks[e] for e in episodes))  # the chosen episodes, one batch
    row = timing.Row(lambda rows, record: engines.NewtonRun(problem, rows, device, record, setup), problem, threads=1,
                    record=problem.batch)
    step_log = timing.StepLog(setup.label, problem.steps, problem.batch, lambda m: print(m, flush=True))
    rate = row.time_episodes(problem.steps, stop=stop, on_step=step_log)
    row.close()
    steps = row.steps_done[-1]
    frames = row.runs[0].frames()[:, : steps + 1]  # (E, T, N, 3), clothsim's axes; the frames of the steps done
    rows = []
    for e, ep in enumerate(episodes):
        m = episode_metrics(frames[e], problem.plans[e], problem.template, config, problem.tasks[e])
        judged = verdict(m, config) or ("valid" if steps == problem.steps else "valid over the steps done")
        rows.append({"episode": ep, "task": TASK_NAMES[problem.tasks[e]], **m, "steps": steps,
                     "episode_steps": problem.steps, "rate": rate, "setup_s": row.setup_seconds, "verdict": judged})
    return rows


def render(base: NewtonSetup, results: list[tuple[dict, list[dict]]]) -> str:
    lines = [f"Base: row `{base.label}`.", "",
             "| change | episode | task | worst edge | p99 edge | closest | penetration (m) | pinch error (m) "
             "| fold drift | steps | verdict | env-steps/s | setup s |", "|---|" + "---|" * 12]
    for change, rows in results:
        label = ", ".join(f"{k}={v:g}" for k, v in change.items()) or "(the row)"
        for r in rows:
            drift = "" if r["fold_drift"] is None else f"{r['fold_drift']:.3f}"
            lines.append(f"| {label} | {r['episode']} | {r['task']} | {r['max_strain']:.3f} | {r['p99_strain']:.3f} "
                         f"| {r['closest']:.2f} | {r['penetration']:.1e} | {r['pinch_error']:.1e} | {drift} "
                         f"| {r['steps']}/{r['episode_steps']} | {r['verdict']} | {r['rate']:.2f} "
                         f"| {r['setup_s']:.1f} |")
    lines += ["", "A variant is usable only where every episode reads valid over all its steps (fewer: the run was"
              " stopped by SIGTERM, its figures and fold drift at the last step done); the rate is the whole"
              " batch's (one run of the episodes together), not comparable with the comparison's interleaved"
              " timings."]
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    parser.add_argument("--row", type=int, required=True, help="the Newton row to vary (`python -m bench.peers --only`'s index)")
    parser.add_argument("--episodes", type=int, nargs="+", default=[0, 1, 2], help="scripted episodes (0: fold, "
                        "1: diagonal fold, 2: lift, then again)")
    parser.add_argument("--vary", nargs="*", default=[], metavar="FIELD=V[,V...]")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "peers-tune.md")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if report.newton_version() == "not installed":
        print("error: newton is not installed: pip install -e '.[peers]'", file=sys.stderr)
        return 2
    setups = newton_setups()
    if not 0 <= args.row < len(setups):
        print(f"error: --row takes 0..{len(setups) - 1}, not {args.row}", file=sys.stderr)
        return 2
    if min(args.episodes) < 0:
        print("error: --episodes are indices >= 0", file=sys.stderr)
        return 2
    try:
        vary = parse_vary(args.vary)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    wp.config.quiet = True
    wp.init()
    if args.device != "cpu" and wp.get_cuda_device_count() == 0:
        print(f"error: device '{args.device}' does not exist: no CUDA device visible", file=sys.stderr)
        return 2
    base, config, results = setups[args.row], SimConfig(), []
    settings = [f"row {args.row}", f"episodes {' '.join(map(str, args.episodes))}", *args.vary]

    def tune(stop: timing.StopOnTerm) -> None:  # `timeout` at a call's limit: the variant under way keeps its steps
        for change, setup in variants(base, vary):
            if stop.requested.is_set():
                break
            try:
                rows = run_variant(setup, args.episodes, args.device, config, stop)
            except Exception as exc:  # a variant Newton refuses is reported, the others still run
                print(f"  {change}: failed: {type(exc).__name__}: {exc}"[:200], flush=True)
                continue
            results.append((change, rows))
            for r in rows:
                print(f"  {change} episode {r['episode']}: worst edge {r['max_strain']:.3f}, closest "
                      f"{r['closest']:.2f}, drift {r['fold_drift']}, {r['verdict']}, over {r['steps']} steps, "
                      f"{r['rate']:.2f} env-steps/s", flush=True)
            # after every variant: a call cut at its limit keeps the variants done
            with stop.deferred():
                write_results(args.out, PREAMBLE, args.device, settings, render(base, results), argv)

    stopped = timing.until_sigterm(tune, f"in a build: {args.out} holds the variants done",
                                  f"wrote {args.out} (the last variant over the steps it did)")
    if stopped is not None:
        return stopped
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
