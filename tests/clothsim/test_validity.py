"""Episode figures (issue #2's physics criteria) on constructed positions, and their table in bench/quality/sim.py."""

import numpy as np
import pytest

from bench.quality import sim as sim_quality
from clothsim import SimConfig, grid_template
from clothsim.validity import edge_strain, episode_figures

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


def test_quality_table_counts_the_criteria():
    rows = [{"seed": 3, "task": "diagonal-fold", "valid": True, "reason": "", "worst_strain": 0.08,
             "p99_strain": 0.05, "median_strain": 0.001, "closest": 0.95},
            {"seed": 3, "task": "vertical-lift", "valid": False, "reason": "edge strain 0.7 exceeds 0.6",
             "worst_strain": 0.7, "p99_strain": 0.2, "median_strain": 0.01, "closest": 0.5}]
    text = sim_quality.render(rows)
    assert "| 3 | vertical-lift | no: edge strain 0.7 exceeds 0.6 | 0.7000 |" in text
    assert "Worst strain < 10 %: 1 of 2 episodes (worst of all 0.7000" in text and "collision distances: 1 of 2; valid: 1 of 2." in text


# ------------------------------------------------------------------------------------------------
#                                      The device check (EpisodeChecker)
# ------------------------------------------------------------------------------------------------

def _check(positions: np.ndarray, overflow: np.ndarray | None = None):
    """EpisodeChecker's extremes of (B, T, N, 3) float32 positions on the CPU device."""
    import warp as wp

    from clothsim.validity import EpisodeChecker

    b, t, n, _ = positions.shape
    checker = EpisodeChecker(GRID, SimConfig(), b, "cpu")
    record = wp.array(np.ascontiguousarray(positions).reshape(-1, 3), dtype=wp.vec3, device="cpu")
    flags = np.zeros(b * n, np.int32) if overflow is None else overflow.astype(np.int32).ravel()
    checker.launch(record, t, wp.array(flags, dtype=wp.int32, device="cpu"))
    return checker.extremes()


def _random_episodes(seed: int, batch: int = 3, frames: int = 5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q = np.repeat(GRID.rest_positions[None, None], frames, axis=1).repeat(batch, axis=0)  # (B, T, N, 3)
    q = q + rng.normal(0.0, 0.0005, q.shape)
    return q.astype(np.float32)


def test_device_extremes_match_numpy_per_episode():
    q = _random_episodes(0)
    q[1, 3, 7, 1] = -0.003  # one vertex of episode 1 below the ground
    ex = _check(q)
    for b in range(len(q)):
        strain = edge_strain(q[b], GRID).max()
        move = np.linalg.norm(np.diff(q[b], axis=0), axis=-1).max()
        np.testing.assert_allclose(ex.worst_strain[b], strain, rtol=1e-6)
        np.testing.assert_allclose(ex.worst_move[b], move, rtol=1e-6)
        assert ex.worst_depth[b] == -q[b, ..., 1].min()  # a negation and a max: exact
    assert ex.worst_depth[1] == pytest.approx(0.003) and not ex.non_finite.any() and not ex.contact_overflow.any()


def test_device_check_flags_non_finite_and_overflow_per_episode():
    q = _random_episodes(1)
    q[2, 4, 100, 0] = np.nan
    q[0, 0, 3, 2] = np.inf
    overflow = np.zeros((3, GRID.num_vertices), bool)
    overflow[1, GRID.num_vertices - 1] = True  # the last particle of episode 1 overflowed its candidate list
    ex = _check(q, overflow)
    assert ex.non_finite.tolist() == [True, False, True]
    assert ex.contact_overflow.tolist() == [False, True, False]


def test_reject_reasons_name_the_first_violated_bound():
    from clothsim.validity import EpisodeExtremes, reject_reasons

    config = SimConfig()
    ok = dict(worst_strain=0.05, worst_move=0.01, worst_depth=0.0, non_finite=False, contact_overflow=False)
    cases = [({}, ""),
             ({"worst_depth": 2e-4}, "ground penetration 2.00e-04 m exceeds 0.0001"),
             ({"worst_move": 0.4, "worst_depth": 2e-4}, "vertex speed 5.00 m/s exceeds 4.0"),
             ({"worst_strain": 0.75, "worst_move": 0.4}, "edge strain 0.750 exceeds 0.6"),
             ({"non_finite": True, "worst_strain": 0.75}, "non-finite positions"),
             ({"contact_overflow": True, "non_finite": True}, "more than 64 self-contact candidates")]
    rows = [{**ok, **change} for change, _ in cases]
    extremes = EpisodeExtremes(**{k: np.array([r[k] for r in rows]) for k in ok})
    for reason, (_, expected) in zip(reject_reasons(extremes, config), cases, strict=True):
        assert reason.startswith(expected) and bool(reason) == bool(expected), (reason, expected)
