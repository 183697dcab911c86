"""Episode validity: a simulated episode that is non-finite, over-stretched, too fast or below the ground is
rejected with a reason, never passed on as data."""

from __future__ import annotations

import numpy as np

from clothsim.config import SimConfig
from clothsim.template import Template


def edge_strain(positions: np.ndarray, template: Template) -> np.ndarray:
    """|l - L| / L of every material edge: positions (..., N, 3) -> (..., E)."""
    e = template.edges
    length = np.linalg.norm(positions[..., e[:, 1], :] - positions[..., e[:, 0], :], axis=-1)
    rest = template.rest_lengths
    return np.abs(length - rest) / rest


def colliding_pairs(template: Template, config: SimConfig) -> np.ndarray:
    """(N, N) bool: the particle pairs self-collision must keep a collision distance apart (material distance >=
    rest_skip_factor * collision_distance; closer pairs are rest neighbours, which the constraints space)."""
    uv = template.uv.astype(np.float64)
    return np.linalg.norm(uv[:, None] - uv[None], axis=-1) >= config.rest_skip_factor * config.collision_distance


def closest_colliding_distance(positions: np.ndarray, template: Template, config: SimConfig) -> float:
    """Smallest distance in metres over all frames between `colliding_pairs`: positions (T, N, 3) of one episode."""
    pairs = colliding_pairs(template, config)
    best = np.inf
    for x in positions.astype(np.float64):
        sq = (x * x).sum(1)
        best = min(best, float((sq[:, None] + sq[None, :] - 2.0 * x @ x.T)[pairs].min()))
    return float(np.sqrt(max(best, 0.0)))


def episode_figures(positions: np.ndarray, template: Template, config: SimConfig) -> dict[str, float]:
    """Issue #2's physics figures of one episode, positions (T, N, 3): the worst |strain| of any edge in any frame,
    its 99th percentile and median, and the closest colliding pair in collision distances."""
    strain = edge_strain(positions, template)                                       # (T, E)
    return {"worst_strain": float(strain.max()), "p99_strain": float(np.quantile(strain, 0.99)),
            "median_strain": float(np.median(strain)),
            "closest": closest_colliding_distance(positions, template, config) / config.collision_distance}


def reject_reason(positions: np.ndarray, template: Template, config: SimConfig) -> str:
    """positions (T, N, 3) of one episode -> "" if valid, else a one-line reason."""
    if not np.isfinite(positions).all():
        return "non-finite positions"
    strain = float(edge_strain(positions, template).max())
    if strain > config.max_strain:
        return f"edge strain {strain:.3f} exceeds {config.max_strain}"
    if len(positions) > 1:
        speed = float(np.linalg.norm(np.diff(positions, axis=0), axis=-1).max() / config.frame_dt)
        if speed > config.max_speed:
            return f"vertex speed {speed:.2f} m/s exceeds {config.max_speed}"
    depth = float(-positions[..., 1].min())
    if depth > config.max_penetration:
        return f"ground penetration {depth:.2e} m exceeds {config.max_penetration}"
    return ""
