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
