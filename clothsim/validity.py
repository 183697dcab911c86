"""Episode validity: a simulated episode that is non-finite, over-stretched, too fast or below the ground is
rejected with a reason, never passed on as data.

The check runs where the episodes are, on the solver's device (`EpisodeChecker`: one Warp launch over the batch's
recorded frames, a few numbers per episode back to the host), so that a batch of 4,096 episodes on a GPU is not
copied to the host and scanned there by numpy (~20 ms an episode on one CPU core). The numpy functions below are the
physics figures of issue #2 (bench/quality/sim.py, tests), and the reference the kernel is tested against.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from clothsim.config import SimConfig
from clothsim.template import Template

wp.set_module_options({"enable_backward": False, "optimization_level": 3})

# Threads per episode scanning its frames (each keeps its own extremes, the host takes the max: the same numbers for
# any count): many on a GPU; one on the CPU, where a launch's threads run one after another and one thread reads
# each frame in order (5x faster than 64 lanes striding through it).
CUDA_CHECK_LANES = 64
NON_FINITE = wp.constant(1)  # bits of an episode's flags
CONTACT_OVERFLOW = wp.constant(2)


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


# ------------------------------------------------------------------------------------------------
#                                      On the device
# ------------------------------------------------------------------------------------------------

@wp.kernel
def episode_extremes(
    record: wp.array(dtype=wp.vec3),  # (B * T * N,) each episode's frames, episode-major: [(b * T + t) * N + i]
    num_frames: int,
    num_vertices: int,
    edge_i: wp.array(dtype=wp.int32),  # (E,) material edges (template.edges)
    edge_j: wp.array(dtype=wp.int32),
    edge_rest: wp.array(dtype=wp.float32),  # (E,) template.rest_lengths
    overflow: wp.array(dtype=wp.int32),  # (B * N,) the solver's sticky contact-list overflow flags
    lanes: int,
    worst_strain: wp.array(dtype=wp.float32),  # (B * lanes,) out: largest |l - L| / L this lane saw
    worst_move: wp.array(dtype=wp.float32),  # (B * lanes,) out: largest vertex move between consecutive frames
    worst_depth: wp.array(dtype=wp.float32),  # (B * lanes,) out: largest depth below the ground (-y)
    flags: wp.array(dtype=wp.int32),  # (B * lanes,) out: NON_FINITE | CONTACT_OVERFLOW
):
    b, lane = wp.tid()
    n = num_vertices
    num_edges = edge_i.shape[0]
    move = wp.float32(0.0)  # dynamic loop variables
    depth = wp.float32(-1.0e30)
    strain = wp.float32(0.0)
    bad = wp.int32(0)
    for t in range(num_frames):
        frame = (b * num_frames + t) * n
        for i in range(lane, n, lanes):  # every vertex of the frame
            x = record[frame + i]
            if not wp.isfinite(x):
                bad = bad | NON_FINITE
            depth = wp.max(depth, -x[1])
            if t > 0:
                move = wp.max(move, wp.length(x - record[frame - n + i]))
        for e in range(lane, num_edges, lanes):  # every edge of the frame
            rest = edge_rest[e]
            length = wp.length(record[frame + edge_j[e]] - record[frame + edge_i[e]])
            strain = wp.max(strain, wp.abs(length - rest) / rest)
    for i in range(lane, n, lanes):
        if overflow[b * n + i] != 0:
            bad = bad | CONTACT_OVERFLOW
    out = b * lanes + lane
    worst_strain[out] = strain
    worst_move[out] = move
    worst_depth[out] = depth
    flags[out] = bad


@dataclass
class EpisodeExtremes:
    """Per-episode extremes over all frames, what validity is judged on (each (B,))."""

    worst_strain: np.ndarray  # float32 |l - L| / L of the most strained edge
    worst_move: np.ndarray  # float32 metres, the largest move of a vertex between consecutive frames
    worst_depth: np.ndarray  # float32 metres below the ground plane of the lowest vertex
    non_finite: np.ndarray  # bool
    contact_overflow: np.ndarray  # bool: a particle had more than max_contact_candidates candidates


class EpisodeChecker:
    """Validity of a batch of recorded episodes, computed on their device (one launch; B x 4 lanes' numbers back)."""

    def __init__(self, template: Template, config: SimConfig, batch: int, device: str) -> None:
        self.config, self.batch, self.device = config, int(batch), device
        self.lanes = CUDA_CHECK_LANES if wp.get_device(device).is_cuda else 1
        self.num_vertices = template.num_vertices
        self.edge_i = wp.array(template.edges[:, 0].astype(np.int32), dtype=wp.int32, device=device)
        self.edge_j = wp.array(template.edges[:, 1].astype(np.int32), dtype=wp.int32, device=device)
        self.edge_rest = wp.array(template.rest_lengths, dtype=wp.float32, device=device)
        size = self.batch * self.lanes
        self.worst_strain = wp.zeros(size, dtype=wp.float32, device=device)
        self.worst_move = wp.zeros(size, dtype=wp.float32, device=device)
        self.worst_depth = wp.zeros(size, dtype=wp.float32, device=device)
        self.flags = wp.zeros(size, dtype=wp.int32, device=device)

    def launch(self, record: wp.array, num_frames: int, overflow: wp.array) -> None:
        """Enqueue the scan of `record` (B * T * N vec3, episode-major) and the solver's overflow flags."""
        wp.launch(episode_extremes, dim=(self.batch, self.lanes), device=self.device,
                  inputs=[record, num_frames, self.num_vertices, self.edge_i, self.edge_j, self.edge_rest, overflow,
                          self.lanes],
                  outputs=[self.worst_strain, self.worst_move, self.worst_depth, self.flags])

    def extremes(self) -> EpisodeExtremes:
        """The launched scan's result (waits for it)."""
        def per_episode(arr: wp.array) -> np.ndarray:
            return arr.numpy().reshape(self.batch, self.lanes)

        flags = np.bitwise_or.reduce(per_episode(self.flags), axis=1)
        return EpisodeExtremes(worst_strain=per_episode(self.worst_strain).max(1),
                               worst_move=per_episode(self.worst_move).max(1),
                               worst_depth=per_episode(self.worst_depth).max(1),
                               non_finite=(flags & NON_FINITE) != 0, contact_overflow=(flags & CONTACT_OVERFLOW) != 0)


def reject_reasons(extremes: EpisodeExtremes, config: SimConfig) -> list[str]:
    """"" for a valid episode, else a one-line reason (the first violated bound, in this order)."""
    reasons = []
    for k in range(len(extremes.worst_strain)):
        speed = float(extremes.worst_move[k]) / config.frame_dt
        if extremes.contact_overflow[k]:
            reasons.append(f"more than {config.max_contact_candidates} self-contact candidates for one particle "
                           "(raise max_contact_candidates)")
        elif extremes.non_finite[k]:
            reasons.append("non-finite positions")
        elif extremes.worst_strain[k] > config.max_strain:
            reasons.append(f"edge strain {float(extremes.worst_strain[k]):.3f} exceeds {config.max_strain}")
        elif speed > config.max_speed:
            reasons.append(f"vertex speed {speed:.2f} m/s exceeds {config.max_speed}")
        elif extremes.worst_depth[k] > config.max_penetration:
            reasons.append(f"ground penetration {float(extremes.worst_depth[k]):.2e} m exceeds "
                           f"{config.max_penetration}")
        else:
            reasons.append("")
    return reasons
