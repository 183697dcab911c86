"""Predictors on tiny real models: oracle scores zero, grasp constraints, gamma = 0 is the prior, no GT leakage."""

from dataclasses import replace

import pytest
import torch

from clothsim.template import grid_template
from dataset.windows import K_HIST
from models.ddpm import DDPMConfig, DiTDDPM, _uniclothdiff_backbone
from models.decoder import integrate_displacements, prior_positions
from models.graph import MeshGraph
from models.mesh_prior import MESH_PRIOR_SIZES, MeshPriorGNN
from models.residual_dit import RESIDUAL_DIT_SIZES, ResidualDiT
from pipeline.evaluate import score_predictor
from pipeline.predictors import DDPMPredictor, MeshPriorDiTPredictor, OraclePredictor, build_predictor
from pipeline.rollout import rollout_episodes

TASKS = ("a", "b", "c")


@pytest.fixture(scope="module")
def graph():
    return MeshGraph.from_template(grid_template(5, 5, spacing=0.02))


@pytest.fixture(scope="module")
def models(graph):
    torch.manual_seed(0)
    prior = MeshPriorGNN(MESH_PRIOR_SIZES["tiny"], graph).eval()
    dit_cfg = replace(RESIDUAL_DIT_SIZES["XS"], sampler_acceleration="none")
    dit = ResidualDiT(dit_cfg, graph).eval()
    # Zero-initialised DiT heads give a zero residual; perturb so the residual path is exercised.
    with torch.no_grad():
        for p in dit.parameters():
            p.add_(0.05 * torch.randn_like(p))
    ddpm = DiTDDPM(DDPMConfig(backbone=_uniclothdiff_backbone("XS"), sample_steps=4), graph).eval()
    return prior, dit, ddpm


def make_episodes(graph, E=3, T=K_HIST + 10, seed=1):
    g = torch.Generator().manual_seed(seed)
    rest = graph.rest_positions
    steps = 0.003 * torch.randn(E, T - 1, 1, 3, generator=g)
    positions = rest + torch.cat([torch.zeros(E, 1, 1, 3), torch.cumsum(steps, 1)], 1).expand(E, T, rest.shape[0], 3)
    positions = positions + 1e-3 * torch.randn(E, T, rest.shape[0], 3, generator=g)
    mask = torch.zeros(E, rest.shape[0], dtype=torch.bool)
    mask[:, 0] = True
    actions = positions[:, 1:, 0] - positions[:, :-1, 0]
    return {"positions": positions.contiguous(), "actions": actions.contiguous(), "grasp_mask": mask,
            "task": torch.tensor([0, 1, 2])[:E], "episode": torch.tensor([10, 4, 7])[:E]}


def test_oracle_scores_exactly_zero(graph):
    episodes = make_episodes(graph)
    out = score_predictor(OraclePredictor(episodes), episodes, graph.mesh_edges, graph.rest_lengths, 10, (5, 10),
                          TASKS, batch_size=2)
    assert out["overall"]["global_mse"] == {"5": 0.0, "10": 0.0}
    assert out["overall"]["edge_mse"] == {"5": 0.0, "10": 0.0}
    assert set(out["per_task"]) == set(TASKS)


def test_gnn_is_the_prior_and_grasped_vertices_follow_the_command(graph, models):
    prior, _, _ = models
    episodes = make_episodes(graph)
    gnn = MeshPriorDiTPredictor(prior, None, graph, 0.0, 0.0)
    batch = {"hist": episodes["positions"][:, :K_HIST], "actions": episodes["actions"][:, K_HIST - 1 : K_HIST + 4],
             "grasp_mask": episodes["grasp_mask"], "task": episodes["task"], "episode": episodes["episode"],
             "start": torch.zeros(3, dtype=torch.long)}
    with torch.no_grad():
        out = gnn.predict(batch)
        expected = prior_positions(batch["hist"][:, -1], prior.rollout(batch["hist"], batch["actions"],
                                                                         batch["grasp_mask"]),
                                   batch["actions"], batch["grasp_mask"])
    torch.testing.assert_close(out, expected, rtol=0, atol=0)
    # Grasped vertex 0 follows q_t + cumulative actions, which is the ground truth here.
    torch.testing.assert_close(out[:, :, 0], episodes["positions"][:, K_HIST : K_HIST + 5, 0], rtol=0, atol=1e-6)


def test_meshpriordit_gamma_zero_equals_gnn_for_any_lambda_and_gamma_changes_it(graph, models):
    prior, dit, _ = models
    episodes = make_episodes(graph)
    gnn, _ = rollout_episodes(MeshPriorDiTPredictor(prior, None, graph, 0.0, 0.0), episodes, 10)
    smoothed_zero, _ = rollout_episodes(MeshPriorDiTPredictor(prior, dit, graph, 0.0, 0.6), episodes, 10)
    torch.testing.assert_close(smoothed_zero, gnn, rtol=0, atol=0)
    torch.manual_seed(0)
    full, target = rollout_episodes(MeshPriorDiTPredictor(prior, dit, graph, 1.0, 0.0, residual_steps=2), episodes, 10)
    assert (full - gnn).abs().max() > 1e-6
    torch.testing.assert_close(full[:, :, 0], target[:, :, 0], rtol=0, atol=1e-6)


def test_meshpriordit_sees_no_ground_truth_past_the_first_window(graph, models):
    prior, dit, _ = models
    episodes = make_episodes(graph)
    predictor = MeshPriorDiTPredictor(prior, dit, graph, 0.5, 0.8, residual_steps=2)
    torch.manual_seed(3)
    pred, _ = rollout_episodes(predictor, episodes, 10)
    corrupted = dict(episodes, positions=episodes["positions"].clone())
    corrupted["positions"][:, K_HIST:] = torch.randn_like(corrupted["positions"][:, K_HIST:])
    torch.manual_seed(3)
    pred_corrupted, _ = rollout_episodes(predictor, corrupted, 10)
    torch.testing.assert_close(pred_corrupted, pred, rtol=0, atol=0)


def test_ddpm_predictor_integrates_and_pins_grasped_vertices(graph, models):
    _, _, ddpm = models
    episodes = make_episodes(graph)
    torch.manual_seed(0)
    pred, target = rollout_episodes(DDPMPredictor(ddpm, steps=4), episodes, 5)
    torch.manual_seed(0)
    batch = {"hist": episodes["positions"][:, :K_HIST], "actions": episodes["actions"][:, K_HIST - 1 : K_HIST + 4],
             "grasp_mask": episodes["grasp_mask"], "task": episodes["task"], "episode": episodes["episode"],
             "start": torch.zeros(3, dtype=torch.long)}
    with torch.no_grad():
        disp = ddpm.sample(batch, steps=4)
    expected = integrate_displacements(batch["hist"][:, -1], disp)
    torch.testing.assert_close(pred[:, :, 1:], expected[:, :, 1:], rtol=0, atol=1e-7)
    torch.testing.assert_close(pred[:, :, 0], target[:, :, 0], rtol=0, atol=1e-6)


def test_bad_predictor_requests_raise(graph, models):
    prior, _, _ = models
    with pytest.raises(ValueError, match="needs a trained Residual DiT"):
        MeshPriorDiTPredictor(prior, None, graph, 0.5, 0.8)
    with pytest.raises(ValueError, match="unknown model"):
        build_predictor("transformer", None, graph)
    with pytest.raises(ValueError, match="gamma and lambda"):
        build_predictor("meshpriordit", object(), graph)
    with pytest.raises(ValueError, match="oracle was asked"):
        episodes = make_episodes(graph)
        OraclePredictor(episodes).predict({"episode": torch.tensor([99]), "start": torch.tensor([0])})


def test_hold_still_and_constant_velocity_baselines(graph):
    """Hold-still keeps free vertices at q_t; Constant-velocity continues q_t - q_{t-1}; both follow the command at
    grasped vertices; over an autoregressive rollout each is exact on motion of its own kind."""
    episodes = make_episodes(graph)
    pos, mask, actions = episodes["positions"], episodes["grasp_mask"], episodes["actions"]
    batch = {"hist": pos[:, :K_HIST], "actions": actions[:, K_HIST - 1:K_HIST + 4], "grasp_mask": mask,
             "task": episodes["task"], "episode": episodes["episode"], "start": torch.zeros(3, dtype=torch.long)}
    q_t, v = pos[:, K_HIST - 1], pos[:, K_HIST - 1] - pos[:, K_HIST - 2]
    commanded = q_t[:, None, 0] + torch.cumsum(batch["actions"], 1)                      # (B, H, 3)
    for name, gain in (("hold", 0.0), ("cv", 1.0)):
        out = build_predictor(name, None, graph).predict(batch)                         # (B, H, N, 3)
        assert out.shape == (3, 5, graph.num_vertices, 3)
        torch.testing.assert_close(out[:, :, 0], commanded)                            # grasped on the command
        for h in range(5):
            torch.testing.assert_close(out[:, h, 1:], q_t[:, 1:] + gain * (h + 1) * v[:, 1:])
    # A cloth in uniform motion (every free vertex at one constant velocity) is predicted exactly by cv over a
    # multi-window rollout, and a cloth at rest exactly by hold: the history of later windows is the prediction.
    T = K_HIST + 10
    drift = torch.tensor([0.002, -0.001, 0.0005])
    moving = graph.rest_positions + torch.arange(T)[None, :, None, None] * drift             # (1, T, N, 3)
    still = graph.rest_positions.expand(1, T, -1, -1)
    for name, positions in (("cv", moving), ("hold", still)):
        eps = {"positions": positions.contiguous(), "actions": (positions[:, 1:, 0] - positions[:, :-1, 0]).contiguous(),
               "grasp_mask": mask[:1], "task": torch.tensor([0]), "episode": torch.tensor([3])}
        pred, target = rollout_episodes(build_predictor(name, None, graph), eps, 10)
        torch.testing.assert_close(pred, target, atol=1e-6, rtol=0)
    # and neither is exact on the other's motion
    eps = {"positions": moving.contiguous(), "actions": (moving[:, 1:, 0] - moving[:, :-1, 0]).contiguous(),
           "grasp_mask": mask[:1], "task": torch.tensor([0]), "episode": torch.tensor([3])}
    pred, target = rollout_episodes(build_predictor("hold", None, graph), eps, 10)
    assert (pred - target).abs().max() > 1e-3
