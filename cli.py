"""`mpd`: the MeshPriorDiT command line.

generate -> split -> train -> rollout -> evaluate -> report, each a command; `mpd run --config X` chains them.
Imports of the layers happen inside the commands so `mpd --help` stays instant.
Every failure is one `error:` line on stderr (pipeline.failures): a mistake in the input (ValueError / FileNotFoundError
from any layer, a bad option) exits 2, the machine refusing (no space, no permission, a file-size limit) or an
unexpected failure exits 1, Ctrl-C exits 130 with how to continue. MPD_DEBUG=1 shows the traceback instead.
"""

from __future__ import annotations

import functools
import logging
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import typer

# Warp's kernel cache: the one `make` and the tests use, so kernels compiled by `make smoke` serve `mpd` too (Warp's
# own default would be ~/.cache/warp). An explicit WARP_CACHE_PATH wins.
os.environ.setdefault("WARP_CACHE_PATH", str(Path.home() / ".cache" / "meshpriordit" / "warp"))



class PlainErrorGroup(typer.core.TyperGroup):
    """The top-level group: a bad option or argument is one `error:` line (exit 2), not Typer's boxed panel."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        from typer._click.exceptions import ClickException, NoArgsIsHelpError

        try:
            code = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except NoArgsIsHelpError as exc:  # `mpd` or `mpd train` alone: the help, as Typer shows it
            typer.echo(exc.ctx.get_help() if exc.ctx is not None else str(exc), err=True)
            code = 2
        except ClickException as exc:
            path = getattr(getattr(exc, "ctx", None), "command_path", None) or "mpd"
            where = " ".join(["mpd", *path.split()[1:]])  # the program's name, however it was started
            typer.secho(f"error: {exc.format_message().rstrip('.')} (`{where} --help` lists the options)",
                        fg=typer.colors.RED, err=True)
            code = exc.exit_code
        except typer.Abort:
            code = 130
        if not standalone_mode:
            return code
        sys.exit(code if isinstance(code, int) else 0)


app = typer.Typer(add_completion=False, no_args_is_help=True, cls=PlainErrorGroup, pretty_exceptions_enable=False,
                  help="MeshPriorDiT: action-conditioned cloth dynamics.")
sim_app = typer.Typer(no_args_is_help=True, help="The Warp cloth simulator.")
data_app = typer.Typer(no_args_is_help=True, help="Inspect and validate datasets.")
train_app = typer.Typer(no_args_is_help=True, help="Train a model (single process or torchrun/DDP).")
app.add_typer(sim_app, name="sim")
app.add_typer(data_app, name="data")
app.add_typer(train_app, name="train")

F = TypeVar("F", bound=Callable)


# ------------------------------------------------------------------------------------------------
#                                      Error handling
# ------------------------------------------------------------------------------------------------

def user_errors(fn: F) -> F:
    """Turn any failure of a command into `error: <one line>` and its exit code (`failure_line`); with
    MPD_DEBUG=1 the exception propagates with its traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (typer.Exit, typer.Abort, SystemExit):
            raise
        except BaseException as exc:
            if os.environ.get("MPD_DEBUG", "") not in ("", "0"):
                raise
            from pipeline.failures import failure_line  # here: importing the layers at start-up costs seconds

            code, line = failure_line(exc)
            # zarr's event-loop thread may still hold writes that the failure cut short; their "task was destroyed"
            # notes at exit would bury the one line.
            logging.getLogger("asyncio").setLevel(logging.CRITICAL)
            typer.secho(f"error: {line}", fg=typer.colors.RED, err=True)
            raise typer.Exit(code=code) from None

    return wrapper  # type: ignore[return-value]


def _parse_tasks(tasks: list[str] | None) -> list[int] | None:
    if not tasks:
        return None
    from clothsim.tasks import task_id

    names = [t for item in tasks for t in item.split(",") if t]
    return [task_id(name) for name in names]


# ------------------------------------------------------------------------------------------------
#                                      mpd sim ...
# ------------------------------------------------------------------------------------------------

@sim_app.command("demo")
@user_errors
def sim_demo(
    task: str = typer.Option("diagonal-fold", help="corner-to-side-fold | diagonal-fold | vertical-lift"),
    seed: int = typer.Option(0, help="Episode seed."),
    out: Path = typer.Option(Path("demo.gif"), help="Output GIF."),
    device: str = typer.Option("cpu", help="cpu | cuda | cuda:N"),
    mesh: Path | None = typer.Option(None, help="OBJ/PLY template instead of the default 40x40 grid."),
):
    """Simulate one scripted episode and render it to a GIF."""
    import warnings

    from clothsim.demo import run_demo
    from pipeline.outputs import check_output_file

    check_output_file(out, "--out", (".gif",))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        path = run_demo(task=task, seed=seed, out=out, device=device, mesh=mesh)
    for warning in caught:
        typer.secho(f"warning: {warning.message}", fg=typer.colors.YELLOW, err=True)
    typer.echo(f"wrote {path}")


@sim_app.command("bench")
@user_errors
def sim_bench(
    device: str = typer.Option("cpu", help="cpu | cuda | cuda:N"),
    batch: int = typer.Option(16, help="Cloths simulated in one launch."),
    steps: int = typer.Option(0, help="Control steps (0.08 s each) of each scripted episode to time (0: all)."),
    threads: int = typer.Option(0, help="CPU threads, each stepping its share of the batch (0: every core, at most "
                                "the batch; 1 off the CPU)."),
):
    """Time the simulator: environment-steps/s and particle-substeps/s."""
    from clothsim.bench import run_benchmark

    if threads == 0:
        threads = min(os.cpu_count() or 1, max(batch, 1)) if device.strip().lower() == "cpu" else 1
    res = run_benchmark(device=device, batch=batch, steps=steps or None, threads=threads)
    typer.echo(
        f"device={res['device']} batch={batch} threads={threads} steps={res['steps']}: "
        f"{res['env_steps_per_s']:.1f} env-steps/s, {res['particle_substeps_per_s']:.3e} particle-substeps/s"
    )


# Options shared by the commands that read an experiment config and a run directory.
_CONFIG = typer.Option("smoke", "--config", "-c", help="Config name (smoke|h100|paper) or TOML path.")
_SET = typer.Option([], "--set", help="Override a config value: key.sub=value (repeatable).")
_RUN = typer.Option(None, help="Run directory (default runs/<config name>).")
_GPUS = typer.Option(0, help="GPUs in total over all nodes (per node = gpus / nnodes); >1 relaunches through "
                                "torchrun (NCCL). 0 = this process on the config's device (or the ranks srun started).")
_NNODES = typer.Option(1, help="Nodes for multi-node torchrun.")
_NODE_RANK = typer.Option(0, help="This node's rank (multi-node).")
_ADDR = typer.Option("127.0.0.1", help="Rendezvous host (multi-node).")
_PORT = typer.Option(29500, help="Rendezvous port.")
_RESUME = typer.Option(False, help="Continue from the last checkpoint exactly.")
_FORCE = typer.Option(False, help="Replace the stage's existing checkpoints (without it, an existing run is refused).")
_INIT = typer.Option(None, help="Start from the weights of this checkpoint (same kind, template and model settings) "
                                "with a fresh optimizer and schedule (a warm start; --resume continues a run "
                                "exactly). Wins over the config's train_<kind>.init_from.")
_STOP = typer.Option(0.0, "--stop-after", help="Seconds after which this invocation stops with a checkpoint, counted "
                                               "from the stage's start (data, prior cache, compilation included); "
                                               "--resume continues (a run longer than one job). 0 = run to the end.")


# ------------------------------------------------------------------------------------------------
#                                      mpd generate / split / data
# ------------------------------------------------------------------------------------------------

@app.command("generate")
@user_errors
def generate_cmd(
    episodes: int | None = typer.Option(None, help="Total episodes in the dataset (e.g. 31034; default: the "
                                                   "config's generate.episodes, needed without --config)."),
    out: Path = typer.Option(Path("data/raw"), help="Raw dataset directory."),
    device: str = typer.Option("cpu", help="cpu | cuda | cuda:N"),
    batch: int | None = typer.Option(None, help="Episodes simulated together in one launch (default: 64 on the CPU, "
                                                "2048 on a GPU)."),
    seed: int = typer.Option(0, help="Dataset seed: episode i depends only on (seed, i)."),
    workers: int = typer.Option(1, help="Parallel simulator processes (CPU)."),
    writers: int | None = typer.Option(None, help="Threads writing shards beside the simulation (default: up to 4)."),
    writer_processes: bool | None = typer.Option(
        None, "--writer-processes/--writer-threads",
        help="Writers as processes, the shards in shared memory (default on a GPU with 2+ writers) or threads."),
    tasks: list[str] | None = typer.Option(None, help="Subset of tasks (repeat or comma-separate)."),
    shard_size: int = typer.Option(256, help="Episodes per zarr shard."),
    shard_index: int = typer.Option(0, help="This job's part when the job is split (0-based)."),
    num_shards: int = typer.Option(1, help="Number of independent parts the job is split into."),
    config: str | None = typer.Option(None, "--config", "-c", help="Experiment config (name or TOML) for the "
                                      "simulator, template and episode count (default: the paper's cloth)."),
):
    """Simulate scripted episodes into trajectory-complete zarr shards (resumable, crash-safe)."""
    from dataset.generate import generate
    from pipeline.outputs import check_output_dir

    check_output_dir(out, "--out")
    kwargs = {}
    if config is not None:
        from pipeline.config import load_config, make_template

        cfg = load_config(config)
        kwargs.update(sim_config=cfg.sim, template=make_template(cfg.template), max_attempts=cfg.generate.max_attempts)
        episodes = cfg.generate.episodes if episodes is None else episodes
    if episodes is None:
        raise ValueError("--episodes is needed without --config (which would give generate.episodes)")
    summary = generate(
        out_dir=out, episodes=episodes, seed=seed, device=device, batch=batch, workers=workers, writers=writers,
        writer_processes=writer_processes, tasks=_parse_tasks(tasks), shard_size=shard_size, shard_index=shard_index,
        num_shards=num_shards, **kwargs,
    )
    for name in summary.get("damaged_redone", []):
        typer.secho(f"warning: {name} was damaged since it was written: simulated again", fg=typer.colors.YELLOW,
                    err=True)
    typer.echo(
        f"episodes written {summary['written']}, rejected {summary['rejected']}, "
        f"skipped (already done) {summary.get('skipped', 0)}, bytes {summary['bytes']:,}"
    )


@app.command("split")
@user_errors
def split_cmd(
    raw_dir: Path = typer.Argument(..., help="Raw dataset directory from `mpd generate`."),
    out: Path = typer.Option(Path("data/splits"), help="Split directory."),
    fractions: tuple[float, float, float] | None = typer.Option(None, help="train val test fractions (default: "
                                                                           "the config's split.fractions)."),
    stride: int | None = typer.Option(None, help="Frames between window starts (default: the config's)."),
    seed: int | None = typer.Option(None, help="Split seed (default: the config's)."),
    workers: int | None = typer.Option(None, help="Processes reading and copying raw shards (default: one per core, "
                                                  "at most one per 128 episodes); the split does not depend on it."),
    config: str = _CONFIG,
):
    """Trajectory-disjoint, task-balanced train/val/test splits with a window index and statistics."""
    from dataset.split import split
    from pipeline.config import load_config
    from pipeline.outputs import check_output_dir

    check_output_dir(out, "--out")
    own = load_config(config).split
    fractions = tuple(own.fractions) if fractions is None else fractions
    stride = own.stride if stride is None else stride
    seed = own.seed if seed is None else seed
    summary = split(raw_dir=raw_dir, out_dir=out, fractions=tuple(fractions), stride=stride, seed=seed,
                    workers=workers)
    typer.echo(" ".join(f"{k}={v}" for k, v in summary.items() if not isinstance(v, (dict, list))))


@data_app.command("info")
@user_errors
def data_info(path: Path = typer.Argument(..., help="Raw or split dataset directory.")):
    """Counts per split and task, windows, shapes and sizes."""
    from rich.console import Console

    from dataset.inspect import info

    Console().print(info(path))


@data_app.command("check")
@user_errors
def data_check(path: Path = typer.Argument(..., help="Raw or split dataset directory.")):
    """Validate schema, finiteness, grasp consistency and split disjointness; exit 1 on any fault."""
    from dataset.inspect import check

    faults = check(path)
    for fault in faults:
        typer.secho(f"fault: {fault}", fg=typer.colors.RED, err=True)
    if faults:
        raise typer.Exit(code=1)
    typer.echo(f"ok: {path}")


# ------------------------------------------------------------------------------------------------
#                                      mpd train ...
# ------------------------------------------------------------------------------------------------

def _train(kind: str, config: str, overrides: list[str], run_dir: Path | None, gpus: int, nnodes: int,
           node_rank: int, master_addr: str, master_port: int, resume: bool, force: bool = False,
           extra: dict | None = None, init_from: Path | None = None, stop_after: float = 0.0) -> None:
    from pipeline.launch import train_command

    extra = {**(extra or {}), "init_from": init_from, "stop_after_s": stop_after}
    ckpt = train_command(
        kind=kind, config=config, overrides=overrides, run_dir=run_dir, gpus=gpus, nnodes=nnodes,
        node_rank=node_rank, master_addr=master_addr, master_port=master_port, resume=resume, extra=extra or {},
        force=force,
    )
    if ckpt is not None:
        typer.echo(f"checkpoint {ckpt}")


@train_app.command("prior")
@user_errors
def train_prior(config: str = _CONFIG, set_: list[str] = _SET, run_dir: Path | None = _RUN, gpus: int = _GPUS,
                nnodes: int = _NNODES, node_rank: int = _NODE_RANK, master_addr: str = _ADDR,
                master_port: int = _PORT, resume: bool = _RESUME, force: bool = _FORCE,
                init_from: Path | None = _INIT, stop_after: float = _STOP):
    """Train the action-conditioned mesh-prior GNN (the paper's GNN-Only)."""
    _train("prior", config, set_, run_dir, gpus, nnodes, node_rank, master_addr, master_port, resume, force,
           init_from=init_from, stop_after=stop_after)


@train_app.command("residual")
@user_errors
def train_residual(config: str = _CONFIG, set_: list[str] = _SET, run_dir: Path | None = _RUN, gpus: int = _GPUS,
                   nnodes: int = _NNODES, node_rank: int = _NODE_RANK, master_addr: str = _ADDR,
                   master_port: int = _PORT, resume: bool = _RESUME, force: bool = _FORCE,
                   cache_prior: bool = typer.Option(False, help="Compute the frozen prior's rollouts once per window."),
                   init_from: Path | None = _INIT, stop_after: float = _STOP):
    """Train the Residual DiT (conditional flow matching) on top of the frozen prior."""
    _train("residual", config, set_, run_dir, gpus, nnodes, node_rank, master_addr, master_port, resume, force,
           extra={"cache_prior": cache_prior}, init_from=init_from, stop_after=stop_after)


@train_app.command("ddpm")
@user_errors
def train_ddpm(config: str = _CONFIG, set_: list[str] = _SET, run_dir: Path | None = _RUN, gpus: int = _GPUS,
               nnodes: int = _NNODES, node_rank: int = _NODE_RANK, master_addr: str = _ADDR,
               master_port: int = _PORT, resume: bool = _RESUME, force: bool = _FORCE,
               init_from: Path | None = _INIT, stop_after: float = _STOP):
    """Train the DiT-DDPM baseline (UniClothDiff reproduction)."""
    _train("ddpm", config, set_, run_dir, gpus, nnodes, node_rank, master_addr, master_port, resume, force,
           init_from=init_from, stop_after=stop_after)


# ------------------------------------------------------------------------------------------------
#                                      mpd rollout / evaluate / sweep / report / run
# ------------------------------------------------------------------------------------------------

@app.command("rollout")
@user_errors
def rollout_cmd(
    model: str = typer.Option("meshpriordit", help="gnn | meshpriordit | ddpm | oracle"),
    episode: int = typer.Option(0, help="Episode index in the split (0-based); the GIF title shows its episode id."),
    out: Path = typer.Option(Path("rollout.gif"), help="GIF: prediction beside ground truth."),
    config: str = _CONFIG, set_: list[str] = _SET, run_dir: Path | None = _RUN,
    split: str = typer.Option("test", help="train | val | test"),
    horizon: int = typer.Option(35, help="Steps to roll out (a multiple of H=5)."),
    gamma: float | None = typer.Option(None, help="Residual gain (meshpriordit)."),
    lam: float | None = typer.Option(None, "--lambda", help="Jacobi smoothing strength (meshpriordit)."),
    export: Path | None = typer.Option(None, help="Directory for predicted meshes, one OBJ/PLY per frame."),
    device: str = typer.Option("cpu", help="cpu | cuda"),
):
    """Roll one episode out autoregressively and render it beside ground truth."""
    from dataset.windows import check_rollout_horizon

    check_rollout_horizon(horizon, "--horizon")  # before torch is imported (seconds)
    from pipeline.evaluation_stages import rollout_command

    path = rollout_command(model=model, episode=episode, out=out, config=config, overrides=set_, run_dir=run_dir,
                           split=split, horizon=horizon, gamma=gamma, lam=lam, export=export, device=device)
    typer.echo(f"wrote {path}")


@app.command("evaluate")
@user_errors
def evaluate_cmd(
    horizon: int = typer.Option(35, help="Longest horizon; 5/15/20/35 up to it are reported."),
    split: str = typer.Option("test", help="val | test"),
    config: str = _CONFIG, set_: list[str] = _SET, run_dir: Path | None = _RUN,
    device: str = typer.Option("cpu", help="cpu | cuda"),
    out_of_sample: bool = typer.Option(False, "--out-of-sample",
                                       help="Evaluate weights trained on another split of the data (published weights "
                                            "on your own episodes, another seed); the table says so."),
):
    """Evaluate every trained model: Table-1-style markdown and JSON under <run>/results/ (table1_<split>.md at the
    config's longest horizon, table1_<split>_h<H>.md at any other). Weights trained on another split of the data are
    refused unless --out-of-sample; another template or model config always is."""
    from dataset.windows import check_rollout_horizon

    check_rollout_horizon(horizon, "--horizon")  # before torch is imported (seconds)
    from pipeline.evaluation_stages import evaluate_command

    path = evaluate_command(horizon=horizon, split=split, config=config, overrides=set_, run_dir=run_dir,
                            device=device, out_of_sample=out_of_sample)
    typer.echo(f"wrote {path}")


@app.command("sweep")
@user_errors
def sweep_cmd(
    split: str = typer.Option("val", help="Operating points are chosen on validation only (val; train and test "
                                          "are refused)."),
    config: str = _CONFIG, set_: list[str] = _SET, run_dir: Path | None = _RUN,
    device: str = typer.Option("cpu", help="cpu | cuda"),
):
    """gamma x lambda sweep at eval.sweep_horizon steps (15 in h100 and paper, 5 in smoke); picks Balanced and MinMSE."""
    from pipeline.evaluation_stages import sweep_command

    path = sweep_command(split=split, config=config, overrides=set_, run_dir=run_dir, device=device)
    typer.echo(f"wrote {path}")


@app.command("nfe")
@user_errors
def nfe_cmd(
    split: str = typer.Option("test", help="val | test"),
    horizon: int | None = typer.Option(None, help="Rollout length; scored at 15 steps and at this horizon (default: "
                                                  "the config's longest, the study `mpd run` makes; another one "
                                                  "writes nfe_<split>_h<H>.*)."),
    max_episodes: int | None = typer.Option(None, help="Task-balanced episodes (default eval.nfe_max_episodes; "
                                                       "0 = the whole split)."),
    config: str = _CONFIG, set_: list[str] = _SET, run_dir: Path | None = _RUN,
    device: str = typer.Option("cpu", help="cpu | cuda"),
):
    """Accuracy against sampling cost: Residual DiT rollouts at NFE 2..100, Heun and Euler, with wall times."""
    from dataset.windows import check_rollout_horizon

    if horizon is not None:
        check_rollout_horizon(horizon, "--horizon")  # before torch is imported (seconds)
    from pipeline.evaluation_stages import nfe_command

    path = nfe_command(split=split, horizon=horizon, max_episodes=max_episodes, config=config, overrides=set_,
                       run_dir=run_dir, device=device)
    typer.echo(f"wrote {path}")


@app.command("report")
@user_errors
def report_cmd(config: str = _CONFIG, set_: list[str] = _SET, run_dir: Path | None = _RUN,
               device: str = typer.Option("cpu", help="cpu | cuda")):
    """Write <run>/results/report.md with the table and figures."""
    from pipeline.evaluation_stages import report_command

    path = report_command(config=config, overrides=set_, run_dir=run_dir, device=device)
    typer.echo(f"wrote {path}")


@app.command("plan")
@user_errors
def plan_cmd(
    model: list[str] | None = typer.Option(None, "--model", help="Dynamics to plan with: sim | gnn | meshpriordit | "
                                           "ddpm (repeat or comma-separate; default: sim and every trained model)."),
    goals: int = typer.Option(2, help="Held-out goal episodes per task."),
    split: str = typer.Option("test", help="val | test: where the goal episodes come from."),
    candidates: int = typer.Option(64, help="Action sequences per CEM iteration (one batch)."),
    iterations: int = typer.Option(3, help="CEM iterations per planning step."),
    elites: int = typer.Option(8, help="Cheapest candidates each CEM refit uses."),
    horizon_windows: int = typer.Option(2, help="Windows of 5 steps each candidate sequence spans."),
    seed: int = typer.Option(0, help="Sampling seed (candidates and the models' sampling)."),
    chamfer_weight: float = typer.Option(1.0, help="Objective: mean vertex distance + this x Chamfer distance."),
    threshold: float = typer.Option(0.02, help="Success: final mean vertex distance below this (m)."),
    gamma: float | None = typer.Option(None, help="Residual gain (meshpriordit; default: the Balanced point)."),
    lam: float | None = typer.Option(None, "--lambda", help="Jacobi smoothing (meshpriordit; default: Balanced)."),
    nfe: int | None = typer.Option(None, help="Residual DiT sampling steps (default: eval.residual_steps)."),
    sampler: str = typer.Option("heun", help="Residual DiT ODE solver: heun | euler."),
    ddpm_steps: int | None = typer.Option(None, help="DiT-DDPM sampling steps (default: eval.ddpm_steps)."),
    checkpoints: Path | None = typer.Option(None, help="A folder of exported checkpoints (<kind>.pt, e.g. "
                                            "results/cpu/checkpoints) instead of the run's; goals are then fresh "
                                            "episodes past the config's dataset (needs --out)."),
    out: Path | None = typer.Option(None, help="Output directory (default <run>/results/planning)."),
    config: str = _CONFIG, set_: list[str] = _SET, run_dir: Path | None = _RUN,
    device: str | None = typer.Option(None, help="cpu | cuda (default: the config's)."),
):
    """Fold cloth by model-predictive control (CEM over 5-step windows) towards held-out episodes' final states;
    each chosen window runs in clothsim. Writes plan_<split>.json (plan_heldout.json with --checkpoints) and a table
    per task beside it (.md)."""
    from pipeline.planning import PlanConfig, plan_command

    methods = [m for item in model for m in item.split(",") if m] if model else None
    plan_config = PlanConfig(candidates=candidates, iterations=iterations, elites=elites,
                             horizon_windows=horizon_windows, seed=seed, chamfer_weight=chamfer_weight,
                             success_threshold=threshold)
    json_path, md_path = plan_command(config, set_, run_dir, methods, goals, split, plan_config, gamma, lam, nfe,
                                      sampler, out, device, checkpoints, ddpm_steps)
    typer.echo(f"wrote {json_path} and {md_path}")


@app.command("run")
@user_errors
def run_cmd(config: str = _CONFIG, set_: list[str] = _SET, run_dir: Path | None = _RUN,
            device: str | None = typer.Option(None, help="Override the config's device."),
            until: str | None = typer.Option(None, help="Stop after this stage (e.g. 'train prior')."),
            force: bool = typer.Option(False, help="Redo the dataset, split or checkpoints that were made with other "
                                       "settings (without it they are refused; results are always redone).")):
    """generate -> split -> train prior/residual/ddpm -> sweep -> evaluate -> report, skipping stages whose
    artifacts were made from this config."""
    from pipeline.run import run_all

    path = run_all(config=config, overrides=set_, run_dir=run_dir, device=device, until=until, force=force)
    typer.echo(f"done: {path}")


def main() -> None:  # pragma: no cover - console entry
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
