"""bench/data.py: `mpd generate` timed as a user runs it, its wall split into start-up, generation and exit."""

import json

import pytest

from bench import data


def test_the_generate_command_is_timed_from_outside_and_split_at_its_log(tmp_path):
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


def test_a_failing_generate_command_is_one_error_line(tmp_path):
    with pytest.raises(SystemExit, match=r"^error: mpd generate failed \(2\): .*batch"):
        data.bench_generate_command(tmp_path / "raw", "cpu", episodes=2, batch=0, workers=1, writers=None)


def test_a_run_cut_short_still_reports_what_it_measured():
    # main() rewrites the section after every stage: a section with only the generation command says which stages
    # were not reached instead of failing (a timeout on the GPU machine must not lose the stages done).
    stages = dict.fromkeys(data.STAGES, 1.0)
    generation = {"episodes": 10, "batch": 5, "workers": 1, "writers": 2, "seconds": 4.0, "written": 9, "rejected": 1,
                  "episodes_per_s": 2.5, "paper_scale_minutes": 206.9, "stages": stages, "bytes_per_episode": 1e5,
                  "command": "mpd generate --episodes 10", "command_seconds": 6.0, "startup_seconds": 1.5,
                  "exit_seconds": 0.5}
    text = data.render_section({"device": "cuda", "load_average": "0.10", "generation": generation})
    assert "**6.0 s wall**: start-up 1.5 s, generation 4.0 s, exit 0.5 s" in text
    for row in ("| generation with replayed physics | not reached", "| split | not reached",
                "| loader, memory mode | not reached", "| loader, stream mode (stream grouped) | not reached"):
        assert row in text
    assert "Generation with the simulator, by stage (10 episodes, batch 5)" in text
    assert "Generation with replayed physics, by stage" not in text
    assert "(batch 5, workers 1, 2 writer threads, 10 episodes" in text
    skipped = data.render_section({"device": "cuda", "load_average": "0.10", "replay": None,
                                   "generation": {**generation, "writer_processes": True}})
    assert "| generation with replayed physics | not run (`--replay-episodes 0`" in skipped
    assert "2 writer processes" in skipped


def test_the_split_rows_give_the_workers_their_cpu_time_and_the_speed_up():
    parallel = {"episodes": 1024, "workers": 2, "seconds": 8.0, "episodes_per_s": 128.0, "cpu_seconds": 12.0,
                "cpu_ms_per_episode": 11.7, "paper_scale_minutes": 4.0, "train": 820, "train_windows": 13120}
    serial = {**parallel, "workers": 1, "seconds": 12.0, "episodes_per_s": 85.3, "paper_scale_minutes": 6.1}
    text = data.render_section({"device": "cpu", "load_average": "0.10", "split": parallel, "split_serial": serial})
    assert ("| split (read, check, statistics, write) | `mpd split`, a fresh process: 128.0 episodes/s (1024 episodes "
            "in 8.0 s wall, 2 worker processes; 11.7 CPU ms per episode; paper scale 4.0 min) |") in text
    assert ("| the same with `--workers 1` | `mpd split`, a fresh process: 85.3 episodes/s (1024 episodes in 12.0 s "
            "wall, in one process; 11.7 CPU ms per episode; paper scale 6.1 min); the workers' speed-up 1.50x |") in text
    assert "the same with `--workers 1`" not in data.render_section({"device": "cpu", "load_average": "0.10",
                                                                     "split": parallel})
