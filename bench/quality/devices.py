"""The default episodes (seed 3, all three tasks) on the CPU and on CUDA: the same physics on both schedules?

    python -m bench.quality.devices            # needs a CUDA device

The CPU runs one serial kernel per episode, CUDA per-colour launches; both must give the same episodes to float
tolerance (different summation order), the same validity and the same strain / collision figures. Results replace
the card's section of results/sim-devices.md (bench/provenance.py).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from bench.provenance import write_results
from clothsim import SimConfig, simulate
from clothsim.template import grid_template
from clothsim.validity import episode_figures
from pipeline.distributed import cpu_model

ROOT = Path(__file__).resolve().parents[2]


def figures(episodes, template, config) -> list[str]:
    rows = []
    for b, q in enumerate(episodes.positions):
        f = episode_figures(q, template, config)
        rows.append(f"- task {b}: valid {bool(episodes.valid[b])}, worst edge {f['worst_strain']:.3f}, "
                    f"p99 {f['p99_strain']:.3f}, closest far pair {f['closest']:.2f} collision distances")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "sim-devices.md")
    args = parser.parse_args()
    template, config = grid_template(), SimConfig()
    runs = {device: simulate([0, 1, 2], seed=3, template=template, config=config, device=device)
            for device in ("cpu", "cuda")}
    diff = np.abs(runs["cpu"].positions - runs["cuda"].positions).max(axis=(1, 2, 3))
    lines = []
    for device, episodes in runs.items():
        lines += [f"{'CPU, ' + cpu_model() if device == 'cpu' else 'CUDA'} (seed 3, tasks 0, 1, 2):", "",
                  *figures(episodes, template, config), ""]
    lines.append("max |cpu - cuda| per episode (m): " + ", ".join(f"{d:.6f}" for d in diff))
    body = "\n".join(lines)
    print(body)
    write_results(args.out, "# The simulator on the CPU and on CUDA: the same physics on both schedules?", "cuda", [],
                  body)
    print(f"wrote {args.out}")

if __name__ == "__main__":
    main()
