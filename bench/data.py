"""Dataset benchmark: generation episodes/s stage by stage, split episodes/s, loader load time and windows/s.

    python -m bench.data --device cpu                    # CPU (committed): stages at 1,024 replayed episodes
    python -m bench.data --device cuda --episodes 31034  # one GPU (H100): the paper's data set end to end

Generation is measured twice. (1) `mpd generate` as a user runs it, in a fresh process (Warp's kernel cache warm),
on the default 40 x 40 cloth and 38 frames: the command's wall time, split into start-up (process start to the
run's first log event: imports, Warp and CUDA initialisation, the output directory), generation (first to last
event) with the seconds of every stage (dataset.generate._Stages: plan, launch, wait, sort, write, write_wait), and
exit (the manifest, teardown).
(2) The same `generate` with the physics replaced by a replay of a few recorded episodes tiled over the batch
(`ReplayRunner`): every other stage is the real one (planning, reset, the device record, the validity kernel, the
copy to the host, sorting into shards, compression and writing), so its rate is the ceiling the rest of the
pipeline puts on generation, at a realistic volume on any machine. The replayed data set is then split
(`mpd split` in a fresh process, as a user runs it, on its default worker processes; with `--serial-split` a second
time with `--workers 1`, all in one process, the baseline of the workers' speed-up; both with their CPU seconds,
parent and workers together, so the split's time on more cores can be worked out) and its train store loaded into
memory (`dataset.loader.WindowDataset`, on --device) and read
in random batches, as training reads it. With `--replay-episodes 0` there is no replay: the command's own data set
is split and loaded (the GPU session does this at the paper's 31,034); `--writer-threads-too` times the command a
second time, last, with `--writer-threads` (the GPU default writes shards from processes). Every stage is printed
and written to the results file as it ends.

Each run replaces its device's section of results/bench-data.md (bench/provenance.py).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import warp as wp

from bench.provenance import write_results
from clothsim.simulate import EpisodeRunner, simulate
from clothsim.template import grid_template
from dataset.generate import STAGES, generate
from dataset.split import split_store

REPO = Path(__file__).resolve().parents[1]

PAPER_EPISODES = 31034
TITLE = "# Dataset benchmark"
STAGE_NOTES = {
    "plan": "scripting the episodes (host; beside the launch of the batch before)",
    "launch": "reset + the control steps, on the launch thread (on a GPU the host blocks there about as long as the "
              "device works; on the CPU: the simulation itself)",
    "check": "launching the validity kernel (on the CPU: the check itself; on a GPU it runs in `wait`)",
    "wait": "host blocked until the device is done (simulation, validity kernel, copy to host)",
    "sort": "accepted episodes copied into their shards (beside the next batch's launch)",
    "write": "shard compression + checksums + files, summed over writer threads (overlap everything)",
    "write_wait": "simulation loop blocked on the writers (queue full, or the last shards)",
}


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


# ------------------------------------------------------------------------------------------------
#                                      Generation
# ------------------------------------------------------------------------------------------------

class ReplayRunner(EpisodeRunner):
    """An EpisodeRunner whose physics is a replay: every batch's record is filled from `library` (L recorded
    episodes, tiled over the batch) by one device copy instead of stepping the solver; planning, the reset, the
    validity check, the copy to the host and everything after are the real ones."""

    library: np.ndarray  # (L, T, N, 3) float32, set by `replayed_physics`

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._tiled: dict[int, wp.array] = {}  # batch size -> the library tiled over it, on the device

    def _record_episodes(self, solver, plans, record) -> None:
        b = len(plans)
        if b not in self._tiled:
            frames = np.tile(self.library, (-(-b // len(self.library)), 1, 1, 1))[:b]  # (B, T, N, 3)
            self._tiled[b] = wp.array(np.ascontiguousarray(frames).reshape(-1, 3), dtype=wp.vec3, device=self.device)
        wp.copy(record, self._tiled[b])


@contextlib.contextmanager
def replayed_physics(library: np.ndarray):
    """`generate` runs ReplayRunner over `library` inside the block."""
    sim = importlib.import_module("clothsim.simulate")  # the module (the package exports the function `simulate`)
    original = sim.EpisodeRunner
    sim.EpisodeRunner = type("LibraryReplayRunner", (ReplayRunner,), {"library": library})
    try:
        yield
    finally:
        sim.EpisodeRunner = original


def generation_result(s: dict, episodes: int, batch: int, workers: int) -> dict:
    """The benchmark's record of one generation run from generate()'s summary."""
    simulated = s["written"] + s["rejected"]
    rate = simulated / s["seconds"]
    return {"episodes": episodes, "batch": batch, "workers": workers, "writers": s["writers"],
            "writer_processes": s.get("writer_processes", False), "seconds": s["seconds"],
            "written": s["written"], "rejected": s["rejected"], "episodes_per_s": rate,
            "paper_scale_minutes": PAPER_EPISODES / rate / 60.0, "stages": s["stages"],
            "bytes_per_episode": s["bytes"] / s["written"] if s["written"] else None}


def bench_generation(out: Path, device: str, episodes: int, batch: int, workers: int, writers: int | None) -> dict:
    """`generate` in this process (as the replay needs: its runner is swapped in here), its seconds per stage."""
    s = generate(out, episodes, device=device, batch=batch, workers=workers, writers=writers, progress=False,
                 max_attempts=1)
    return generation_result(s, episodes, batch, workers)


def bench_generate_command(out: Path, device: str, episodes: int, batch: int, workers: int,
                           writers: int | None, extra: tuple[str, ...] = ()) -> dict:
    """`mpd generate` in a fresh process, timed from outside; its wall split at the run log's first and last events
    (generate.jsonl: wall-clock times, as here) into start-up, generation and exit."""
    args = ["generate", "--episodes", str(episodes), "--device", device, "--batch", str(batch), "--workers",
            str(workers), *(["--writers", str(writers)] if writers is not None else []), *extra]
    cmd = [sys.executable, str(REPO / "cli.py"), *args, "--out", str(out)]
    wp.init()  # sets kernel_cache_dir (a no-op after warm_up)
    cache = Path(wp.config.kernel_cache_dir)  # <WARP_CACHE_PATH>/<version>: where warm_up compiled the kernels
    env = {**os.environ, "WARP_CACHE_PATH": str(cache.parent if cache.name == wp.config.version else cache)}
    launched = time.time()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env=env)
    exited = time.time()
    if proc.returncode != 0:
        raise SystemExit(f"error: mpd generate failed ({proc.returncode}): {proc.stderr.strip()[-400:]}")
    events = [json.loads(line) for line in (out / "generate.jsonl").read_text().splitlines() if line.strip()]
    first = next(e for e in events if e["event"] == "start")
    last = [e for e in events if e["event"] == "end"][-1]
    result = generation_result(last, episodes, batch, workers)
    result.update(command=" ".join(["mpd", *args, "--out", "<tmp>"]), command_seconds=exited - launched,
                  startup_seconds=first["time"] - launched, exit_seconds=exited - last["time"])
    return result


def warm_up(tmp: Path, device: str) -> None:
    """Compile / load the kernels outside every timing (a two-episode data set)."""
    generate(tmp / "warmup", 2, device=device, batch=2, progress=False, max_attempts=1)


# ------------------------------------------------------------------------------------------------
#                                      Split and loader
# ------------------------------------------------------------------------------------------------

def children_cpu_seconds() -> float:
    """User + system CPU seconds of this process's finished children and theirs (a command and its workers)."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def bench_split(raw: Path, out: Path, workers: int | None = None) -> dict:
    """`mpd split` in a fresh process (its workers import only what the command does), timed from outside; its
    summary line (`key=value ...`) gives the episodes and the workers it ran on."""
    args = ["split", str(raw), "--out", str(out), *(["--workers", str(workers)] if workers else [])]
    cpu, start = children_cpu_seconds(), time.perf_counter()
    proc = subprocess.run([sys.executable, str(REPO / "cli.py"), *args], capture_output=True, text=True, cwd=REPO)
    sec = time.perf_counter() - start
    cpu = children_cpu_seconds() - cpu
    if proc.returncode != 0:
        raise SystemExit(f"error: mpd split failed ({proc.returncode}): {proc.stderr.strip()[-400:]}")
    line = [line for line in proc.stdout.splitlines() if line.startswith("episodes=")][-1]
    s = dict(item.split("=", 1) for item in line.split())
    s = {key: int(s[key]) for key in ("episodes", "workers", "train", "train_windows")}
    return {"episodes": s["episodes"], "workers": s["workers"], "seconds": sec, "episodes_per_s": s["episodes"] / sec,
            "cpu_seconds": cpu, "cpu_ms_per_episode": 1e3 * cpu / s["episodes"],
            "paper_scale_minutes": PAPER_EPISODES / (s["episodes"] / sec) / 60.0, "train": s["train"],
            "train_windows": s["train_windows"]}


def bench_memory(path: Path, device: str, batch: int, iters: int) -> dict:
    """Load a split store into memory on `device`, then gather random batches of windows (`get_batch`)."""
    from dataset.loader import WindowDataset

    start = time.perf_counter()
    ds = WindowDataset(path, mode="memory", device=device)
    sync(device)
    load_s = time.perf_counter() - start
    gen = torch.Generator(device=device).manual_seed(0)
    idx = [torch.randint(len(ds), (batch,), device=device, generator=gen) for _ in range(iters)]
    for i in idx[:3]:
        ds.get_batch(i)
    sync(device)
    start = time.perf_counter()
    for i in idx:
        b = ds.get_batch(i)
        b["hist"].sum()  # touch the result so lazy views cannot skip work
    sync(device)
    sec = time.perf_counter() - start
    episodes = int(ds.window_rows.max()) + 1
    return {"batch": batch, "windows_per_s": batch * iters / sec, "ms_per_batch": 1e3 * sec / iters,
            "load_seconds": load_s, "episodes": episodes, "windows": len(ds),
            "load_episodes_per_s": episodes / load_s,
            "bytes_on_device": int(ds.positions.numel() * ds.positions.element_size())}


def bench_stream(path: Path, batch: int, workers: int, max_batches: int, grouped: bool) -> dict:
    """DataLoader over stream mode: fully shuffled windows, or `grouped_order` (episodes shuffled, their windows
    together, so each episode is decoded once)."""
    from dataset.loader import WindowDataset

    ds = WindowDataset(path, mode="stream")
    if len(ds) < 2 * batch:  # one batch warms the workers up, at least one more is timed
        raise SystemExit(f"error: the train split holds {len(ds)} windows, fewer than two loader batches of {batch}: "
                         "lower --loader-batch or generate more episodes")
    g = torch.Generator().manual_seed(0)
    order = ds.grouped_order(g) if grouped else torch.randperm(len(ds), generator=g)
    loader = torch.utils.data.DataLoader(ds, batch_size=batch, sampler=order.tolist(), num_workers=workers)
    it = iter(loader)
    next(it)  # worker start-up outside the timing
    start, seen = time.perf_counter(), 0
    for _, b in zip(range(max_batches), it, strict=False):
        seen += len(b["start"])
    sec = time.perf_counter() - start
    return {"batch": batch, "workers": workers, "order": "grouped" if grouped else "shuffled",
            "windows_per_s": seen / sec, "ms_per_batch": 1e3 * sec * batch / seen}


# ------------------------------------------------------------------------------------------------
#                                      Report
# ------------------------------------------------------------------------------------------------

def stage_rows(g: dict) -> list[str]:
    """One table row per generation stage: seconds, ms per simulated episode, share of the wall time."""
    simulated = g["written"] + g["rejected"]
    rows = []
    for stage in STAGES:
        sec = g["stages"][stage]
        rows.append(f"| {stage} | {sec:.2f} | {1e3 * sec / simulated:.2f} | {100 * sec / g['seconds']:.0f} % | "
                    f"{STAGE_NOTES[stage]} |")
    rows.append(f"| **wall** | {g['seconds']:.2f} | {1e3 * g['seconds'] / simulated:.2f} | 100 % | "
                f"{g['episodes_per_s']:.1f} episodes/s |")
    return rows


NOT_REACHED = "not reached (the run stopped before this stage)"


def writer_kind(run: dict) -> str:
    return f"{run['writers']} writer {'processes' if run.get('writer_processes') else 'threads'}"


def split_cell(sp: dict) -> str:
    workers = "in one process" if sp["workers"] == 1 else f"{sp['workers']} worker processes"
    return (f"`mpd split`, a fresh process: {sp['episodes_per_s']:.1f} episodes/s ({sp['episodes']} episodes in "
            f"{sp['seconds']:.1f} s wall, {workers}; "
            f"{sp['cpu_ms_per_episode']:.1f} CPU ms per episode; paper scale {sp['paper_scale_minutes']:.1f} min)")


def render_section(r: dict) -> str:
    """The device's section from the stages measured so far (`main` rewrites it after each)."""
    g, rp, sp, m = (r.get(k) for k in ("generation", "replay", "split", "memory"))
    lines = [f"- {os.cpu_count()} CPU cores, load average {r['load_average']}", "",
             "| measurement | value |", "|---|---|"]
    if g:
        lines += [
            f"| generation (40x40 cloth, 38 frames; simulate + checks + zarr write) | **{g['episodes_per_s']:.2f} "
            f"episodes/s** (batch {g['batch']}, workers {g['workers']}, {writer_kind(g)}, {g['episodes']} episodes, "
            f"{g['rejected']} rejected) |",
            f"| paper scale (31,034 episodes) at that rate | {g['paper_scale_minutes']:.1f} min |",
            f"| the whole command (`{g['command']}`, a fresh process) | **{g['command_seconds']:.1f} s wall**: "
            f"start-up {g['startup_seconds']:.1f} s, generation {g['seconds']:.1f} s, exit {g['exit_seconds']:.1f} s |"]
    else:
        lines.append(f"| generation (`mpd generate`, a fresh process) | {NOT_REACHED} |")
    gt = r.get("generation_threads")
    if gt:
        lines.append(f"| the same command with `--writer-threads` (`{gt['command']}`) | **{gt['command_seconds']:.1f} s "
                     f"wall**: generation {gt['seconds']:.1f} s, {gt['episodes_per_s']:.2f} episodes/s |")
    if rp:
        lines += [
            f"| generation with replayed physics (every stage but the simulator) | {rp['episodes_per_s']:.1f} "
            f"episodes/s (batch {rp['batch']}, {rp['episodes']} episodes, {writer_kind(rp)}) |",
            f"| bytes per episode on disk | {rp['bytes_per_episode'] / 1e3:.0f} kB |"]
    elif "replay" in r:  # skipped on purpose
        lines.append("| generation with replayed physics | not run (`--replay-episodes 0`: the split and the loader "
                     "read the command's own data set) |")
    else:
        lines.append(f"| generation with replayed physics | {NOT_REACHED} |")
    lines.append(f"| split (read, check, statistics, write) | {split_cell(sp)} |" if sp else f"| split | {NOT_REACHED} |")
    ss = r.get("split_serial")
    if ss:
        lines.append(f"| the same with `--workers 1` | {split_cell(ss)}; the workers' speed-up "
                     f"{ss['seconds'] / sp['seconds']:.2f}x |")
    if m:
        lines += [
            f"| loader, memory mode: load | {m['load_episodes_per_s']:.0f} episodes/s ({m['episodes']} train "
            f"episodes, {m['bytes_on_device'] / 2**30:.2f} GiB of positions on {r['device']}, "
            f"{m['load_seconds']:.1f} s) |",
            f"| loader, memory mode: `get_batch` (batch {m['batch']}) | **{m['windows_per_s']:,.0f} windows/s** "
            f"({m['ms_per_batch']:.2f} ms/batch) |"]
    else:
        lines.append(f"| loader, memory mode | {NOT_REACHED} |")
    for key in ("stream", "stream_grouped"):
        st = r.get(key)
        lines.append(f"| loader, stream mode (DataLoader, batch {st['batch']}, {st['workers']} workers, "
                     f"{st['order']}) | {st['windows_per_s']:,.0f} windows/s ({st['ms_per_batch']:.1f} ms/batch) |"
                     if st else f"| loader, stream mode ({key.replace('_', ' ')}) | {NOT_REACHED} |")
    for title, run in (("Generation with the simulator", g), ("The same with writer threads", gt),
                       ("Generation with replayed physics", rp)):
        if run:
            lines += ["", f"{title}, by stage ({run['written'] + run['rejected']} episodes, batch {run['batch']}):",
                      "", "| stage | seconds | ms / episode | of wall | what |", "|---|---:|---:|---:|---|",
                      *stage_rows(run)]
    lines.append("")
    return "\n".join(lines)


PREAMBLE = "\n".join([TITLE, "", "Written by `bench/data.py` (see its docstring for what each row measures); one "
                     "section per device, replaced by a rerun (the analysis section is written by hand).", ""])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--episodes", type=int, default=None, help="generation episodes (cpu 8, cuda 4096)")
    p.add_argument("--batch", type=int, default=None, help="simulation batch (cpu 4, cuda 4096)")
    p.add_argument("--workers", type=int, default=None, help="CPU generation processes (cpu: all cores)")
    p.add_argument("--writers", type=int, default=None, help="shard writer threads (default: generate's)")
    p.add_argument("--replay-episodes", type=int, default=None,
                   help="replayed episodes (cpu 1024, cuda 8192); 0: no replay, the split and loader read the "
                        "command's own data set")
    p.add_argument("--writer-threads-too", action="store_true",
                   help="last, time the command again with --writer-threads (the same data, shard writers as "
                        "threads instead of the GPU default's processes)")
    p.add_argument("--serial-split", action="store_true",
                   help="time `mpd split` a second time with --workers 1: the worker processes' baseline")
    p.add_argument("--replay-batch", type=int, default=None, help="replay batch (cpu 256, cuda: --batch)")
    p.add_argument("--loader-batch", type=int, default=256)
    p.add_argument("--stream-workers", type=int, default=min(8, os.cpu_count() or 1))
    p.add_argument("--out", type=Path, default=REPO / "results" / "bench-data.md")
    args = p.parse_args()
    cuda = args.device.startswith("cuda")
    if cuda and not torch.cuda.is_available():
        raise SystemExit("error: --device cuda but no CUDA device is visible")
    episodes = args.episodes or (4096 if cuda else 8)
    batch = args.batch or (4096 if cuda else 4)
    workers = args.workers or (1 if cuda else min(os.cpu_count() or 1, max(1, episodes // batch)))
    replay_episodes = (8192 if cuda else 1024) if args.replay_episodes is None else args.replay_episodes
    replay_batch = args.replay_batch or (batch if cuda else 256)

    result = {"device": "cuda" if cuda else "cpu", "load_average": f"{os.getloadavg()[0]:.2f}"}

    def done(key: str, value: dict, started: float) -> None:
        """Record a stage, print it, and rewrite the section with every stage so far (a run cut short by a timeout
        still leaves what it measured)."""
        result[key] = value
        result["load_average"] = f"{os.getloadavg()[0]:.2f}"
        print(f"bench/data.py: {key} done in {time.perf_counter() - started:.1f} s: "
              + json.dumps({k: v for k, v in value.items() if not isinstance(v, dict)}, default=str), flush=True)
        write_results(args.out, PREAMBLE, args.device, [], render_section(result))

    with tempfile.TemporaryDirectory(prefix="bench-data-") as tmp:
        tmp = Path(tmp)
        t = time.perf_counter()
        warm_up(tmp, args.device)
        print(f"bench/data.py: warm-up done in {time.perf_counter() - t:.1f} s", flush=True)
        t = time.perf_counter()
        done("generation", bench_generate_command(tmp / "raw", args.device, episodes, batch, workers, args.writers),
             t)
        source = tmp / "raw"
        if not replay_episodes:
            result["replay"] = None  # not run: the split reads the command's data set
        else:
            shutil.rmtree(tmp / "raw")  # at the paper's size 17 GB: the replay and its split need the disk
            t = time.perf_counter()
            library = simulate(list(range(6)), seed=0, template=grid_template(), device=args.device,
                               threads=1 if cuda else min(6, os.cpu_count() or 1)).positions  # (6, T, N, 3)
            with replayed_physics(library):
                done("replay", bench_generation(tmp / "replay", args.device, replay_episodes, replay_batch, 1,
                                                args.writers), t)
            source = tmp / "replay"
        t = time.perf_counter()
        done("split", bench_split(source, tmp / "splits"), t)
        if args.serial_split:
            t = time.perf_counter()
            done("split_serial", bench_split(source, tmp / "splits-serial", workers=1), t)
            shutil.rmtree(tmp / "splits-serial")  # the disk (17 GB at the paper's size)
        train = split_store(tmp / "splits", "train")
        t = time.perf_counter()
        done("memory", bench_memory(train, args.device, args.loader_batch, iters=200 if cuda else 50), t)
        t = time.perf_counter()
        done("stream", bench_stream(train, args.loader_batch, args.stream_workers, max_batches=10, grouped=False), t)
        t = time.perf_counter()
        done("stream_grouped", bench_stream(train, args.loader_batch, args.stream_workers, max_batches=10,
                                            grouped=True), t)
        if args.writer_threads_too:
            shutil.rmtree(tmp / "splits")  # the disk: a second 17 GB
            shutil.rmtree(source)
            t = time.perf_counter()
            done("generation_threads", bench_generate_command(tmp / "raw-threads", args.device, episodes, batch,
                                                              workers, args.writers, ("--writer-threads",)), t)
    section = render_section(result)
    print(section)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
