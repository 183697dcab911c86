"""The default episodes (seed 3, all three tasks) on the CPU and on CUDA: the same physics on both schedules?

    python bench/sim_devices.py            # needs a CUDA device

The CPU runs one serial kernel per episode, CUDA per-colour launches; both must give the same episodes to float
tolerance (different summation order), the same validity and the same strain / collision figures.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from clothsim import SimConfig, simulate  # noqa: E402
from clothsim.template import grid_template  # noqa: E402
from clothsim.validity import episode_figures  # noqa: E402


def figures(episodes, template, config) -> list[str]:
    rows = []
    for b, q in enumerate(episodes.positions):
        f = episode_figures(q, template, config)
        rows.append(f"task {b}: valid {bool(episodes.valid[b])}, worst edge {f['worst_strain']:.3f}, "
                    f"p99 {f['p99_strain']:.3f}, closest far pair {f['closest']:.2f} collision distances")
    return rows


def main() -> None:
    template, config = grid_template(), SimConfig()
    runs = {device: simulate([0, 1, 2], seed=3, template=template, config=config, device=device)
            for device in ("cpu", "cuda")}
    for device, episodes in runs.items():
        print(device, *figures(episodes, template, config), sep="\n  ")
    diff = np.abs(runs["cpu"].positions - runs["cuda"].positions).max(axis=(1, 2, 3))
    print("max |cpu - cuda| per episode (m):", np.array2string(diff, precision=6))


if __name__ == "__main__":
    main()
