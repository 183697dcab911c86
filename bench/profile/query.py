"""What the contact-candidate query costs, part by part: the hash-grid walk, the contact tests, the stores, the sort.

    python -m bench.profile.query --device cuda --batch 1024 4096

`candidates.collect_candidates` over one `wp.HashGrid` was the largest part of a batch-1,024 control step on an H100
when it was CUDA's schedule (the counting grid replaced it). To see which part of it, this builds the batch's
hash grid as `ClothSolver(batch_grid="hash")` does (one `wp.HashGrid` over every cloth, each shifted to its own
cells) from mid-motion diagonal folds (`clothsim.bench.mid_motion_solver`, a few control steps in), flags every
episode for a rebuild, and times four kernels over every particle:

    walk   the hash-grid query alone, counting the points it returns (no position read)
    test   + each returned point's episode check, its position and uv and the contact-range test (counts only)
    store  + appending the accepted ones to the particle's list (`candidates.store_candidate`)
    full   `candidates.collect_candidates` itself: + copying the reference position and sorting each list

Each row is the median of --repeats passes (CUDA events on a GPU, the wall clock on the CPU); the difference
between consecutive rows is what that part adds. The counts of `test` and `store` must equal `full`'s candidate
counts (checked).

A second table times the whole rebuild both ways the parallel schedule can make it (`ClothSolver(batch_grid=)`):
`hash`, the batch's hash grid built from every particle and then `collect_candidates`, against `counting`, the
counting-sorted cell table of the due episodes only (`clothsim.kernels.counting_grid`, five launches), with every
episode due and with one in eight due (about what a substep of the scripted episodes has: ~5 rebuilds per episode
in 41 contact passes, results/bench-sim.md). Both must build the same lists (checked). Writes its device's section
of results/profile-query.md.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

from bench.provenance import write_results
from clothsim.bench import mid_motion_solver
from clothsim.config import SimConfig
from clothsim.kernels.candidates import collect_candidates, in_contact_range, store_candidate
from clothsim.template import grid_template

ROOT = Path(__file__).resolve().parents[2]

VARIANTS = ("walk", "test", "store", "full")
REBUILDS = {"hash": "the batch's hash grid from every particle, then `collect_candidates`",
            "counting": "`counting_grid`: the due episodes' particles counted into cells, placed, queried, sorted"}
DUE_EVERY = (1, 8)  # every episode due; one in eight
WHAT = {"walk": "the hash-grid walk (points returned, none read)",
        "test": "+ episode check, position and uv reads, contact-range test",
        "store": "+ appending accepted points to the list",
        "full": "+ reference position, insertion sort: `collect_candidates`"}


# ------------------------------------------------------------------------------------------------
#                                      The partial queries
# ------------------------------------------------------------------------------------------------

@wp.kernel
def query_walk(x: wp.array(dtype=wp.vec3), grid: wp.uint64, cloth_offset: wp.array(dtype=wp.vec3),
               num_vertices: int, query_radius: float, visited: wp.array(dtype=wp.int32)):
    p = wp.tid()
    query = wp.hash_grid_query(grid, x[p] + cloth_offset[p // num_vertices], query_radius)
    other = wp.int32(0)
    n = wp.int32(0)
    while wp.hash_grid_query_next(query, other):
        n += 1
    visited[p] = n


@wp.kernel
def query_test(x: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=wp.float32), uv: wp.array(dtype=wp.vec2),
               grid: wp.uint64, cloth_offset: wp.array(dtype=wp.vec3), num_vertices: int, query_radius: float,
               rest_skip: float, max_candidates: int, store: int, candidates: wp.array(dtype=wp.int32),
               candidate_count: wp.array(dtype=wp.int32), overflow: wp.array(dtype=wp.int32)):
    """collect_candidates' query and contact tests; store = 1 also appends the accepted points to the list (no
    sort), store = 0 only counts them (uncapped)."""
    p = wp.tid()
    b = p // num_vertices
    base = b * num_vertices
    count = wp.int32(0)
    if inv_mass[p] > 0.0:
        xp = x[p]
        ui = uv[p - base]
        query = wp.hash_grid_query(grid, xp + cloth_offset[b], query_radius)
        other = wp.int32(0)
        while wp.hash_grid_query_next(query, other):
            if other >= base and other < base + num_vertices and other != p:
                if in_contact_range(xp, x[other], ui, uv[other - base], query_radius * query_radius,
                                    rest_skip * rest_skip):
                    if store == 1:
                        count = store_candidate(p, other, max_candidates, count, candidates, overflow)
                    else:
                        count += 1
    candidate_count[p] = wp.where(store == 1, wp.min(count, max_candidates), count)


# ------------------------------------------------------------------------------------------------
#                                      Measurement
# ------------------------------------------------------------------------------------------------

def flagged_grid(batch: int, device: str, warm_steps: int, config: SimConfig, batch_grid: str = "hash"):
    """A solver on the parallel schedule (`batch_grid`: one hash grid over the batch, or the counting grid) a few
    control steps into mid-motion diagonal folds, every episode flagged for a rebuild; a hash grid built from the
    current positions."""
    solver = mid_motion_solver(grid_template(), config, batch, device, spread_grid=True, episode_grids=False,
                               batch_grid=batch_grid)
    for _ in range(warm_steps):
        solver.step()
    if batch_grid == "hash":
        solver.build_batch_grid(solver.x)
    solver.rebuild_flag.fill_(1)
    return solver


def timed(run, device: str, repeats: int) -> float:
    """Median seconds of `run()` (after one untimed call: module load)."""
    run()
    wp.synchronize_device(device)
    cuda = wp.get_device(device).is_cuda
    seconds = []
    for _ in range(repeats):
        if cuda:
            stream = wp.get_stream(device)
            start, end = wp.Event(device, enable_timing=True), wp.Event(device, enable_timing=True)
            stream.record_event(start)
            run()
            stream.record_event(end)
            seconds.append(wp.get_event_elapsed_time(start, end) / 1e3)
        else:
            t = time.perf_counter()
            run()
            seconds.append(time.perf_counter() - t)
    return statistics.median(seconds)


def measure(batch: int, device: str, repeats: int, warm_steps: int = 3, config: SimConfig = SimConfig()) -> dict:
    """Seconds per pass of each variant over every particle, the points returned and candidates found per
    particle; raises if the partial queries' counts disagree with collect_candidates'."""
    s = flagged_grid(batch, device, warm_steps, config)
    dev, p, cfg = s.device, s.num_particles, s.config
    skip = cfg.rest_skip_factor * cfg.collision_distance
    k = cfg.max_contact_candidates
    visited = wp.zeros(p, dtype=wp.int32, device=dev)
    accepted = wp.zeros(p, dtype=wp.int32, device=dev)
    stored = wp.zeros(p, dtype=wp.int32, device=dev)
    scratch = wp.zeros(p * k, dtype=wp.int32, device=dev)
    overflow = wp.zeros(p, dtype=wp.int32, device=dev)
    common = [s.grid.id, s.cloth_offset, s.num_vertices, s.cell_size]
    launches = {
        "walk": lambda: wp.launch(query_walk, dim=p, device=dev, inputs=[s.x, *common], outputs=[visited]),
        "test": lambda: wp.launch(query_test, dim=p, device=dev, inputs=[s.x, s.inv_mass, s.uv, *common, skip, k, 0],
                                  outputs=[scratch, accepted, overflow]),
        "store": lambda: wp.launch(query_test, dim=p, device=dev, inputs=[s.x, s.inv_mass, s.uv, *common, skip, k, 1],
                                   outputs=[scratch, stored, overflow]),
        "full": lambda: wp.launch(collect_candidates, dim=p, device=dev,
                                  inputs=[s.x, s.inv_mass, s.uv, s.grid.id, s.cloth_offset, s.num_vertices,
                                          s.cell_size, skip, k, s.rebuild_flag],
                                  outputs=[s.x_ref, s.candidates, s.candidate_count, s.candidate_overflow]),
    }
    seconds = {name: timed(run, dev, repeats) for name, run in launches.items()}
    full = s.candidate_count.numpy()
    check_counts(accepted.numpy(), stored.numpy(), full, k)
    return {"batch": batch, "particles": p, "seconds": seconds, "visited": float(visited.numpy().mean()),
            "candidates": float(full.mean()), "max_candidates": int(full.max()),
            "rebuild": time_rebuilds(s, flagged_grid(batch, device, warm_steps, config, "counting"), repeats)}


def time_rebuilds(hashed, counted, repeats: int) -> dict:
    """{(grid, due_every): seconds} of a whole rebuild on each solver (same state), every `due_every`-th episode
    due; RuntimeError unless both build the same lists."""
    skip = hashed.config.rest_skip_factor * hashed.config.collision_distance
    k = hashed.config.max_contact_candidates
    runs = {"hash": lambda: (hashed.build_batch_grid(hashed.x), wp.launch(
                collect_candidates, dim=hashed.num_particles, device=hashed.device,
                inputs=[hashed.x, hashed.inv_mass, hashed.uv, hashed.grid.id, hashed.cloth_offset,
                        hashed.num_vertices, hashed.cell_size, skip, k, hashed.rebuild_flag],
                outputs=[hashed.x_ref, hashed.candidates, hashed.candidate_count, hashed.candidate_overflow])),
            "counting": lambda: counted.rebuild_counting_grid(counted.x, skip)}
    solvers = {"hash": hashed, "counting": counted}
    seconds = {}
    for every in DUE_EVERY:
        flags = (np.arange(hashed.batch) % every == 0).astype(np.int32)
        for name, run in runs.items():
            solvers[name].rebuild_flag.assign(flags)
            seconds[name, every] = timed(run, hashed.device, repeats)
        check_lists(hashed, counted, flags)
    return seconds


def check_lists(hashed, counted, flags: np.ndarray) -> None:
    """RuntimeError unless the two solvers' lists of the flagged episodes are the same (sorted, so equal). Episodes
    whose lists overflowed in either (invalid episodes, whose lists keep whichever K each grid met first, and whose
    states have parted since) are left out."""
    n, k = hashed.num_vertices, hashed.config.max_contact_candidates
    valid = ~(hashed.contact_overflow() | counted.contact_overflow())
    due = np.repeat(flags.astype(bool) & valid, n)
    count_h, count_c = hashed.candidate_count.numpy()[due], counted.candidate_count.numpy()[due]
    lists_h = hashed.candidates.numpy().reshape(-1, k)[due]
    lists_c = counted.candidates.numpy().reshape(-1, k)[due]
    slots = np.arange(k)[None, :] < count_h[:, None]
    if not (np.array_equal(count_h, count_c) and np.array_equal(lists_h[slots], lists_c[slots])):
        bad = int(np.count_nonzero((count_h != count_c) | ((lists_h != lists_c) & slots).any(axis=1)))
        raise RuntimeError(f"the counting grid built other candidate lists than the hash grid for {bad} particles")


def check_counts(accepted: np.ndarray, stored: np.ndarray, full: np.ndarray, max_candidates: int) -> None:
    """RuntimeError unless `test`'s counts (capped at K, as the lists are) and `store`'s equal collect_candidates'."""
    if not (np.array_equal(np.minimum(accepted, max_candidates), full) and np.array_equal(stored, full)):
        bad = int(np.count_nonzero((np.minimum(accepted, max_candidates) != full) | (stored != full)))
        raise RuntimeError(f"the partial queries found other candidates than collect_candidates for {bad} particles")


def section_lines(r: dict) -> list[str]:
    rows = [f"### batch {r['batch']}", "",
            f"{r['particles']:,} particles; per particle the query returned {r['visited']:.1f} points and kept "
            f"{r['candidates']:.2f} candidates (at most {r['max_candidates']})", "",
            "| variant | ms per pass | ns per particle | adds (ms) | what |", "|---|---:|---:|---:|---|"]
    before = 0.0
    for name in VARIANTS:
        sec = r["seconds"][name]
        rows.append(f"| {name} | {1e3 * sec:.3f} | {1e9 * sec / r['particles']:.2f} | {1e3 * (sec - before):+.3f} | "
                    f"{WHAT[name]} |")
        before = sec
    rows += ["", "The whole rebuild (ms per pass):", "",
             "| grid | " + " | ".join("every episode due" if e == 1 else f"1 in {e} due" for e in DUE_EVERY)
             + " | what |", "|---|" + "---:|" * len(DUE_EVERY) + "---|"]
    for name, what in REBUILDS.items():
        rows.append(f"| {name} | " + " | ".join(f"{1e3 * r['rebuild'][name, e]:.3f}" for e in DUE_EVERY)
                    + f" | {what} |")
    return [*rows, ""]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--batch", type=int, nargs="+", default=[1024, 4096])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "profile-query.md")
    args = parser.parse_args(argv)
    wp.config.quiet = True
    config = SimConfig()
    lines = [f"- 40 x 40 cloth, mid-motion diagonal folds 3 control steps in, every episode flagged; query radius "
             f"{config.collision_distance + config.collision_skin:g} m (collision distance + skin), cells of that "
             "width, the solver's grid size for the batch (clothsim.solver.hash_grid_dims)", ""]
    for batch in args.batch:
        r = measure(batch, args.device, args.repeats, config=config)
        lines += section_lines(r)
        print("\n".join(section_lines(r)), flush=True)
    write_results(args.out, "# Contact-candidate query: where its time goes", args.device, [], "\n".join(lines),
                  argv=argv)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
