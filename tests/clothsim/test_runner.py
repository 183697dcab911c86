"""EpisodeRunner: one solver and its buffers reused from batch to batch, the same episodes as `simulate`."""

import numpy as np
import pytest

from clothsim import SimConfig, grid_template, simulate
from clothsim.simulate import EpisodeRunner
from clothsim.tasks import TaskGeometry, plan_episode, plan_episodes

SMALL = grid_template(10, 9, 0.02)
CONFIG = SimConfig(substeps=6, episode_frames=8)


def test_a_reused_runner_gives_each_batch_as_a_fresh_simulation():
    runner = EpisodeRunner(SMALL, CONFIG, "cpu")
    batches = [[0, 1, 2], [5, 3, 4], [7]]  # a smaller last batch gets its own solver
    outs = []
    for ids in batches:
        out = runner.run(ids, [i % 3 for i in ids], 4)
        fresh = simulate(ids, seed=4, template=SMALL, config=CONFIG)
        np.testing.assert_array_equal(out.positions, fresh.positions)
        np.testing.assert_array_equal(out.actions, fresh.actions)
        np.testing.assert_array_equal(out.grasp_mask, fresh.grasp_mask)
        assert out.episode_id.tolist() == ids and out.reject_reason == fresh.reject_reason
        outs.append(out)
    # Double-buffered: a batch's positions survive the next batch of its size (the one after overwrites them).
    np.testing.assert_array_equal(outs[0].positions, simulate([0, 1, 2], 4, SMALL, CONFIG).positions)


def test_one_batch_in_flight():
    runner = EpisodeRunner(SMALL, CONFIG, "cpu")
    with pytest.raises(RuntimeError, match="no batch was launched"):
        runner.collect()
    runner.launch(runner.plan([0], [0], 1))
    with pytest.raises(RuntimeError, match="collect the launched batch"):
        runner.launch(runner.plan([1], [1], 1))
    assert runner.collect().episode_id.tolist() == [0]


def test_rejections_come_with_the_reasons_of_the_device_check():
    strict = SimConfig(substeps=6, episode_frames=8, max_strain=1e-4)  # any motion strains an edge past this
    out = EpisodeRunner(SMALL, strict, "cpu").run([0, 1], [0, 1], 2)
    assert not out.valid.any() and all(r.startswith("edge strain") for r in out.reject_reason)


def test_shared_task_geometry_plans_exactly_as_a_fresh_one():
    config = SimConfig()
    ids, tasks = list(range(12)), [i % 3 for i in range(12)]
    shared = plan_episodes(SMALL, config, 9, ids, tasks)
    shared[0].grasp_mask[:] = True  # a plan's pinch is its own array: changing it changes no other plan
    for i, (episode, task) in enumerate(zip(ids, tasks, strict=True)):
        alone = plan_episode(SMALL, config, 9, episode, task, TaskGeometry(SMALL, config.grasp_radius))
        for field in ("initial_positions", "actions", "target"):
            np.testing.assert_array_equal(getattr(shared[i], field), getattr(alone, field))
        if i:
            np.testing.assert_array_equal(shared[i].grasp_mask, alone.grasp_mask)
        assert shared[i].pick_vertex == alone.pick_vertex
