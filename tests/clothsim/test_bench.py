"""Simulator benchmark: rates from a real (tiny) run, the traffic model's scaling, the results file's sections."""

import pytest

from clothsim import SimConfig, grid_template
from clothsim.bench import run_benchmark, traffic_per_control_step


def test_benchmark_reports_consistent_rates():
    config = SimConfig(substeps=4)
    r = run_benchmark("cpu", batch=2, steps=2, template=grid_template(6, 6), config=config, repeats=2)
    assert r["device"] == "cpu" and r["num_vertices"] == 36
    assert r["seconds_min"] <= r["seconds"] <= r["seconds_max"]
    assert r["env_steps_per_s"] == pytest.approx(2 * 2 / r["seconds"])
    assert r["particle_substeps_per_s"] == pytest.approx(r["env_steps_per_s"] * 4 * 36)
    assert r["memory_traffic_gb_per_s"] == pytest.approx(2 * r["bytes_per_control_step"]["total"] / r["seconds"] / 1e9)
    threaded = run_benchmark("cpu", batch=3, steps=2, template=grid_template(6, 6), config=config, threads=2)
    assert threaded["threads"] == 2 and threaded["env_steps_per_s"] == pytest.approx(3 * 2 / threaded["seconds"])
    with pytest.raises(ValueError, match="batch"):
        run_benchmark("cpu", batch=0, steps=1)
    with pytest.raises(ValueError, match="must not exceed the batch"):
        run_benchmark("cpu", batch=1, steps=1, threads=2)
    with pytest.raises(ValueError, match="device"):
        run_benchmark("tpu", batch=1, steps=1)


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
    fine = traffic_per_control_step(50, 100, 1, SimConfig(substeps=2 * SimConfig().substeps), grid_cells=0)
    assert fine["predict_positions"] == 2 * base["predict_positions"]
    # Clearing the hash-grid tables costs the same whatever the batch.
    cleared = traffic_per_control_step(50, 100, 1, SimConfig(), grid_cells=1000)
    rebuilds = -(-SimConfig().substeps // SimConfig().grid_rebuild_every)
    assert cleared["hash_grid_build"] - base["hash_grid_build"] == rebuilds * 2 * 1000 * 4
    assert base["total"] == pytest.approx(sum(v for k, v in base.items() if k != "total"))


def test_results_file_keeps_other_devices_sections(tmp_path, bench_script):
    sim = bench_script("sim")  # puts the repository root on sys.path, so bench.provenance imports
    from bench.provenance import write_section

    path = tmp_path / "bench-sim.md"
    write_section(path, "cpu: A", "## CPU A\nold", sim.TITLE)
    write_section(path, "cuda: H100", "## H100\nfast", sim.TITLE)
    write_section(path, "cpu: A", "## CPU A\nnew", sim.TITLE)
    text = path.read_text()
    assert text.startswith(sim.TITLE)
    assert "new" in text and "old" not in text and "fast" in text
    assert text.count("<!-- section: cpu: A -->") == 1
    assert text.index("## CPU A") < text.index("## H100")  # a replaced section stays where it was
    assert sim.peak_bandwidth("NVIDIA H100 80GB HBM3") == 3.35e12
    assert sim.peak_bandwidth("NVIDIA H100 PCIe") == 2.0e12
