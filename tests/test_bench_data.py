"""bench/data.py: `mpd generate` timed as a user runs it, its wall split into start-up, generation and exit."""

import json

import pytest


def test_the_generate_command_is_timed_from_outside_and_split_at_its_log(tmp_path, bench_script):
    data = bench_script("data")
    data.warm_up(tmp_path, "cpu")  # as main() does: the subprocess then loads the kernels it compiled
    out = tmp_path / "raw"
    r = data.bench_generate_command(out, "cpu", episodes=2, batch=2, workers=1, writers=1)
    assert r["written"] == 2 and r["rejected"] == 0 and r["writers"] == 1
    assert r["command"] == "mpd generate --episodes 2 --device cpu --batch 2 --workers 1 --writers 1 --out <tmp>"
    # The three parts partition the command's wall time (generation's own perf_counter span lies inside the second).
    assert r["startup_seconds"] > 0 and r["exit_seconds"] >= 0 and r["seconds"] > 0
    events = [json.loads(line) for line in (out / "generate.jsonl").read_text().splitlines()]
    logged = events[-1]["time"] - events[0]["time"]
    assert r["startup_seconds"] + logged + r["exit_seconds"] == pytest.approx(r["command_seconds"], abs=1e-6)
    assert r["seconds"] <= logged + 1e-3
    assert set(r["stages"]) >= {"plan", "launch", "sort", "write"} and r["stages"]["launch"] > 0
    assert r["episodes_per_s"] == pytest.approx(2 / r["seconds"])


def test_a_failing_generate_command_is_one_error_line(tmp_path, bench_script):
    data = bench_script("data")
    with pytest.raises(SystemExit, match=r"^error: mpd generate failed \(2\): .*batch"):
        data.bench_generate_command(tmp_path / "raw", "cpu", episodes=2, batch=0, workers=1, writers=None)
