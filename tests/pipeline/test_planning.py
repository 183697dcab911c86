"""The planner (pipeline.planning) on the CPU: with clothsim as the model it recovers a goal that known actions
reach; an executed plan keeps the grasped vertices on its commanded actions exactly; CEM never leaves the action
set; `mpd plan` on the smoke config with tiny trained models runs in under a minute."""

import json
import time

import numpy as np
import pytest
from test_run import TINY  # the tiny smoke settings test_run trains with
from typer.testing import CliRunner

from clothsim import SimConfig, grid_template, simulate
from pipeline.planning import (
    CEMPlanner,
    Goal,
    ModelDynamics,
    PlanConfig,
    SimDynamics,
    grasp_error,
    project_actions,
    run_goal,
    scripted_action_bounds,
    start_env,
)
from pipeline.predictors import KinematicPredictor

TEMPLATE = grid_template(10, 10, 0.0278)
CONFIG = SimConfig(episode_frames=18, grasp_radius=0.03, max_strain=1.5)  # 3 observed frames + 3 windows
PLAN = PlanConfig(candidates=32, iterations=4, elites=5, horizon_windows=2)


@pytest.fixture(scope="module")
def bounds():
    return scripted_action_bounds(TEMPLATE, CONFIG)


def _goal(episode_id, task):
    ep = simulate([episode_id], seed=0, template=TEMPLATE, config=CONFIG, tasks=[task])
    assert ep.valid[0]
    return Goal(episode_id, task, ep.positions[0], ep.actions[0], ep.grasp_mask[0])


def _in_set(actions, previous, bounds, eps=1e-12):
    """Every step inside the box and within max_change of the step before, within `eps` (m) of rounding."""
    steps = np.concatenate([previous[None], actions])                           # (1 + L, 3)
    inside = (actions >= bounds.low - eps).all() and (actions <= bounds.high + eps).all()
    return inside and (np.abs(np.diff(steps, axis=0)) <= bounds.max_change + eps).all()


def test_the_sim_planner_recovers_a_goal_reached_by_known_actions(bounds):
    goal = _goal(1, 1)  # a diagonal fold
    scores = run_goal(goal, TEMPLATE, CONFIG, {"sim": lambda: SimDynamics(TEMPLATE, CONFIG, PLAN.candidates)},
                      bounds, PLAN)
    assert scores["replay"]["final_distance"] == 0.0  # the reference: the scripted actions reach the goal exactly
    sim, rand = scores["sim"], scores["random"]
    assert sim["final_distance"] < 0.02 and sim["final_distance"] < 0.2 * rand["final_distance"]
    assert sim["chamfer"] < 0.02
    assert sim["prediction_error"] == 0.0  # the oracle: its branches from the real state are the real future
    assert sim["step_seconds"] > 0


def test_an_executed_plan_keeps_the_grasp_on_the_commanded_actions_and_inside_the_set(bounds):
    goal = _goal(5, 2)  # a lift
    planner = CEMPlanner(ModelDynamics(KinematicPredictor(0.0)), bounds, PLAN)  # a real predictor, cheap
    env = start_env(TEMPLATE, CONFIG, goal)
    result = planner.run(goal, env, CONFIG.episode_frames, use_sim_state=False)
    assert result.frames.shape == goal.positions.shape and result.predicted.shape[0] == CONFIG.episode_frames - 3
    m = goal.grasp_mask
    np.testing.assert_array_equal(result.frames[1:, m], result.frames[:-1, m] + result.actions[:, None])  # exact
    assert grasp_error(result.frames, result.actions, m) == 0.0
    planned = result.actions[2:].astype(np.float64)  # after the episode's own 2 history actions
    assert _in_set(planned, result.actions[1].astype(np.float64), bounds, eps=1e-7)  # executed as float32


def test_projection_puts_any_candidate_inside_the_action_set(bounds):
    rng = np.random.default_rng(0)
    samples = rng.normal(0, 1.0, (64, 12, 3))  # metres per step: far outside the set
    previous = np.array([0.01, 0.0, -0.02])
    out = project_actions(samples, previous, bounds, height=0.0, floor=0.0)
    for seq in out:
        assert _in_set(seq, previous, bounds)
    assert (np.cumsum(out[:, :, 1], axis=1) >= -1e-9).all()  # starting from rest at the floor: never below it


def test_bad_plan_settings_are_named():
    with pytest.raises(ValueError, match="elites"):
        PlanConfig(candidates=4, elites=8).validate()
    with pytest.raises(ValueError, match="success_threshold"):
        PlanConfig(success_threshold=0.0).validate()


# ------------------------------------------------------------------------------------------------
#                                      `mpd plan` on a tiny trained smoke run
# ------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny_trained(tmp_path_factory):
    from pipeline.run import run_all

    run_dir = tmp_path_factory.mktemp("plan") / "run"
    run_all("smoke", TINY, run_dir, "cpu", until="train ddpm")
    return run_dir


@pytest.mark.slow
def test_mpd_plan_on_the_smoke_config_runs_in_under_a_minute(tiny_trained, tmp_path):
    from cli import app

    args = ["plan", "-c", "smoke", "--run-dir", str(tiny_trained), *[a for s in TINY for a in ("--set", s)],
            "--goals", "1", "--candidates", "8", "--iterations", "2", "--elites", "3", "--out", str(tmp_path)]
    start = time.perf_counter()
    result = CliRunner().invoke(app, args)
    seconds = time.perf_counter() - start
    assert result.exit_code == 0, result.output
    assert seconds < 60
    record = json.loads((tmp_path / "plan_test.json").read_text())
    assert len(record["goals"]) == 3 and record["success_threshold_m"] == 0.02
    assert set(record["methods"]) == {"replay", "random", "sim", "gnn", "meshpriordit", "ddpm"}
    for goal in record["goals"]:
        assert all(score["grasp_error"] == 0.0 for score in goal["methods"].values())
        assert goal["methods"]["replay"]["final_distance"] == 0.0
        assert goal["methods"]["gnn"]["prediction_error"] > 0
    table = (tmp_path / "plan_test.md").read_text()
    assert "### diagonal-fold" in table and "CEM + sim (oracle)" in table and "below 20 mm" in table


def test_mpd_plan_names_a_bad_model_in_one_line(tiny_trained, tmp_path):
    from cli import app

    result = CliRunner().invoke(app, ["plan", "-c", "smoke", "--run-dir", str(tiny_trained),
                                      *[a for s in TINY for a in ("--set", s)], "--model", "oracle"])
    assert result.exit_code == 2
    assert result.output.count("error:") == 1 and "unknown dynamics 'oracle'" in result.output


def test_mpd_plan_with_a_folder_of_exported_checkpoints_plans_towards_fresh_episodes(tiny_trained, tmp_path):
    import shutil

    from cli import app

    folder = tmp_path / "checkpoints"  # the published layout: <kind>.pt
    folder.mkdir()
    shutil.copy(tiny_trained / "checkpoints" / "prior" / "last.pt", folder / "prior.pt")
    args = ["plan", "-c", "smoke", *[a for s in TINY for a in ("--set", s)], "--checkpoints", str(folder),
            "--goals", "1", "--candidates", "4", "--iterations", "1", "--elites", "2", "--out", str(tmp_path / "o")]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    record = json.loads((tmp_path / "o" / "plan_heldout.json").read_text())
    assert set(record["methods"]) == {"replay", "random", "sim", "gnn"}
    assert all(g["episode_id"] >= 9 for g in record["goals"])  # past the tiny config's 9-episode dataset
    assert all(g["methods"]["replay"]["final_distance"] == 0.0 for g in record["goals"])
