"""Dataset benchmark: generation episodes/s, bytes per episode, loader windows/s (memory and stream modes).

    python bench/data.py --device cpu      # CPU part (committed)
    python bench/data.py --device cuda     # one GPU (H100): paper-scale generation time, GPU-resident loader

Each run replaces its device's section of results/bench-data.md (raw numbers in results/bench-data.json).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from bench.provenance import cpu_model, git_commit  # noqa: E402
from dataset.generate import generate  # noqa: E402
from dataset.io import write_text_atomic  # noqa: E402
from dataset.shards import (  # noqa: E402
    Episodes,
    create_array,
    create_episode_group,
    mark_complete,
    package_versions,
    store_bytes,
    write_rows,
)
from dataset.split import SPLIT_KIND  # noqa: E402
from dataset.windows import window_index  # noqa: E402

PAPER_EPISODES = 31034


def device_name(device: str) -> str:
    if device.startswith("cuda"):
        return torch.cuda.get_device_name(torch.device(device))
    return cpu_model()


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


# ------------------------------------------------------------------------------------------------
#                                      Generation
# ------------------------------------------------------------------------------------------------

def bench_generation(device: str, episodes: int, batch: int, workers: int, tmp: Path) -> dict:
    """End-to-end `generate` (simulate + validity + zarr writes) on the default 40x40 cloth, 38 frames."""
    generate(tmp / "warmup", min(batch, 2), device=device, batch=min(batch, 2), progress=False,
             max_attempts=1)  # compiles / loads kernels outside the timing
    shard_size = -(-episodes // workers) if workers > 1 else 256  # one shard per worker process
    s = generate(tmp / "raw", episodes, device=device, batch=batch, workers=workers, shard_size=shard_size,
                 progress=False, max_attempts=1)
    simulated = s["written"] + s["rejected"]
    rate = simulated / s["seconds"]
    return {"episodes": episodes, "batch": batch, "workers": workers, "seconds": s["seconds"],
            "written": s["written"], "rejected": s["rejected"], "episodes_per_s": rate,
            "paper_scale_minutes": PAPER_EPISODES / rate / 60.0,
            "bytes_per_episode": s["bytes"] / s["written"] if s["written"] else None}


# ------------------------------------------------------------------------------------------------
#                                      Loader
# ------------------------------------------------------------------------------------------------

def build_loader_store(path: Path, episodes: int, device: str) -> dict:
    """A split store of `episodes` simulated trajectories (a few simulated ones tiled, ids made unique), written
    with the dataset's own writer, so loader throughput is measured on real shapes and real compression."""
    from clothsim.simulate import simulate
    from clothsim.template import grid_template

    template = grid_template()
    sim = simulate(list(range(4)), seed=0, template=template, device=device)
    reps = int(np.ceil(episodes / 4))
    eps = Episodes(positions=np.tile(sim.positions, (reps, 1, 1, 1))[:episodes],
                   actions=np.tile(sim.actions, (reps, 1, 1))[:episodes],
                   grasp_mask=np.tile(sim.grasp_mask, (reps, 1))[:episodes],
                   task=np.tile(sim.task, reps)[:episodes], episode_id=np.arange(episodes, dtype=np.int64))
    _, t, n, _ = eps.positions.shape
    group = create_episode_group(path, episodes, t, n, {"kind": SPLIT_KIND, "template_hash": template.template_hash(),
                                                        "split": "bench", "versions": package_versions()})
    write_rows(group, 0, eps)
    windows = window_index(episodes, t, 2)
    create_array(group, "windows", windows.shape, (len(windows), 2), "int64")[:] = windows
    mark_complete(group)
    return {"episodes": episodes, "windows": len(windows), "bytes_per_episode": store_bytes(path) / episodes,
            "raw_bytes_per_episode": eps.positions[0].nbytes + eps.actions[0].nbytes + eps.grasp_mask[0].nbytes}


def bench_memory(path: Path, device: str, batch: int, iters: int) -> dict:
    from dataset.loader import WindowDataset

    t0 = time.perf_counter()
    ds = WindowDataset(path, mode="memory", device=device)
    sync(device)
    load_s = time.perf_counter() - t0
    gen = torch.Generator(device=device).manual_seed(0)
    idx = [torch.randint(len(ds), (batch,), device=device, generator=gen) for _ in range(iters)]
    for i in idx[:3]:
        ds.get_batch(i)
    sync(device)
    t0 = time.perf_counter()
    for i in idx:
        b = ds.get_batch(i)
        b["hist"].sum()  # touch the result so lazy views cannot skip work
    sync(device)
    sec = time.perf_counter() - t0
    return {"batch": batch, "windows_per_s": batch * iters / sec, "ms_per_batch": 1e3 * sec / iters,
            "load_seconds": load_s}


def bench_stream(path: Path, batch: int, workers: int, max_batches: int, grouped: bool) -> dict:
    """DataLoader over stream mode: fully shuffled windows, or `grouped_order` (episodes shuffled, their windows
    together, so each episode is decoded once)."""
    from dataset.loader import WindowDataset

    ds = WindowDataset(path, mode="stream")
    g = torch.Generator().manual_seed(0)
    order = ds.grouped_order(g) if grouped else torch.randperm(len(ds), generator=g)
    loader = torch.utils.data.DataLoader(ds, batch_size=batch, sampler=order.tolist(), num_workers=workers)
    it = iter(loader)
    next(it)  # worker start-up outside the timing
    t0, seen = time.perf_counter(), 0
    for _, b in zip(range(max_batches), it, strict=False):
        seen += len(b["start"])
    sec = time.perf_counter() - t0
    return {"batch": batch, "workers": workers, "order": "grouped" if grouped else "shuffled",
            "windows_per_s": seen / sec, "ms_per_batch": 1e3 * sec * batch / seen}


# ------------------------------------------------------------------------------------------------
#                                      Report
# ------------------------------------------------------------------------------------------------

def render_section(r: dict) -> str:
    g, ls, m = r["generation"], r["loader_store"], r["memory"]
    bpe = g["bytes_per_episode"] or ls["bytes_per_episode"]
    lines = [
        f"## {r['device']} — {r['device_name']}",
        "",
        f"- command: `{r['command']}`",
        f"- git commit: `{r['commit']}`, {r['date']}, torch {r['versions']['torch']}, warp {r['versions']['warp-lang']}, "
        f"zarr {r['versions']['zarr']}",
        "",
        "| measurement | value |",
        "|---|---|",
        f"| generation (40x40 cloth, 38 frames; simulate + checks + zarr write) | {g['episodes_per_s']:.2f} episodes/s "
        f"(batch {g['batch']}, workers {g['workers']}, {g['episodes']} episodes, {g['rejected']} rejected) |",
        f"| paper scale (31,034 episodes) at that rate | {g['paper_scale_minutes']:.1f} min |",
        f"| bytes per episode on disk | {bpe / 1e3:.0f} kB ({ls['raw_bytes_per_episode'] / 1e3:.0f} kB raw; "
        f"{'generated shards' if g['bytes_per_episode'] else 'loader store'}) |",
        f"| loader, memory mode (`get_batch`, batch {m['batch']}) | {m['windows_per_s']:,.0f} windows/s "
        f"({m['ms_per_batch']:.2f} ms/batch; load {ls['episodes']} episodes in {m['load_seconds']:.2f} s) |",
    ]
    for st in (r["stream"], r["stream_grouped"]):
        lines.append(f"| loader, stream mode (DataLoader, batch {st['batch']}, {st['workers']} workers, {st['order']}) "
                     f"| {st['windows_per_s']:,.0f} windows/s ({st['ms_per_batch']:.1f} ms/batch) |")
    lines.append("")
    return "\n".join(lines)


def write_report(result: dict) -> Path:
    out_dir = REPO / "results"
    out_dir.mkdir(exist_ok=True)
    raw_path = out_dir / "bench-data.json"
    runs = json.loads(raw_path.read_text()) if raw_path.is_file() else {}
    runs[result["device"]] = result
    write_text_atomic(raw_path, json.dumps(runs, indent=2) + "\n")
    body = ["# Dataset benchmark", "", "Written by `bench/data.py`; one section per device (rerun replaces it).", ""]
    body += [render_section(runs[d]) for d in sorted(runs)]
    md = out_dir / "bench-data.md"
    write_text_atomic(md, "\n".join(body))
    return md


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--episodes", type=int, default=None, help="generation episodes (cpu 8, cuda 4096)")
    p.add_argument("--batch", type=int, default=None, help="simulation batch (cpu 4, cuda 1024)")
    p.add_argument("--workers", type=int, default=None, help="CPU generation processes (cpu: all cores)")
    p.add_argument("--loader-episodes", type=int, default=None, help="episodes in the loader store (cpu 128, cuda 2048)")
    p.add_argument("--loader-batch", type=int, default=256)
    p.add_argument("--stream-workers", type=int, default=min(8, os.cpu_count() or 1))
    args = p.parse_args()
    cuda = args.device.startswith("cuda")
    if cuda and not torch.cuda.is_available():
        raise SystemExit("error: --device cuda but no CUDA device is visible")
    episodes = args.episodes or (4096 if cuda else 8)
    batch = args.batch or (1024 if cuda else 4)
    workers = args.workers or (1 if cuda else min(os.cpu_count() or 1, max(1, episodes // batch)))
    loader_episodes = args.loader_episodes or (2048 if cuda else 128)

    with tempfile.TemporaryDirectory(prefix="bench-data-") as tmp:
        tmp = Path(tmp)
        gen = bench_generation(args.device, episodes, batch, workers, tmp)
        store = tmp / "bench.zarr"
        ls = build_loader_store(store, loader_episodes, args.device)
        mem = bench_memory(store, args.device, args.loader_batch, iters=200 if cuda else 50)
        stream = bench_stream(store, args.loader_batch, args.stream_workers, max_batches=10, grouped=False)
        grouped = bench_stream(store, args.loader_batch, args.stream_workers, max_batches=10, grouped=True)
    result = {"device": "cuda" if cuda else "cpu", "device_name": device_name(args.device),
              "command": "python " + " ".join(shlex.quote(a) for a in ["bench/data.py", *sys.argv[1:]]),
              "commit": git_commit(), "date": time.strftime("%Y-%m-%d %H:%M"), "versions": package_versions(),
              "generation": gen, "loader_store": ls, "memory": mem, "stream": stream,
              "stream_grouped": grouped}
    path = write_report(result)
    print(render_section(result))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
