"""Physics and contract tests of clothsim (small cloths / short episodes to stay fast on 2 cores)."""

import dataclasses

import numpy as np
import pytest
import warp as wp

from clothsim import (
    TASK_NAMES,
    SimConfig,
    Template,
    grid_template,
    load_template,
    save_template,
    simulate,
    task_id,
)
from clothsim.solver import ClothSolver
from clothsim.validity import closest_colliding_distance, colliding_pairs, edge_strain

SMALL = grid_template(12, 12)
COARSE = grid_template(20, 20, 0.0125)
SHORT = SimConfig(episode_frames=10)


@pytest.fixture(scope="module")
def episodes():
    return simulate([0, 1, 2], seed=3, template=SMALL, config=SHORT)


def _run_free(template, config, positions, frames):
    solver = ClothSolver(template, config, 1)
    solver.reset(positions[None], np.zeros((1, template.num_vertices), bool))
    solver.set_action(wp.zeros(1, dtype=wp.vec3))
    out = [solver.positions()[0]]
    for _ in range(frames):
        solver.step()
        out.append(solver.positions()[0])
    return np.stack(out)


def test_grasped_vertices_follow_actions_exactly(episodes):
    for b in range(len(episodes)):
        m = episodes.grasp_mask[b]
        assert 2 <= m.sum() < SMALL.num_vertices // 4  # a pinch, not one particle
        q = episodes.positions[b]
        np.testing.assert_array_equal(q[1:, m], q[:-1, m] + episodes.actions[b][:, None, :])


def test_same_episode_alone_and_in_batch_bitwise():
    cfg = SimConfig(episode_frames=6)
    batch = simulate(list(range(8)), seed=11, template=SMALL, config=cfg)
    alone = simulate([5], seed=11, template=SMALL, config=cfg)
    np.testing.assert_array_equal(batch.positions[5], alone.positions[0])
    np.testing.assert_array_equal(batch.actions[5], alone.actions[0])
    assert not np.array_equal(batch.positions[2], batch.positions[5])  # episodes do differ


def test_flat_cloth_at_rest_stays_put():
    q = _run_free(SMALL, SimConfig(), SMALL.rest_positions.copy(), 5)
    assert np.abs(q[-1] - q[0]).max() < 1e-6
    assert q[..., 1].min() >= 0.0


def test_free_fall_matches_gravity():
    cfg = SimConfig(air_drag=0.0)
    start = SMALL.rest_positions.copy()
    start[:, 1] += 1.0
    q = _run_free(SMALL, cfg, start, 4)
    t = np.arange(5) * cfg.frame_dt
    drop = 1.0 - q[:, :, 1].mean(1)
    # Symplectic Euler over substeps: drop_n = g dt^2 n (n + 1) / 2, within dt / t of g t^2 / 2.
    np.testing.assert_allclose(drop[1:], 0.5 * cfg.gravity * t[1:] ** 2, rtol=1.5 * cfg.substep_dt / t[1])
    assert np.abs(q[-1, :, [0, 2]] - start[:, [0, 2]].T).max() < 1e-5  # no sideways drift


def test_kinetic_energy_decays_after_gripper_stops():
    cfg = SimConfig(episode_frames=30)
    ep = simulate([2], seed=0, template=SMALL, config=cfg, tasks=[2])
    q = ep.positions[0]
    moving = np.abs(ep.actions[0]).sum(1) > 0
    stop = int(np.flatnonzero(moving)[-1]) + 1
    ke = (np.diff(q, axis=0) ** 2).sum((1, 2))
    assert ke[stop + 1:].size >= 3 and ke[-1] < 0.5 * ke[stop]


def test_ground_not_penetrated_and_finite(episodes):
    assert np.isfinite(episodes.positions).all()
    assert episodes.positions[..., 1].min() >= -SHORT.max_penetration


@pytest.fixture(scope="module")
def full_episodes():
    """All three tasks, full 38-frame episodes, at default physics on a 20 x 20 cloth of the default 0.25 m size."""
    return simulate([0, 1, 2], seed=3, template=COARSE, config=SimConfig())


def test_edge_strain_bounded_on_all_tasks(full_episodes):
    # Measured at the defaults (seed 3): every edge of every frame within the settle's band (<= 0.0995), 99th
    # percentile 8.6 %, median 0.3 % (before the settle iterations: worst edge 0.116 / 0.100 / 0.102).
    strain = edge_strain(full_episodes.positions, COARSE)  # (B, T, E)
    assert full_episodes.valid.all(), full_episodes.reject_reason
    assert np.quantile(strain, 0.99) < 0.095
    assert np.median(strain) < 0.01
    assert strain.max() < 0.10


def test_settle_iterations_move_positions_only():
    # The settle iterations end a control step after its last substep has set the velocities: they move positions
    # (here a crumpled cloth's, pressed together and stretched) into the strain band and out of contact, and leave
    # the velocities as the substeps made them.
    runs = {}
    for name, iterations in (("settle", 200), ("none", 0)):  # a crumpled cloth takes more than the default 40
        cfg = SimConfig(substeps=4, settle_iterations=iterations, max_contact_candidates=128)
        solver, _ = _crumpled_solver(1, cfg)
        solver.set_action(wp.zeros(1, dtype=wp.vec3))
        solver.step()
        runs[name] = solver.positions()[0], solver.v.numpy().copy()
    np.testing.assert_array_equal(runs["settle"][1], runs["none"][1])
    strain = {name: edge_strain(q[None, None], SMALL).max() for name, (q, _) in runs.items()}
    assert strain["none"] > 0.15 and strain["settle"] < 0.10, strain
    cfg = SimConfig()
    closest = {name: closest_colliding_distance(q[None], SMALL, cfg) for name, (q, _) in runs.items()}
    assert closest["settle"] > closest["none"], closest


def test_self_collision_keeps_layers_apart(full_episodes):
    cfg = SimConfig()
    for q in full_episodes.positions:
        # One Jacobi contact pass per substep resolves most, not all, of an approach; the settle iterations at the
        # end of each control step separate the rest: measured 1.00 / 1.00 / 1.00 collision distances (seed 3).
        assert closest_colliding_distance(q, COARSE, cfg) > 0.95 * cfg.collision_distance


@pytest.fixture(scope="module")
def default_episodes():
    """Issue #2's setting: all three tasks, full episodes, the default 40 x 40 cloth and default physics."""
    return simulate([0, 1, 2], seed=3, template=grid_template(), config=SimConfig())


def test_default_cloth_episodes_valid_and_bounded(default_episodes):
    # Measured (seed 3, tasks 0/1/2, with the settle iterations): worst edge <= 0.0995 in all three (0.127 / 0.101 /
    # 0.199 without them; 0.31 / 0.33 / 0.42 without any strain limiting), median under 1 %; non-neighbouring
    # particles no closer than 1.00 / 1.00 / 0.91 collision distances.
    strain = edge_strain(default_episodes.positions, grid_template())
    assert default_episodes.valid.all(), default_episodes.reject_reason
    assert np.median(strain) < 0.01
    assert strain.max() < SimConfig().max_strain
    cfg = SimConfig()
    for q in default_episodes.positions:
        assert closest_colliding_distance(q, grid_template(), cfg) > 0.5 * cfg.collision_distance


def test_issue_2_max_edge_strain_under_10_percent(default_episodes):
    # The settle iterations end every control step with all edges inside a band 1 % within 10 % (0.099, give or take 0.0005).
    strain = edge_strain(default_episodes.positions, grid_template())  # (B, T, E)
    assert strain.max(axis=(1, 2)).max() < 0.10


def test_issue_2_collision_distance_on_default_cloth(default_episodes):
    # The default episodes: 1.00 / 1.00 / 0.91 collision distances; over 63 episodes (seeds 3, 5, 100-104, 106-112,
    # 200-206; results/sim-quality*.md) all >= 0.78 (see clothsim/solver.py).
    cfg = SimConfig()
    closest = [closest_colliding_distance(q, grid_template(), cfg) / cfg.collision_distance for q in default_episodes.positions]
    assert min(closest) > 0.9, closest
    # A folded layer resting on the one below (on the floor) keeps the full distance: a push against a particle lying
    # on the ground goes whole to the one above (half of it was lost to the ground clamp: 0.73).
    assert min(closest[:2]) > 0.95, closest


def test_template_grid_and_roundtrips(tmp_path):
    t = grid_template(5, 4, 0.01)
    assert t.num_vertices == 20 and t.faces.shape == (24, 3)
    assert np.all(t.edges[:, 0] < t.edges[:, 1])
    np.testing.assert_allclose(t.rest_lengths.min(), 0.01, rtol=1e-6)
    for suffix in (".obj", ".ply"):
        path = save_template(t, tmp_path / f"cloth{suffix}")
        back = load_template(path)
        np.testing.assert_allclose(back.rest_positions, t.rest_positions, atol=1e-7)
        np.testing.assert_array_equal(back.faces, t.faces)
        np.testing.assert_array_equal(back.edges, t.edges)
    np.testing.assert_allclose(load_template(tmp_path / "cloth.obj").uv, t.uv - t.uv.min(0), atol=1e-6)
    again = Template.from_npz(t.to_npz(tmp_path / "t.npz"))
    assert again.template_hash() == t.template_hash() != grid_template(5, 5, 0.01).template_hash()


def test_task_names():
    assert TASK_NAMES == ("corner-to-side-fold", "diagonal-fold", "vertical-lift")
    assert [task_id(n) for n in TASK_NAMES] == [0, 1, 2]


@pytest.mark.parametrize("call, match", [
    (lambda: task_id("fold-everything"), "unknown task"),
    (lambda: simulate([0], 0, SMALL, SHORT, tasks=[7]), "unknown task"),
    (lambda: grid_template(40, 40, 0.0), "spacing must be positive"),
    (lambda: grid_template(1, 40), "at least 2 x 2"),
    (lambda: SimConfig(substeps=0).validate(), "substeps"),
    (lambda: SimConfig(episode_frames=1).validate(), "episode_frames"),
    (lambda: SimConfig(long_range_every=0).validate(), "long_range_every must be a positive integer"),
    (lambda: SimConfig(strain_limit_post_passes=-1).validate(), "strain_limit_post_passes must be an integer >= 0"),
    (lambda: SimConfig(settle_iterations=-1).validate(), "settle_iterations must be an integer >= 0"),
    (lambda: SimConfig(settle_omega=2.0).validate(), "settle_omega must be in \\(0, 2\\)"),
    (lambda: SimConfig(rebuild_when_moved=1).validate(), "rebuild_when_moved must be true or false"),
    (lambda: simulate([0], 0, SMALL, SHORT, device="cuda"), "does not exist"),
    (lambda: simulate([0], 0, SMALL, SHORT, device="tpu"), "unknown device"),
    (lambda: simulate([], 0, SMALL, SHORT), "non-empty"),
    (lambda: Template(np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 3)), np.zeros((0, 2))), "empty"),
    (lambda: Template(np.zeros((3, 3)), np.zeros((3, 2)), np.array([[0, 1, 2]]), np.array([[0, 1], [0, 2], [1, 2]])),
     "degenerate"),
])
def test_bad_input_raises_value_error(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_missing_mesh_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        load_template(tmp_path / "nope.obj")


def test_config_roundtrip():
    cfg = SimConfig(substeps=8)
    assert SimConfig.from_dict(dataclasses.asdict(cfg)) == cfg


def _run_plans(plans, cfg: SimConfig, serial: bool, spread_grid: bool = False, episode_grids: bool = True,
               batch_grid: str = "hash"):
    """Step a ClothSolver through the planned episodes with the chosen schedule -> (B, T-1, N, 3) positions."""
    solver = ClothSolver(SMALL, cfg, len(plans), spread_grid=spread_grid, episode_grids=episode_grids,
                         batch_grid=batch_grid)
    solver.serial = serial
    return _step_plans(solver, plans, cfg)


def _step_plans(solver: ClothSolver, plans, cfg: SimConfig) -> np.ndarray:
    """Reset `solver` to the planned episodes and step it through their actions -> (B, T-1, N, 3) positions."""
    solver.reset(np.stack([p.initial_positions for p in plans]), np.stack([p.grasp_mask for p in plans]))
    actions = np.stack([p.actions for p in plans])  # (B, T-1, 3)
    frames = []
    for t in range(cfg.num_actions):
        solver.set_action(wp.array(actions[:, t], dtype=wp.vec3))
        solver.step()
        frames.append(solver.positions())
    return np.stack(frames, axis=1)


def test_serial_cpu_schedule_equals_parallel_schedule():
    # The CPU runs each control step as one serial launch (per-episode grids); CUDA uses the per-colour parallel
    # launches (with one grouped hash grid). All visit the same constraints in the same order and find the same
    # contacts, so on the CPU they agree bit for bit (this also runs CUDA's kernels).
    from clothsim.tasks import plan_episode

    cfg = SimConfig(episode_frames=5)

    plans = [plan_episode(SMALL, cfg, 4, i, i % 3) for i in range(3)]
    runs = [_run_plans(plans, cfg, serial=serial, episode_grids=grids)
            for serial, grids in ((True, True), (False, True), (False, False))]
    assert np.abs(runs[0][:, -1] - runs[0][:, 0]).max() > 1e-3  # the cloth moved
    np.testing.assert_array_equal(runs[0], runs[1])
    np.testing.assert_array_equal(runs[0], runs[2])
    with pytest.raises(ValueError, match="episode_grids=False needs the parallel schedule"):
        _run_plans(plans, cfg, serial=True, episode_grids=False)


def test_rebuild_when_moved_finds_every_contact_with_fewer_rebuilds():
    # Candidate lists rebuilt only once an episode's displacements since the last rebuild span the skin hold every
    # pair within collision distance, so the contacts (sorted lists) and the trajectories are those of lists rebuilt
    # before every contact pass, bit for bit, at a fraction of their rebuilds.
    from clothsim.tasks import plan_episode

    cfg = SimConfig(episode_frames=12)
    plans = [plan_episode(SMALL, cfg, 5, i, i % 3) for i in range(3)]
    counts = {}
    runs = {}
    for name, changes in (("moved", {}), ("every", dict(rebuild_when_moved=False, grid_rebuild_every=1)),
                          ("fixed", dict(rebuild_when_moved=False))):
        run_cfg = dataclasses.replace(cfg, **changes)
        solver = ClothSolver(SMALL, run_cfg, len(plans))
        runs[name], counts[name] = _step_plans(solver, plans, run_cfg), solver.rebuild_counts()
    for b in range(2):  # the folds bring their layers into contact
        assert closest_colliding_distance(runs["every"][b], SMALL, cfg) < 1.5 * cfg.collision_distance, b
    np.testing.assert_array_equal(runs["moved"], runs["every"])
    steps = cfg.num_actions
    assert counts["every"].tolist() == [steps * cfg.substeps] * 3
    assert counts["fixed"].tolist() == [steps * cfg.substeps // cfg.grid_rebuild_every] * 3
    # (a 7.5 cm cloth folded in 9 steps moves fast: here the fixed cadence's 110 would be too few)
    assert (counts["moved"] >= 1).all() and (counts["moved"] < counts["every"] // 3).all(), counts["moved"]


def test_tether_bound_skips_only_slack_particles():
    # kernels.tethers.tether_particle skips a particle nearer the pinch centre than its reach (tether_bounds, at
    # reset): every tether of it is then slack. The bound holds for any position of such a particle and any pinch
    # translation, it skips most of a flat cloth, and episodes run with it are those run without it (reach 0), bit
    # for bit.
    from clothsim.solver import grasp_table
    from clothsim.tasks import plan_episode

    cfg = SimConfig(episode_frames=8)
    plans = [plan_episode(SMALL, cfg, 6, i, i % 3) for i in range(3)]
    mask = np.stack([p.grasp_mask for p in plans])
    positions = np.stack([p.initial_positions for p in plans])
    solver = ClothSolver(SMALL, cfg, len(plans))
    solver.reset(positions, mask)
    table = grasp_table(mask)
    n = SMALL.num_vertices
    offset, reach = solver.pinch_offset.numpy(), solver.tether_reach.numpy().reshape(3, n)
    rng = np.random.default_rng(0)
    for b in range(3):
        held = table[b][table[b] >= 0] - b * n
        assert held.size > 1 and (reach[b, held] == 0).all()
        pinch = positions[b, held] + rng.normal(0, 0.05, 3)  # the pinch carried anywhere, rigidly
        centre = pinch[0] + offset[b]
        free = np.flatnonzero(reach[b] > 0)
        assert free.size > 0.5 * n  # a flat cloth: most particles are slack
        direction = rng.normal(size=(free.size, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        x = centre + direction * np.sqrt(reach[b, free])[:, None] * 0.999  # just inside the reach
        material = np.linalg.norm(SMALL.uv[free, None] - SMALL.uv[held][None], axis=2)
        assert (np.linalg.norm(x[:, None] - pinch[None], axis=2) < material).all()
    runs = []
    for skip in (True, False):
        solver = ClothSolver(SMALL, cfg, len(plans))
        reset = solver.reset

        def reset_without_skip(pos, grasp, reset=reset, solver=solver, skip=skip):
            reset(pos, grasp)
            if not skip:
                solver.tether_reach.zero_()
        solver.reset = reset_without_skip
        runs.append(_step_plans(solver, plans, cfg))
    np.testing.assert_array_equal(runs[0], runs[1])
    # nothing grasped: nothing skipped, no offset
    solver.reset(positions, np.zeros_like(mask))
    assert not solver.tether_reach.numpy().any() and not solver.pinch_offset.numpy().any()


def test_grid_layouts_find_the_same_contacts():
    # CUDA uses one grouped hash grid with every cloth shifted to its own region (solver.grid_cloth_offsets) so that
    # a big batch's cells are not shared by all cloths; the CPU a dense grid per episode. The contacts found must
    # not depend on the layout. Diagonal folds bring the layers into contact range.
    from clothsim.solver import grid_cloth_offsets
    from clothsim.tasks import plan_episode

    cfg = SimConfig()
    plans = [plan_episode(SMALL, cfg, 5, i, 1) for i in range(3)]
    offsets = grid_cloth_offsets(3, 0.01, (64, 64, 64))
    assert not offsets[0].any() and len({tuple(o) for o in offsets}) == 3
    runs = [_run_plans(plans, cfg, serial=False, spread_grid=spread, episode_grids=False)  # CUDA's layout
            for spread in (False, True)]
    runs.append(_run_plans(plans, cfg, serial=False, episode_grids=True))  # the CPU's per-episode grids
    runs.append(_run_plans(plans, cfg, serial=False, episode_grids=False, batch_grid="counting"))
    for b in range(3):  # the self-collision is acting in every episode
        assert closest_colliding_distance(runs[0][b], SMALL, cfg) < 1.5 * cfg.collision_distance, b
    # Candidate lists are sorted, so the same contacts are summed in the same order: bit-identical.
    for run in runs[1:]:
        np.testing.assert_array_equal(run, runs[0])


def _crumpled_solver(batch: int, config: SimConfig, spread_grid: bool = False, episode_grids: bool = True,
                     batch_grid: str = "hash") -> tuple[ClothSolver, np.ndarray]:
    """A solver holding `batch` copies of SMALL crumpled at random (many non-neighbours within contact range)."""
    rng = np.random.default_rng(7)
    pos = np.stack([SMALL.rest_positions * np.float32(0.35) + rng.uniform(0, 0.004, (SMALL.num_vertices, 3))
                    for _ in range(batch)]).astype(np.float32)
    pos[..., 1] += 0.01
    mask = np.zeros((batch, SMALL.num_vertices), bool)
    mask[:, 0] = True
    solver = ClothSolver(SMALL, config, batch, spread_grid=spread_grid, episode_grids=episode_grids,
                         batch_grid=batch_grid)
    solver.reset(pos, mask)
    return solver, pos


@pytest.mark.parametrize("substeps, moved, rebuild_every", [(40, True, 4), (7, False, 3)])
def test_one_launch_control_step_equals_substep_launches(substeps, moved, rebuild_every):
    # The CPU launches a whole control step at once (kernels.serial.control_step_serial): its per-substep frac, rebuild
    # decisions, candidate rebuilds and substeps must give the parallel schedule's substep-by-substep launches (same
    # per-episode grids) exactly, odd substep counts included. A crumpled cloth whose candidate lists overflow:
    # self-contact is active from the first substep. (Overflowing lists keep the first K candidates each grid finds,
    # so the grouped hash grid is compared on its own: parallel launches against themselves after a reset.)
    cfg = SimConfig(substeps=substeps, rebuild_when_moved=moved, grid_rebuild_every=rebuild_every,
                    max_contact_candidates=24)
    runs = []
    for serial, grids in ((True, True), (False, True), (False, False), (False, False)):
        solver, pos = _crumpled_solver(2, cfg, episode_grids=grids)
        solver.serial = serial
        solver.set_action(wp.array([[0.0, 0.004, 0.002], [0.003, 0.001, -0.002]], dtype=wp.vec3))
        states = []
        for _ in range(3):
            solver.step()
            states.append([solver.positions(), solver.v.numpy().copy(), solver.candidates.numpy().copy(),
                           solver.candidate_count.numpy().copy(), solver.contact_overflow(),
                           solver.rebuild_counts()])
        if serial:
            assert list(solver._launches) == ["control_step"]  # the whole control step in one launch
        runs.append(states)
    assert runs[0][0][3].sum() > 2 * SMALL.num_vertices and runs[0][-1][4].tolist() == [True, True]
    assert np.abs(runs[0][-1][0] - pos).max() > 1e-3  # the cloth moved
    assert 1 <= runs[0][-1][5].min() < 3 * substeps
    for serial_run, parallel_run in ((runs[0], runs[1]), (runs[2], runs[3])):
        for serial_state, parallel_state in zip(serial_run, parallel_run, strict=True):
            for a, b in zip(serial_state, parallel_state, strict=True):
                np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("episode_grids, spread, dims, batch_grid", [
    (True, False, None, "hash"), (False, False, None, "hash"), (False, True, None, "hash"), (False, True, 3, "hash"),
    (False, True, 256, "hash"), (False, False, None, "counting"), (False, False, 16, "counting")])
def test_contact_candidates_are_the_particles_in_range(episode_grids, spread, dims, batch_grid, monkeypatch):
    # The Verlet list built at each grid rebuild must hold exactly the free particle's non-neighbours of its own
    # episode within collision distance + skin: what the substeps between rebuilds test. Per-episode grids (CPU),
    # one hash grid over the batch with every cloth in the same cells (each query walks past the other episodes'
    # points), and with every cloth shifted to its own cells (CUDA), in the CPU's 64^3 table, in a 3^3 one (every
    # cell shared by all cloths, each cloth wrapped onto itself: the smallest table a 3 x 3 x 3 query may use) and in
    # the 256^3 one of CUDA's large batches (solver.hash_grid_dims); the counting grid (each pair tested once from
    # one end), in its own table and in one of 16 slots per episode (every slot shared by many cells).
    import clothsim.solver

    if dims is not None and batch_grid == "hash":
        monkeypatch.setattr(clothsim.solver, "hash_grid_dims", lambda batch, cuda: dims)
    cfg = SimConfig(max_contact_candidates=256, substeps=1, settle_iterations=0)
    batch = 3
    solver, _ = _crumpled_solver(batch, cfg, spread_grid=spread, episode_grids=episode_grids, batch_grid=batch_grid)
    assert solver.episode_grids == episode_grids
    if dims is not None and batch_grid == "hash":
        assert solver.grid_cells == dims**3
    if dims is not None and batch_grid == "counting":
        assert solver.episode_slots >= SMALL.num_vertices and solver.slot_mask == solver.episode_slots - 1
        solver.slot_mask = dims - 1  # each episode's slots past its 16th stay empty
    solver.step()  # one substep: the only rebuild is before its contact pass, from the positions kept in x_ref
    assert solver.rebuild_counts().tolist() == [1] * batch
    pos = solver.x_ref.numpy().reshape(batch, SMALL.num_vertices, 3)
    n, k = SMALL.num_vertices, cfg.max_contact_candidates
    count = solver.candidate_count.numpy()
    cand = solver.candidates.numpy().reshape(-1, k)
    far = colliding_pairs(SMALL, cfg)
    radius = cfg.collision_distance + cfg.collision_skin
    total = 0
    for b in range(batch):
        dist = np.linalg.norm(pos[b][:, None] - pos[b][None], axis=-1)
        for i in range(n):
            p = b * n + i
            expect = set() if i == 0 else set((np.flatnonzero(far[i] & (dist[i] < radius)) + b * n).tolist())
            assert set(cand[p, : count[p]].tolist()) == expect, (b, i)
            assert (np.diff(cand[p, : count[p]]) > 0).all(), (b, i)  # sorted, no particle twice
            total += len(expect)
    assert total > 10 * n * batch  # crumpled: the lists are far from empty
    assert not solver.contact_overflow().any()


def test_counting_grid_lists_at_capacity_do_not_overflow_through_shared_slots():
    # In the counting grid, cells hashed onto one slot share its block: a query visiting two such cells meets their
    # points twice. Only the points of the cell visited may count, or a pair is appended twice and a list holding
    # exactly K particles in range overflows (its episode rejected, though the hash grid keeps it). 16 slots per
    # episode: every slot shared by many cells.
    cfg = SimConfig(max_contact_candidates=256, substeps=1, settle_iterations=0)
    solver, _ = _crumpled_solver(1, cfg, episode_grids=False, batch_grid="hash")
    solver.step()
    longest = int(solver.candidate_count.numpy().max())  # the true longest list (the hash grid's, no overflow)
    assert longest > 8 and not solver.contact_overflow().any()
    expected = solver.candidates.numpy().reshape(-1, cfg.max_contact_candidates)[:, :longest].copy()
    expected_count = solver.candidate_count.numpy().copy()
    at_capacity = SimConfig(max_contact_candidates=longest, substeps=1, settle_iterations=0)
    solver, _ = _crumpled_solver(1, at_capacity, episode_grids=False, batch_grid="counting")
    solver.slot_mask = 15
    solver.step()
    assert not solver.contact_overflow().any()
    count = solver.candidate_count.numpy()
    np.testing.assert_array_equal(count, expected_count)
    cand = solver.candidates.numpy().reshape(-1, longest)
    for p in np.flatnonzero(count):
        np.testing.assert_array_equal(cand[p, : count[p]], expected[p, : count[p]])


def test_hash_grid_schedule_same_episode_alone_and_in_batch_bitwise(monkeypatch):
    # CUDA's schedule (parallel launches, one hash grid over the batch with every cloth shifted to its own cells):
    # an episode's trajectory does not depend on its batch or on the grid's table, a 3^3 one included (there every
    # cell holds every cloth's points, the query walking past the other episodes').
    import clothsim.solver
    from clothsim.tasks import plan_episode

    cfg = SimConfig(episode_frames=6)
    plans = [plan_episode(SMALL, cfg, 8, i, i % 3) for i in range(5)]
    batch = _run_plans(plans, cfg, serial=False, spread_grid=True, episode_grids=False)
    alone = _run_plans(plans[4:], cfg, serial=False, spread_grid=True, episode_grids=False)
    np.testing.assert_array_equal(batch[4:], alone)
    monkeypatch.setattr(clothsim.solver, "hash_grid_dims", lambda batch, cuda: 3)
    np.testing.assert_array_equal(_run_plans(plans, cfg, serial=False, spread_grid=True, episode_grids=False), batch)
    np.testing.assert_array_equal(_run_plans(plans, cfg, serial=True), batch)  # and the CPU's serial schedule
    assert np.abs(batch[:, -1] - batch[:, 0]).max() > 1e-3  # the cloths moved
    counted = [_run_plans(chosen, cfg, serial=False, episode_grids=False, batch_grid="counting")
               for chosen in (plans, plans[4:])]  # the counting grid: in the batch, alone
    np.testing.assert_array_equal(counted[0], batch)
    np.testing.assert_array_equal(counted[1], alone)


def test_contact_candidate_overflow_rejects_the_episode():
    solver, _ = _crumpled_solver(1, SimConfig(max_contact_candidates=2))
    solver.step()
    assert solver.contact_overflow().tolist() == [True]
    assert solver.candidate_count.numpy().max() == 2
    cfg = SimConfig(episode_frames=6, max_contact_candidates=1)
    batch = simulate([1], seed=0, template=SMALL, config=cfg)  # a diagonal fold brings layers together
    assert not batch.valid[0] and "max_contact_candidates" in batch.reject_reason[0]
    with pytest.raises(ValueError, match="max_contact_candidates"):
        SimConfig(max_contact_candidates=0).validate()


def test_threads_split_the_batch_without_changing_it():
    cfg = SimConfig(episode_frames=6)
    one = simulate([0, 1, 2], seed=2, template=SMALL, config=cfg)
    three = simulate([0, 1, 2], seed=2, template=SMALL, config=cfg, threads=3)
    np.testing.assert_array_equal(one.positions, three.positions)
    assert three.reject_reason == one.reject_reason and list(three.episode_id) == [0, 1, 2]
    with pytest.raises(ValueError, match="threads must be a positive integer"):
        simulate([0], seed=0, template=SMALL, config=cfg, threads=0)
    with pytest.raises(ValueError, match="CPU cores"):
        simulate([0], seed=0, template=SMALL, config=cfg, device="cuda", threads=2)


def test_unknown_batch_grid_is_refused():
    with pytest.raises(ValueError, match="batch_grid must be one of hash, counting, got 'dense'"):
        ClothSolver(SMALL, SimConfig(), 1, episode_grids=False, batch_grid="dense")


@pytest.mark.parametrize("batch_grid", ["counting", "hash"])
def test_a_control_step_launches_only_from_the_modules_loaded_for_its_capture(batch_grid, monkeypatch):
    # CUDA captures the parallel control step as a graph after loading CAPTURED_MODULES (not every imported Warp
    # module: beside Newton that meant compiling all of Newton). A kernel launched from another module would fail
    # the capture; the parallel schedule's launches on the CPU are the same launches.
    import clothsim.solver
    from clothsim.solver import CAPTURED_MODULES

    solver, _ = _crumpled_solver(2, SimConfig(), episode_grids=False, batch_grid=batch_grid)
    modules = set()
    launch = wp.launch

    def spy(kernel, *args, **kwargs):
        modules.add(kernel.module.name)
        return launch(kernel, *args, **kwargs)

    monkeypatch.setattr(clothsim.solver.wp, "launch", spy)
    solver.set_action(wp.array([[0.0, 0.004, 0.002], [0.003, 0.001, -0.002]], dtype=wp.vec3))
    solver.step()
    assert solver.rebuild_counts().min() >= 1  # the rebuild launches ran too
    assert modules and modules <= {m.__name__ for m in CAPTURED_MODULES}


def test_parallel_settle_leaves_an_episode_alone_once_at_rest():
    # The parallel schedule launches all settle iterations, but an episode whose iteration moved nothing is at rest
    # (the serial schedule stops there) and the later launches skip it: a cloth lying still is at rest after its
    # first iteration, a crumpled one keeps settling for longer. Bitwise equality with the serial schedule is
    # test_serial_cpu_schedule_equals_parallel_schedule's and test_one_launch_control_step_equals_substep_launches'.
    cfg = SimConfig(settle_iterations=3, settle_contact_iterations=3)
    crumpled, _ = _crumpled_solver(1, cfg, episode_grids=False)
    flat = ClothSolver(SMALL, cfg, 1, episode_grids=False)
    flat.reset(SMALL.rest_positions[None], np.zeros((1, SMALL.num_vertices), bool))
    for solver in (crumpled, flat):
        solver.set_action(wp.zeros(1, dtype=wp.vec3))
        solver.step()
    assert flat.settling.numpy().tolist() == [0]  # at rest: nothing moved
    assert crumpled.settling.numpy().tolist() == [1]  # still moving in its third iteration
