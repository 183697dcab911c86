"""Simulator benchmark: rates from a real (tiny) run, the traffic model's scaling, the verdict on the targets."""

import numpy as np
import pytest

from bench import sim
from bench.profile import sim_stages as stages
from clothsim import SimConfig, grid_template, simulate
from clothsim.bench import episode_solver, run_benchmark, step_episodes, traffic_per_control_step
from clothsim.simulate import episode_actions, reset_to_plans


def test_benchmark_reports_consistent_rates():
    config = SimConfig(substeps=4)
    r = run_benchmark("cpu", batch=2, steps=2, template=grid_template(6, 6), config=config, repeats=2)
    assert r["device"] == "cpu" and r["num_vertices"] == 36
    assert r["seconds_min"] <= r["seconds"] <= r["seconds_max"]
    assert r["env_steps_per_s"] == pytest.approx(2 * 2 / r["seconds"])
    assert r["particle_substeps_per_s"] == pytest.approx(r["env_steps_per_s"] * 4 * 36)
    assert 0 < r["rebuilds_per_step"] <= 4  # measured: at most one per substep
    assert r["memory_traffic_gb_per_s"] == pytest.approx(2 * r["bytes_per_control_step"]["total"] / r["seconds"] / 1e9)
    threaded = run_benchmark("cpu", batch=3, steps=2, template=grid_template(6, 6), config=config, threads=2)
    assert threaded["threads"] == 2 and threaded["env_steps_per_s"] == pytest.approx(3 * 2 / threaded["seconds"])
    with pytest.raises(ValueError, match="batch"):
        run_benchmark("cpu", batch=0, steps=1)
    with pytest.raises(ValueError, match="must not exceed the batch"):
        run_benchmark("cpu", batch=1, steps=1, threads=2)
    with pytest.raises(ValueError, match="device"):
        run_benchmark("tpu", batch=1, steps=1)
    with pytest.raises(ValueError, match="must not exceed an episode"):
        run_benchmark("cpu", batch=1, steps=config.num_actions + 1, template=grid_template(6, 6), config=config)


def test_benchmark_replays_the_episodes_that_simulate_runs():
    # The timed loop resets the episodes in place between repeats (the recorded launches, or the CUDA graph, stay
    # valid) and steps them through their own actions: the same trajectories as clothsim.simulate, bit for bit.
    template, config = grid_template(6, 6), SimConfig(substeps=4, episode_frames=6)
    expected = simulate([0, 1, 2], seed=0, template=template, config=config).positions[:, -1]
    solver, plans = episode_solver(template, config, [0, 1, 2], "cpu")
    actions = episode_actions(plans, solver.device)
    for _ in range(2):
        reset_to_plans(solver, plans)
        step_episodes(solver, actions, config.num_actions)
        assert solver._launches  # kept across the reset
        np.testing.assert_array_equal(solver.positions(), expected)
    # A grasp table of another width (a 6-vertex lift pinch after a 4-vertex corner) is replaced, not assigned.
    single, (corner,) = episode_solver(template, config, [0], "cpu")
    _, (lift,) = episode_solver(template, config, [2], "cpu")
    assert lift.grasp_mask.sum() != corner.grasp_mask.sum()
    for plan, episode in ((corner, 0), (lift, 2)):
        reset_to_plans(single, [plan])
        step_episodes(single, episode_actions([plan], single.device), config.num_actions)
        np.testing.assert_array_equal(single.positions()[0], expected[episode])


def test_traffic_model_scales_with_batch_substeps_and_sweeps():
    base = traffic_per_control_step(50, 100, 1, SimConfig(), grid_cells=0)
    double = traffic_per_control_step(50, 100, 2, SimConfig(), grid_cells=0)
    per_cloth = {k: double[k] - base[k] for k in base}
    # Everything but the template data shared by all cloths grows linearly with the batch.
    for name in ("predict_positions", "resolve_contacts", "hash_grid_build", "collect_candidates", "anchor_copy"):
        assert per_cloth[name] == base[name]
    # Per cloth and sweep each constraint reads and writes both endpoints (2 x 2 x 12 B) and reads two inverse masses;
    # the template's constraint data is read once for all cloths.
    sweeps = SimConfig().substeps * SimConfig().iterations
    assert per_cloth["solve_distance"] == sweeps * 100 * (4 * 12 + 2 * 4)
    assert base["solve_distance"] > per_cloth["solve_distance"]
    assert base["solve_max_distance"] == 0
    limited = traffic_per_control_step(50, 100, 1, SimConfig(), grid_cells=0, num_limit_pairs=100)
    assert limited["solve_max_distance"] > 0 and limited["total"] > base["total"]
    # The long-range limits are swept every `long_range_every` substeps, the mesh edges by every strain-limit pass.
    every = traffic_per_control_step(50, 100, 1, SimConfig(long_range_every=1), grid_cells=0, num_limit_pairs=100)
    other = traffic_per_control_step(50, 100, 1, SimConfig(long_range_every=2), grid_cells=0, num_limit_pairs=100)
    assert every["solve_max_distance"] == 2 * other["solve_max_distance"]
    assert base["limit_strain"] == 0
    edges = traffic_per_control_step(50, 100, 1, SimConfig(), grid_cells=0, num_edges=80)
    no_post = traffic_per_control_step(50, 100, 1, SimConfig(strain_limit_post_passes=0), grid_cells=0, num_edges=80)
    assert edges["limit_strain"] == 2 * no_post["limit_strain"] > 0  # 1 + 1 sweeps against 1
    fine = traffic_per_control_step(50, 100, 1, SimConfig(substeps=2 * SimConfig().substeps), grid_cells=0)
    assert fine["predict_positions"] == 2 * base["predict_positions"]
    # Clearing the hash-grid tables costs the same whatever the batch; with rebuild_when_moved the grid is built
    # before every contact pass, on the fixed cadence every grid_rebuild_every substeps.
    cleared = traffic_per_control_step(50, 100, 1, SimConfig(), grid_cells=1000)
    assert cleared["hash_grid_build"] - base["hash_grid_build"] == SimConfig().substeps * 2 * 1000 * 4
    fixed = SimConfig(rebuild_when_moved=False)
    cleared = traffic_per_control_step(50, 100, 1, fixed, grid_cells=1000)
    rebuilds = -(-fixed.substeps // fixed.grid_rebuild_every)
    assert cleared["hash_grid_build"] - traffic_per_control_step(50, 100, 1, fixed, grid_cells=0)["hash_grid_build"] \
        == rebuilds * 2 * 1000 * 4
    # Per-episode dense grids (the CPU) are sorted at an episode's own rebuilds only.
    dense = traffic_per_control_step(50, 100, 1, SimConfig(), grid_cells=1000, rebuilds=2.0, episode_grids=True)
    every = traffic_per_control_step(50, 100, 1, SimConfig(), grid_cells=1000, rebuilds=2.0)  # one grid per substep
    assert dense["hash_grid_build"] == pytest.approx(2.0 / SimConfig().substeps * every["hash_grid_build"])
    # The candidate queries follow the measured rebuilds.
    assert traffic_per_control_step(50, 100, 1, SimConfig(), grid_cells=0, rebuilds=2.0)["collect_candidates"] \
        == pytest.approx(0.2 * traffic_per_control_step(50, 100, 1, fixed, grid_cells=0)["collect_candidates"])
    assert base["total"] == pytest.approx(sum(v for k, v in base.items() if k != "total"))
    # The counting grid sorts at the rebuilds only, and only the due particles: no table to clear; its queries
    # visit 14 cells, not 27.
    counted = traffic_per_control_step(50, 100, 1, SimConfig(), grid_cells=1000, rebuilds=2.0, batch_grid="counting")
    assert counted["hash_grid_build"] == traffic_per_control_step(
        50, 100, 1, SimConfig(), grid_cells=0, rebuilds=4.0, batch_grid="counting")["hash_grid_build"] / 2
    assert counted["collect_candidates"] < every["collect_candidates"]
    assert counted["hash_grid_build"] < every["hash_grid_build"]


def test_gpu_lines_name_the_grid_and_the_data_engine_target():
    rows = [{"batch": 4096, "grid": "hash", "env_steps_per_s": 22_000.0},
            {"batch": 4096, "grid": "counting", "env_steps_per_s": 31_000.0}]
    line = sim.target_line(rows, "cuda", (40, 40))
    assert "met (31,000 at batch 4096, counting grid" in line
    assert "Data-engine target (issue #20) >= 30,000 at batch 4,096: met (31,000, counting grid)" in line
    rows[1]["env_steps_per_s"] = 29_000.0
    assert "4,096: NOT met (29,000, counting grid)" in sim.target_line(rows, "cuda", (40, 40))


def test_sim_benchmark_compares_the_grids_end_states(tmp_path):
    # Both candidate grids on the parallel schedule, each batch with each: the section says whether they ended alike.
    out = tmp_path / "bench-sim.md"
    assert sim.main(["--device", "cpu", "--batch", "3", "--steps", "2", "--repeats", "1", "--threads", "1",
                     "--batch-grid", "hash", "counting", "--out", str(out)]) == 0
    text = out.read_text()
    assert "| 3 | hash | 1 | 2 x 1 |" in text and "| 3 | counting | 1 | 2 x 1 |" in text
    assert "Batch 3: the hash, counting grids ended bit for bit alike" in text


def test_peak_bandwidth_picks_the_most_specific_card():
    assert sim.peak_bandwidth("NVIDIA H100 80GB HBM3") == 3.35e12
    assert sim.peak_bandwidth("NVIDIA H100 PCIe") == 2.0e12


def test_cpu_target_is_judged_on_batches_with_every_task():
    # Tasks cycle over a batch, so a batch of 2 has no vertical lift (the dearest task): the verdict uses batches >= 3.
    rows = [{"batch": 1, "threads": 1, "env_steps_per_s": 60.0}, {"batch": 2, "threads": 2, "env_steps_per_s": 120.0},
            {"batch": 8, "threads": 2, "env_steps_per_s": 95.0}]
    line = sim.target_line(rows, "cpu", (40, 40))
    assert "NOT met (95.0 at batch 8" in line and "one cloth alone: 60.0" in line
    rows[2]["env_steps_per_s"] = 101.0
    assert "met (101.0 at batch 8" in sim.target_line(rows, "cpu", (40, 40))


def test_stage_profiler_finds_every_stage_of_the_serial_kernel():
    # bench/profile/sim_stages.py instruments a copy of the serial kernel by inserting stamps before fixed lines: each must
    # still be there (else the script would stop), every stage opened is closed, and the copy is valid Python.
    import ast
    import re
    from pathlib import Path
    names, instrumented_kernels = stages.STAGES, stages.instrumented_kernels
    source = (Path(__file__).resolve().parents[2] / "clothsim" / "kernels" / "serial.py").read_text()
    staged = instrumented_kernels(source)
    ast.parse(staged)
    stamps = re.findall(r"stamp\(prof, b \* \d+ \+ (\d+), (-?1)\)", staged)
    for stage in range(len(names)):
        assert (str(stage), "-1") in stamps and (str(stage), "1") in stamps, names[stage]
    with pytest.raises(SystemExit, match="no longer has the line"):
        instrumented_kernels(source.replace("    # ---- settle", "    # settle"))
