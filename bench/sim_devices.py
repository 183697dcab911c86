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


def figures(episodes, template, config) -> list[str]:
    e = template.edges
    rest = np.linalg.norm(template.rest_positions[e[:, 1]] - template.rest_positions[e[:, 0]], axis=1)
    uv = template.uv.astype(np.float64)
    far = np.linalg.norm(uv[:, None] - uv[None], axis=-1) >= config.rest_skip_factor * config.collision_distance
    rows = []
    for b, q in enumerate(episodes.positions.astype(np.float64)):
        strain = np.abs(np.linalg.norm(q[:, e[:, 1]] - q[:, e[:, 0]], axis=-1) / rest - 1)
        closest = min(np.linalg.norm(x[:, None] - x[None], axis=-1)[far].min() for x in q) / config.collision_distance
        rows.append(f"task {b}: valid {bool(episodes.valid[b])}, worst edge {strain.max():.3f}, "
                    f"p99 {np.quantile(strain, 0.99):.3f}, closest far pair {closest:.2f} collision distances")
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
