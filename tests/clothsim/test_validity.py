"""Episode figures (issue #2's physics criteria) on constructed positions, and their table in bench/sim_quality.py."""

import numpy as np
import pytest

from clothsim import SimConfig, grid_template
from clothsim.validity import episode_figures

GRID = grid_template(12, 12)  # 0.00625 m spacing


def test_figures_of_a_resting_and_a_stretched_cloth():
    config = SimConfig()
    rest = np.repeat(GRID.rest_positions[None].astype(np.float64), 3, axis=0)  # (T, N, 3)
    f = episode_figures(rest, GRID, config)
    assert f["worst_strain"] == pytest.approx(0.0, abs=1e-6) and f["p99_strain"] == pytest.approx(0.0, abs=1e-6)
    # At rest the closest pair that must be spaced is two edges apart: 12.5 mm = 2.08 collision distances.
    assert f["closest"] == pytest.approx(2 * 0.00625 / config.collision_distance, rel=1e-5)
    stretched = rest.copy()
    stretched[1, GRID.num_vertices - 1, 0] += 0.1 * 0.00625  # the last vertex 10 % out along its row edge
    g = episode_figures(stretched, GRID, config)
    assert g["worst_strain"] == pytest.approx(0.1, rel=1e-4)
    assert g["median_strain"] == pytest.approx(0.0, abs=1e-6)


def test_quality_table_counts_the_criteria(bench_script):
    bench = bench_script("sim_quality")
    rows = [{"seed": 3, "task": "diagonal-fold", "valid": True, "reason": "", "worst_strain": 0.08,
             "p99_strain": 0.05, "median_strain": 0.001, "closest": 0.95},
            {"seed": 3, "task": "vertical-lift", "valid": False, "reason": "edge strain 0.7 exceeds 0.6",
             "worst_strain": 0.7, "p99_strain": 0.2, "median_strain": 0.01, "closest": 0.5}]
    text = bench.render(rows)
    assert "| 3 | vertical-lift | no: edge strain 0.7 exceeds 0.6 | 0.7000 |" in text
    assert "Worst strain < 10 %: 1 of 2 episodes (worst of all 0.7000" in text and "collision distances: 1 of 2; valid: 1 of 2." in text
