"""Simulator configuration: physics, solver, gripper, episode length and the task randomization ranges.

Defaults follow SoftGym (REFERENCE.md): 0.08 s control steps, gravity 9.8, friction 0.75, ~0.5 kg for the
0.25 m square cloth (8 kg/m^2), stretch > shear > bend stiffness. Compliances are XPBD's (metres per newton).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field


@dataclass(frozen=True)
class TaskRanges:
    """Per-episode randomization, drawn from the episode's own random stream (see tasks.py)."""

    rotation: tuple[float, float] = (-math.pi, math.pi)  # in-plane rotation of the cloth (rad)
    offset: float = 0.04  # uniform x/z translation of the cloth centre in [-offset, offset] (m)
    move_steps: tuple[int, int] = (14, 26)  # control steps the carry takes (speed), inclusive
    start_delay: tuple[int, int] = (0, 2)  # control steps before the gripper moves, inclusive
    min_hold: int = 6  # the episode always ends with >= this many still steps so the cloth settles
    arc_height: tuple[float, float] = (0.06, 0.14)  # apex of the fold arc above the straight line (m)
    target_jitter: float = 0.015  # uniform in-plane jitter of the fold target (m)
    side_fraction: tuple[float, float] = (0.3, 0.7)  # where on the opposite side a corner-to-side fold lands
    lift_height: tuple[float, float] = (0.30, 0.40)  # vertical-lift height above the ground (m)
    land_clearance: float = 2.5  # a fold sets the pinch down this many collision distances above the lower layer


@dataclass(frozen=True)
class SimConfig:
    # ---- time
    frame_dt: float = 0.08  # one control step (SoftGym env step)
    substeps: int = 40  # XPBD substeps per control step, one Gauss-Seidel iteration each ("small steps")
    tethers: bool = True  # long-range attachments of every particle to every grasped vertex
    long_range_hops: tuple[int, ...] = (2, 4, 8)  # unilateral max-distance limits between vertices this many edges apart
    long_range_every: int = 3  # substeps between sweeps of those limits (1: every substep)
    iterations: int = 1  # Gauss-Seidel sweeps over the distance constraints per substep
    # Strain limiting (Provot 1995): a coloured Gauss-Seidel sweep over the mesh edges projects any edge outside
    # [1 - s, 1 + s] x rest back to the band's edge (grasped vertices immovable), after the tethers and again after
    # the contacts (then the ground clamp; the substep's velocities come from the result).
    strain_limit: float = 0.1
    strain_limit_passes: int = 1  # sweeps before the contacts, per substep (0: none)
    strain_limit_post_passes: int = 1  # sweeps after the contacts per substep (0: the contacts have the last word)
    # Settle (positions only, velocities untouched): each control step ends with iterations of a contact pass, a strain
    # band sweep (over-relaxed, the band 1 % inside strain_limit: solver.SETTLE_BAND) and the
    # ground, until one moves nothing (within a small tolerance: solver.SETTLE_*); the last iterations skip the
    # contacts, so the band has the last word.
    settle_iterations: int = 40
    settle_contact_iterations: int = 20
    settle_omega: float = 1.6
    episode_frames: int = 38  # frames per episode (3 observed + 35 predicted); actions = frames - 1
    # ---- material
    areal_density: float = 8.0  # kg/m^2 (SoftGym: ~0.5 kg over 0.25 m x 0.25 m)
    stretch_compliance: float = 1e-8  # m/N, mesh edges: nearly inextensible
    shear_compliance: float = 1e-6  # m/N, the other quad diagonal
    bend_compliance: float = 2e-3  # m/N, opposite vertices across non-diagonal edges: soft, folds easily
    air_drag: float = 0.3  # 1/s, linear drag on absolute velocity
    internal_damping: float = 0.02  # fraction of edge-aligned relative velocity removed per substep (rest-length units)
    gravity: float = 9.8
    # ---- contact
    ground_friction: float = 0.75  # Coulomb, position-based (static = dynamic)
    collision_distance: float = 0.006  # self-collision: min distance between non-neighbouring particles (m)
    rest_skip_factor: float = 2.0  # pairs closer than factor * collision_distance in material space never collide
    collision_skin: float = 0.006  # contact candidates reach this much past the collision distance (m)
    # Verlet-list rebuilds: an episode's contact candidates are rebuilt once the displacement of its particles since
    # the last rebuild spans more than the skin (then no pair within collision distance can be missing from them);
    # False: every grid_rebuild_every substeps, whatever moved.
    rebuild_when_moved: bool = True
    grid_rebuild_every: int = 4  # substeps between rebuilds when rebuild_when_moved is False
    max_contact_candidates: int = 64  # per particle and rebuild (default episodes need <= ~25); more is rejected
    self_friction: float = 0.3  # friction between cloth layers in contact
    # ---- gripper
    grasp_radius: float = 0.01  # vertices within this material distance of the pick point are grasped (a pinch)
    # ---- validity (an episode violating any of these is rejected)
    # Measured at the defaults (40 x 40, seeds 3, 5, 100-104 and 106-112, all tasks; results/sim-quality.md): median
    # |strain| < 1 %, every edge of every frame < 10 % (the settle iterations; 0.10-0.23 before them, 0.24-0.75
    # without any strain limiting); 0.6 rejects blow-ups only.
    max_strain: float = 0.6  # |l - L| / L of any material edge in any frame
    max_speed: float = 4.0  # m/s of any vertex between frames
    max_penetration: float = 1e-4  # m below the ground plane
    tasks: TaskRanges = field(default_factory=TaskRanges)

    @property
    def substep_dt(self) -> float:
        return self.frame_dt / self.substeps

    @property
    def num_actions(self) -> int:
        return self.episode_frames - 1

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> SimConfig:
        data = dict(data)
        tasks = data.pop("tasks", {})
        tasks = {k: tuple(v) if isinstance(v, list) else v for k, v in tasks.items()}
        data = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**data, tasks=TaskRanges(**tasks))

    def validate(self) -> SimConfig:
        """Raise ValueError naming the first bad value; return self so calls can chain."""
        positive = ("frame_dt", "areal_density", "gravity", "collision_distance", "grasp_radius", "max_strain",
                    "max_speed")
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"sim config {name} must be positive, got {value!r}")
        non_negative = ("stretch_compliance", "shear_compliance", "bend_compliance", "air_drag", "internal_damping",
                        "ground_friction", "collision_skin", "self_friction", "max_penetration", "rest_skip_factor")
        for name in non_negative:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"sim config {name} must be >= 0, got {value!r}")
        if not (isinstance(self.strain_limit, (int, float)) and 0 < self.strain_limit < 1):
            raise ValueError(f"sim config strain_limit must be in (0, 1), got {self.strain_limit!r}")
        if not (isinstance(self.settle_omega, (int, float)) and 0 < self.settle_omega < 2):
            raise ValueError(f"sim config settle_omega must be in (0, 2), got {self.settle_omega!r}")
        for name in ("strain_limit_passes", "strain_limit_post_passes", "settle_iterations",
                     "settle_contact_iterations"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 0:
                raise ValueError(f"sim config {name} must be an integer >= 0, got {value!r}")
        for name in ("substeps", "grid_rebuild_every", "max_contact_candidates", "long_range_every"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"sim config {name} must be a positive integer, got {value!r}")
        if not isinstance(self.rebuild_when_moved, bool):
            raise ValueError(f"sim config rebuild_when_moved must be true or false, got {self.rebuild_when_moved!r}")
        if not isinstance(self.episode_frames, int) or self.episode_frames < 2:
            raise ValueError(f"sim config episode_frames must be an integer >= 2, got {self.episode_frames!r}")
        if self.internal_damping >= 1:
            raise ValueError(f"sim config internal_damping must be < 1, got {self.internal_damping}")
        t = self.tasks
        for name in ("move_steps", "start_delay"):
            lo, hi = getattr(t, name)
            if not (isinstance(lo, int) and isinstance(hi, int) and 0 <= lo <= hi):
                raise ValueError(f"sim config tasks.{name} must be integers 0 <= lo <= hi, got {(lo, hi)}")
        if t.move_steps[0] < 1:
            raise ValueError(f"sim config tasks.move_steps must be >= 1 steps, got {t.move_steps}")
        for name in ("rotation", "arc_height", "side_fraction", "lift_height"):
            lo, hi = getattr(t, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ValueError(f"sim config tasks.{name} must be a range lo <= hi, got {(lo, hi)}")
        if not (math.isfinite(t.land_clearance) and t.land_clearance >= 0):
            raise ValueError(f"sim config tasks.land_clearance must be >= 0, got {t.land_clearance}")
        if t.lift_height[0] <= 0:
            raise ValueError(f"sim config tasks.lift_height must be positive, got {t.lift_height}")
        return self
