"""`ClothSolver.reset` with velocities: a batch started from a running solver's mid-episode state (what the planner's
candidates branch from) continues as the uninterrupted episode does."""

import numpy as np
import warp as wp

from clothsim import SimConfig, grid_template
from clothsim.solver import ClothSolver
from clothsim.tasks import plan_episode

TEMPLATE = grid_template(10, 10, 0.0278)
CONFIG = SimConfig(episode_frames=24, grasp_radius=0.03, max_strain=1.5)


def _step(solver, actions):
    out = []
    for a in actions:
        solver.set_action(wp.array(np.repeat(a[None], solver.batch, 0), dtype=wp.vec3))
        solver.step()
        out.append(solver.positions())
    return np.stack(out, 1)  # (B, T, N, 3)


def test_a_batch_started_from_a_mid_episode_state_continues_the_episode():
    plan = plan_episode(TEMPLATE, CONFIG, 0, 4, 1)  # a diagonal fold: the cloth is moving at the branch point
    split = 10
    whole = ClothSolver(TEMPLATE, CONFIG, 1)
    whole.reset(plan.initial_positions[None], plan.grasp_mask[None])
    _step(whole, plan.actions[:split])
    x, v = whole.positions(), whole.velocities()
    assert np.abs(v).max() > 0.05  # m/s: a real mid-episode state, not one at rest
    rest = _step(whole, plan.actions[split:])[0]                                   # (T, N, 3)

    branch = ClothSolver(TEMPLATE, CONFIG, 3)  # three copies, as a candidate batch is
    branch.reset(np.repeat(x, 3, 0), np.repeat(plan.grasp_mask[None], 3, 0), np.repeat(v, 3, 0))
    branched = _step(branch, plan.actions[split:])                                 # (3, T, N, 3)
    np.testing.assert_array_equal(branched[0], branched[2])
    assert np.abs(branched[0] - rest).max() < 1e-4  # m; a rest-started branch is off by millimetres
    still = ClothSolver(TEMPLATE, CONFIG, 1)
    still.reset(x, plan.grasp_mask[None])
    assert np.abs(_step(still, plan.actions[split:])[0] - rest).max() > 1e-3
