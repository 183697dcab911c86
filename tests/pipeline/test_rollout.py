"""Autoregressive rollout: window stitching, no ground truth past the first window, horizon checks."""

import numpy as np
import pytest
import torch

from dataset.windows import H_FUTURE, K_HIST
from pipeline.rollout import check_horizon, rollout_episodes, select_episodes


class DampedExtrapolation:
    """A deterministic stand-in model: damped constant velocity, grasped vertices on the commanded path."""

    def __init__(self):
        self.batches = []
        self.outputs = []

    def predict(self, batch):
        self.batches.append({k: v.clone() for k, v in batch.items()})
        q_prev, q = batch["hist"][:, -2], batch["hist"][:, -1]
        mask = batch["grasp_mask"][:, :, None]
        out = []
        for h in range(H_FUTURE):
            free = q + 0.9 * (q - q_prev) - torch.tensor([0.0, 1e-3, 0.0])
            q_next = torch.where(mask, q + batch["actions"][:, h, None, :], free)
            q_prev, q = q, q_next
            out.append(q)
        out = torch.stack(out, dim=1)
        self.outputs.append(out.clone())
        return out


def make_episodes(E=4, T=3 + 15, N=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    positions = torch.cumsum(0.01 * torch.randn(E, T, N, 3, generator=g), dim=1)
    actions = positions[:, 1:, 0] - positions[:, :-1, 0]  # vertex 0 is grasped
    mask = torch.zeros(E, N, dtype=torch.bool)
    mask[:, 0] = True
    return {"positions": positions, "actions": actions, "grasp_mask": mask,
            "task": torch.arange(E) % 3, "episode": torch.arange(E) * 7 + 1}


def test_window_stitching_history_is_last_k_predictions():
    episodes = make_episodes()
    model = DampedExtrapolation()
    pred, target = rollout_episodes(model, episodes, horizon=15)
    assert pred.shape == target.shape == (4, 15, 6, 3)
    assert len(model.batches) == 3
    torch.testing.assert_close(model.batches[0]["hist"], episodes["positions"][:, :K_HIST], rtol=0, atol=0)
    for w in range(1, 3):
        torch.testing.assert_close(model.batches[w]["hist"], model.outputs[w - 1][:, -K_HIST:], rtol=0, atol=0)
        t = K_HIST - 1 + w * H_FUTURE
        torch.testing.assert_close(model.batches[w]["actions"], episodes["actions"][:, t : t + H_FUTURE])
        assert (model.batches[w]["start"] == t - K_HIST + 1).all()
    torch.testing.assert_close(pred, torch.cat(model.outputs, dim=1), rtol=0, atol=0)
    torch.testing.assert_close(target, episodes["positions"][:, K_HIST:])


def test_no_ground_truth_leaks_past_the_observed_frames():
    episodes = make_episodes()
    pred, _ = rollout_episodes(DampedExtrapolation(), episodes, horizon=15)
    corrupted = dict(episodes)
    corrupted["positions"] = episodes["positions"].clone()
    corrupted["positions"][:, K_HIST:] += 100.0 * torch.randn_like(corrupted["positions"][:, K_HIST:])
    pred_corrupted, target_corrupted = rollout_episodes(DampedExtrapolation(), corrupted, horizon=15)
    torch.testing.assert_close(pred_corrupted, pred, rtol=0, atol=0)
    assert not torch.allclose(target_corrupted, corrupted["positions"][:, K_HIST:] * 0)
    # ...while the observed frames do matter (the check above could fail).
    moved = dict(episodes)
    moved["positions"] = episodes["positions"].clone()
    moved["positions"][:, K_HIST - 1] += 0.01
    assert not torch.allclose(rollout_episodes(DampedExtrapolation(), moved, horizon=15)[0], pred)


def test_start_frame_and_row_subset():
    episodes = make_episodes(T=3 + 15 + 2)
    pred, target = rollout_episodes(DampedExtrapolation(), episodes, horizon=15, start_frame=2, rows=slice(1, 3))
    assert pred.shape == (2, 15, 6, 3)
    torch.testing.assert_close(target, episodes["positions"][1:3, 2 + K_HIST :])


def _real_predictor(name: str, num_vertices: int):
    """The predictors `mpd evaluate` rolls out (an untrained mesh prior for GNN-Only), on a 5 x 4 cloth."""
    from clothsim.template import grid_template
    from models.graph import MeshGraph
    from models.mesh_prior import MeshPriorGNN
    from pipeline.config import load_config
    from pipeline.predictors import KinematicPredictor, MeshPriorDiTPredictor

    graph = MeshGraph.from_template(grid_template(5, 4, 0.02), "cpu")
    assert graph.num_vertices == num_vertices
    if name == "gnn":
        torch.manual_seed(0)
        return MeshPriorDiTPredictor(MeshPriorGNN(load_config("smoke").prior, graph).eval(), None, graph, 0.0, 0.0)
    return KinematicPredictor(0.0 if name == "hold" else 1.0)


@pytest.mark.parametrize("name", ["gnn", "hold", "constant-velocity"])
def test_grasped_vertices_follow_the_commanded_path_across_windows(name):
    # The real predictors, stitched over three windows: each window's actions must be the episode's own at that
    # window (a shifted or stale action would put the grasped vertex off the ground-truth path from window 2 on).
    episodes = make_episodes(N=20)
    with torch.no_grad():
        pred, target = rollout_episodes(_real_predictor(name, 20), episodes, horizon=15)
    torch.testing.assert_close(pred[:, :, 0], target[:, :, 0], rtol=0, atol=1e-5)
    assert not torch.allclose(pred[:, :, 1:], target[:, :, 1:], atol=1e-3)  # free vertices are predicted, not copied


def test_bad_horizons_raise():
    with pytest.raises(ValueError, match="multiple of H=5"):
        check_horizon(7, 0, 38)
    with pytest.raises(ValueError, match="needs 43 frames"):
        check_horizon(40, 0, 38)
    assert check_horizon(35, 0, 38) == 7
    with pytest.raises(ValueError, match="returned"):
        class Wrong:
            def predict(self, batch):
                return batch["hist"]
        rollout_episodes(Wrong(), make_episodes(), horizon=5)


def test_select_episodes_is_task_balanced():
    tasks = np.array([0, 0, 0, 0, 1, 1, 2, 2, 2])
    rows = select_episodes(tasks, 6)
    assert np.bincount(tasks[rows], minlength=3).tolist() == [2, 2, 2]
    assert select_episodes(tasks, 0).tolist() == list(range(9))
    assert np.bincount(tasks[select_episodes(tasks, 8)], minlength=3).tolist() == [3, 2, 3]
