"""`mpd run`: generate -> split -> train prior/residual/ddpm -> sweep -> evaluate (-> nfe) -> report, each a `Stage`.

The training stages are pipeline.training_stages, the ones after them pipeline.evaluation_stages.

A stage is skipped only when its artifact exists, is complete, and was made from this config and from the artifacts
now upstream of it (each records what made it: pipeline.fingerprint). An artifact that does not match is never used
silently: the sweep, evaluation and report (cheap, derived) are redone, saying why; the dataset, the split and the
checkpoints (simulation and training) are refused with the reason unless `--force`, which redoes them and so every
stage after them that no longer matches. A partial artifact of this config is continued (generate and training
resume). A stage that ran without leaving its artifact stops the chain with an error.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from dataset.windows import H_FUTURE, K_HIST
from pipeline.config import load_config, make_template
from pipeline.context import RunContext, open_run
from pipeline.evaluation_stages import (
    evaluate_fingerprint,
    evaluate_run,
    nfe_fingerprint,
    nfe_run,
    report_fingerprint,
    report_run,
    sweep_fingerprint,
    sweep_run,
)
from pipeline.fingerprint import differences, fingerprint_differences, flatten


@dataclass(frozen=True)
class Stage:
    name: str
    artifact: Path
    exists: Callable[[], bool]        # is any (possibly partial) artifact there?
    done: Callable[[], bool]          # is it complete?
    stale: Callable[[], list[str]]    # why the existing artifact was not made from this config and inputs ([] = it was)
    run: Callable[[bool], object]     # run(fresh): fresh = discard the existing artifact first
    precious: bool = False            # simulation / training: redone only with --force


def expected_split_params(cfg, generation_key: str) -> dict:
    """The split.json params `dataset.split.split` records for the config's split of the raw data `generation_key`."""
    s = cfg.split
    return {"fractions": [float(f) for f in s.fractions], "stride": int(s.stride), "seed": int(s.seed), "K": K_HIST,
            "H": H_FUTURE, "source_generation_key": generation_key}


def expected_generation_params(cfg) -> dict:
    """The manifest params `dataset.generate.generate` records for the config's generate/sim/template sections."""
    from dataset.config import validate_tasks
    from dataset.generate import generation_params

    g = cfg.generate
    return generation_params(g.episodes, g.seed, validate_tasks(g.tasks or None), g.shard_size, g.max_attempts,
                             cfg.sim, make_template(cfg.template))


def pipeline_stages(ctx: RunContext) -> list[Stage]:
    """The stages of `mpd run` in order: the raw data and its split, the three trainings, the results."""
    trainings = [training_stage(ctx, kind) for kind in ("prior", "residual", "ddpm")]
    return [generate_stage(ctx), split_stage(ctx), *trainings, *results_stages(ctx)]


def generate_stage(ctx: RunContext) -> Stage:
    """data/raw: complete when every shard is there and intact (a damaged one is simulated again, identically)."""
    from clothsim.fileio import read_json
    from dataset.generate import generate

    cfg, raw = ctx.cfg, ctx.run_dir / "data" / "raw"
    manifest = raw / "manifest.json"

    def raw_complete() -> bool:
        from dataset.raw import RawDataset
        from dataset.shards import verify_store

        try:
            data = RawDataset(raw)
            data.require_complete()
            for k in range(data.plan.num_shards):
                verify_store(data.shard_path(k), data.open_shard(k))
        except ValueError:
            return False
        return True

    def raw_stale() -> list[str]:
        recorded = read_json(manifest, "raw dataset manifest").get("params", {})
        return differences(flatten(expected_generation_params(cfg)), flatten(recorded), str(manifest))

    def run_generate(fresh: bool) -> None:
        if fresh:
            shutil.rmtree(raw)
        g = cfg.generate
        generate(out_dir=raw, episodes=g.episodes, seed=g.seed, device=str(ctx.device), batch=g.batch,
                 workers=g.workers, tasks=list(g.tasks) or None, shard_size=g.shard_size, sim_config=cfg.sim,
                 template=make_template(cfg.template), max_attempts=g.max_attempts)

    return Stage("generate", manifest, manifest.is_file, raw_complete, raw_stale, run_generate, precious=True)


def split_stage(ctx: RunContext) -> Stage:
    """data/splits: stale on other settings or raw data than this config's, or a split store that is damaged or not
    one."""
    from clothsim.fileio import read_json
    from dataset.split import split

    cfg, raw, splits = ctx.cfg, ctx.run_dir / "data" / "raw", ctx.split_dir
    split_json = splits / "split.json"

    def split_stale() -> list[str]:
        from dataset.loader import load_split_template, load_stats, open_split_store
        from dataset.shards import verify_store
        from dataset.split import SPLITS, split_store

        key = read_json(raw / "manifest.json", "raw dataset manifest")["generation_key"]
        recorded = read_json(split_json, "split description").get("params", {})
        reasons = differences(flatten(expected_split_params(cfg, key)), flatten(recorded), str(split_json))
        load_split_template(splits)  # each raises one line naming its file when it is missing or damaged
        load_stats(splits)
        for name in SPLITS:
            store = split_store(splits, name)
            verify_store(store, open_split_store(store))
        return reasons

    def run_split(fresh: bool) -> None:
        if fresh:
            shutil.rmtree(splits)
        split(raw_dir=raw, out_dir=splits, fractions=tuple(cfg.split.fractions), stride=cfg.split.stride,
              seed=cfg.split.seed)

    return Stage("split", split_json, split_json.is_file, split_json.is_file, split_stale, run_split, precious=True)


def training_stage(ctx: RunContext, kind: str) -> Stage:
    """checkpoints/<kind>: a resume.pt alone (killed before the first export) is continued, not redone."""
    from pipeline.training_stages import checkpoint_problems, is_trained, train_stage

    cfg, run_dir = ctx.cfg, ctx.run_dir
    folder = run_dir / "checkpoints" / kind

    def run_train(fresh: bool) -> None:
        resume = not fresh and (folder / "resume.pt").is_file()
        train_stage(cfg, run_dir, kind, resume=resume, force=not resume)

    return Stage(f"train {kind}", folder / "last.pt",
                 lambda: (folder / "last.pt").is_file() or (folder / "resume.pt").is_file(),
                 lambda: is_trained(run_dir, kind), lambda: checkpoint_problems(run_dir, kind, cfg), run_train,
                 precious=True)


def results_stages(ctx: RunContext) -> list[Stage]:
    """The sweep, the evaluation at the longest horizon, the NFE study (when the config asks for one), the report."""
    ev, results = ctx.cfg.eval, ctx.results_dir
    horizon = max(ev.horizons)
    stages = [
        results_stage("sweep", results / "sweep.json", lambda: sweep_run(ctx, ev.sweep_split),
                      lambda: sweep_fingerprint(ctx)),
        results_stage("evaluate", results / f"evaluation_{ev.split}.json",
                      lambda: evaluate_run(ctx, ev.split, horizon), lambda: evaluate_fingerprint(ctx, horizon)),
    ]
    if ev.nfe_max_episodes:
        stages.append(results_stage("nfe", results / f"nfe_{ev.split}.json", lambda: nfe_run(ctx, ev.split, horizon),
                                    lambda: nfe_fingerprint(ctx, horizon, ev.nfe_max_episodes)))
    stages.append(results_stage("report", results / "report.md", lambda: report_run(ctx),
                                lambda: report_fingerprint(ctx), record=results / "report.json"))
    return stages


def results_stage(name: str, artifact: Path, make: Callable[[], object], expected: Callable[[], dict],
                  record: Path | None = None) -> Stage:
    """A stage made from the run's checkpoints and results (cheap: redone, never refused); its fingerprint is read
    from `record` (default: the artifact itself)."""
    from clothsim.fileio import read_json

    record = record or artifact

    def stale() -> list[str]:
        recorded = read_json(record, name).get("fingerprint") if record.is_file() else None
        return fingerprint_differences(expected(), recorded, record.name)

    return Stage(name, artifact, artifact.is_file, artifact.is_file, stale, lambda fresh: make())


def stage_problems(stage: Stage) -> list[str]:
    """Why a stage's existing artifact cannot be skipped: made from another config or inputs (`stage.stale`), or a
    file of it damaged or of another kind (the one line its reader raises), which --force redoes like any other."""
    try:
        return stage.stale()
    except (ValueError, OSError) as exc:
        text = str(exc).strip()
        return [f"damaged or foreign: {text.splitlines()[0] if text else type(exc).__name__}"]


def run_all(config: str, overrides: list[str], run_dir: Path | None, device: str | None,
            until: str | None = None, force: bool = False) -> Path:
    """Every stage in order (or up to and including `until`), skipping those whose artifact matches; returns the
    report path, or the artifact of the `until` stage."""
    from rich.console import Console

    from pipeline.outputs import check_output_dir

    console = Console(stderr=True)
    cfg = load_config(config, list(overrides))
    if device is not None:
        # Training reads the device from the config: keep every stage on the device asked for.
        cfg = replace(cfg, device=device)
    ctx = open_run(cfg, run_dir=run_dir)
    check_output_dir(ctx.run_dir, "--run-dir")
    ctx.run_dir.mkdir(parents=True, exist_ok=True)
    stages = pipeline_stages(ctx)
    names = [stage.name for stage in stages]
    if until is not None and until not in names:
        raise ValueError(f"unknown stage {until!r} for --until; expected one of: {', '.join(names)}")
    if until is not None:
        stages = stages[: names.index(until) + 1]
    for stage in stages:
        exists = stage.exists()
        reasons = stage_problems(stage) if exists else []
        if reasons and stage.precious and not force:
            raise ValueError(f"stage {stage.name!r}: {stage.artifact} does not match this run: {'; '.join(reasons)}; "
                             f"pass --force to redo it and the stages after it, or use another --run-dir")
        if exists and not reasons and stage.done():
            console.print(f"[green]skip[/green] {stage.name}: {stage.artifact} matches this config")
            continue
        console.rule(f"[bold]{stage.name}")
        if reasons:
            console.print(f"[yellow]redo[/yellow] {stage.name}: {'; '.join(reasons)}")
        t0 = time.perf_counter()
        stage.run(bool(reasons))
        if not stage.done():
            raise RuntimeError(f"stage {stage.name!r} finished without its artifact {stage.artifact}")
        console.print(f"[green]done[/green] {stage.name} in {time.perf_counter() - t0:.1f} s -> {stage.artifact}")
    return stages[-1].artifact if until is not None else ctx.results_dir / "report.md"
