"""bench/peers: the problem both engines get, the axis mapping, the metrics and verdict on clothsim's own cloth, the
timing rows; and, only where newton is installed, one tiny Newton run of the same problem."""

import importlib.util
import os
import signal

import numpy as np
import pytest

from bench.peers import compare, engines, report, timing
from bench.peers import problem as peer_problem
from bench.peers import rows as peer_rows
from clothsim.config import SimConfig
from clothsim.solver import constraint_pairs, lumped_masses
from clothsim.template import grid_template

SHORT = SimConfig(episode_frames=5)  # 4 control steps: the scripts compress, the physics is the default


def test_problem_is_clothsims_scripted_batch():
    problem = peer_problem.Problem.scripted(4, config=SHORT)
    assert problem.batch == 4 and problem.steps == SHORT.num_actions
    assert [p.pick_vertex for p in problem.plans] == [
        peer_problem.plan_episode(problem.template, SHORT, 0, i, i % 3).pick_vertex for i in range(4)]
    np.testing.assert_array_equal(problem.masses(), lumped_masses(problem.template, SHORT.areal_density))
    assert problem.masses().sum() == pytest.approx(SHORT.areal_density * (39 * 0.00625) ** 2, rel=1e-6)
    path = problem.pinch_path()  # (B, T, 3)
    assert path.shape == (4, SHORT.episode_frames, 3) and not path[:, 0].any()
    np.testing.assert_allclose(path[:, -1], problem.actions().astype(np.float64).sum(1), atol=1e-12)
    with pytest.raises(ValueError, match="batch"):
        peer_problem.Problem.scripted(0)


def test_newton_axes_round_trip_keep_lengths_and_height():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(7, 3))
    mapped = peer_problem.to_newton(points, 0.003)
    np.testing.assert_allclose(mapped[:, 2], points[:, 1] + 0.003)  # clothsim's height is Newton's z, lifted
    np.testing.assert_allclose(peer_problem.from_newton(mapped, 0.003), points, atol=1e-12)
    d = np.linalg.norm(points[:, None] - points[None], axis=-1)
    np.testing.assert_allclose(np.linalg.norm(mapped[:, None] - mapped[None], axis=-1), d, atol=1e-12)


def test_metrics_pass_clothsims_cloth_and_catch_each_failure():
    from clothsim import simulate

    config = SimConfig()  # whole default episodes: what clothsim's own quality checks pass (results/sim-quality.md)
    problem = peer_problem.Problem.scripted(3, config=config)
    episodes = simulate([0, 1, 2], seed=0, template=problem.template, config=config, tasks=[0, 1, 2], threads=2)
    frames = episodes.positions  # (B, T, N, 3)
    metrics = peer_problem.batch_metrics(frames, problem)
    assert metrics["episodes"] == 3 and metrics["finite"] and metrics["tasks"] == sorted(peer_problem.TASK_NAMES)
    assert metrics["max_strain"] < peer_problem.MAX_STRAIN and metrics["closest"] >= peer_problem.MIN_CLOSEST
    assert metrics["pinch_error"] < 1e-5 and metrics["penetration"] <= config.max_penetration
    assert 0.0 < metrics["fold_drift"] < peer_problem.MAX_FOLD_DRIFT  # the folds' far corners stay (nearly) where they lay
    assert peer_problem.verdict(metrics, config) == ""
    rest = problem.template.rest_positions
    far = int(np.argmax(np.linalg.norm(rest - rest[problem.plans[1].pick_vertex], axis=1)))  # the diagonal fold's
    lift = peer_problem.episode_metrics(frames[2], problem.plans[2], problem.template, config, problem.tasks[2])
    assert problem.tasks == (0, 1, 2) and lift["fold_drift"] is None  # a lift takes the whole cloth off the ground
    side = np.ptp(rest, axis=0).max()
    drift = np.linalg.norm(frames[1, -1, far] - frames[1, 0, far]) / side
    assert peer_problem.episode_metrics(frames[1], problem.plans[1], problem.template, config, 1)["fold_drift"] == \
        pytest.approx(drift)
    frames = frames[:, :4]  # the failures below need a few frames only

    stretched = np.repeat(frames[:, :1], 4, axis=1) * 1.2  # the flat start scaled: every edge 20 % long
    assert peer_problem.batch_metrics(stretched, problem)["max_strain"] == pytest.approx(0.2, rel=1e-4)
    sunk = frames.copy()
    sunk[0, 2, 100, 1] = -0.01
    lagging = frames.copy()
    lagging[1, -1, problem.plans[1].pick_vertex] += 0.002
    folded = frames.copy()
    folded[2, 1, 0] = folded[2, 1, 1599]  # two far corners on top of each other
    broken = frames.copy()
    broken[0, 1, 5] = np.nan
    dragged = frames.copy()  # the fold's far side pulled along (as a cloth flipped over whole ends up)
    dragged[0, -1] += [0.2 * side, 0.0, 0.0]
    for bad, word in ((stretched, "strain"), (sunk, "penetration"), (lagging, "pinch"), (folded, "closest"),
                      (broken, "non-finite"), (dragged, "fold drift")):
        assert word in peer_problem.verdict(peer_problem.batch_metrics(bad[:, :4], problem), config)


def test_mapping_names_each_stiffer_ground_once_with_all_its_rows():
    line = report.newton_mapping(SimConfig())["ground contact"]
    setups = peer_rows.newton_setups()
    stiffer = {s.contact_ke for s in setups if s.solver != "xpbd" and s.contact_ke != engines.NewtonSetup.contact_ke}
    assert stiffer, "no row sets its own ground stiffness: nothing to check"
    for ke in stiffer:
        assert line.count(f"{ke:.0e} in row") == 1
        group = line.split(f"{ke:.0e} in row")[1].split(";")[0].split(")")[0]
        listed = {int(i) for i in group.lstrip("s ").split(", ")}
        assert listed == {i for i, s in enumerate(setups) if s.solver != "xpbd" and s.contact_ke == ke}


def test_spring_kinds_map_newtons_springs_to_clothsims_constraint_kinds():
    template = grid_template(6, 5)
    pairs, kinds = constraint_pairs(template)
    order = np.random.default_rng(1).permutation(len(pairs))
    flipped = pairs[order][:, ::-1]  # another order, endpoints swapped
    np.testing.assert_array_equal(engines.spring_kinds(template, flipped), kinds[order])
    with pytest.raises(ValueError, match="not clothsim's constraint pairs"):
        engines.spring_kinds(template, pairs[1:])


def test_clothsim_row_times_and_judges_the_same_run():
    results = timing.run_rows(2, [], "cpu", threads=2, repeats=2, record=2, config=SHORT, log=lambda _: None)
    (row,) = results
    assert row["engine"] == "clothsim" and row["batch"] == 2 and row["repeats"] == 2 and row["threads"] == 2
    assert row["env_steps_per_s"] > 0 and row["best_env_steps_per_s"] >= row["env_steps_per_s"]
    # the figures are those of the very episodes clothsim's simulate() makes (bit-identical on the CPU)
    from clothsim import simulate

    episodes = simulate([0, 1], seed=0, config=SHORT, tasks=[0, 1])
    expected = peer_problem.batch_metrics(episodes.positions, peer_problem.Problem.scripted(2, config=SHORT))
    assert row["episodes"] == 2 and row["tasks"] == ["corner-to-side-fold", "diagonal-fold"]
    assert all(row[k] == expected[k] for k in ("max_strain", "p99_strain", "closest", "pinch_error", "penetration"))
    assert row["verdict"] == (peer_problem.verdict(expected, SHORT) or "valid")
    text = report.render(results)
    assert "| clothsim | 2 | 2 |" in text and "no batch has both engines" in text


def test_a_row_past_its_time_limit_stops_after_the_step_it_is_on():
    """`--max-row-s`: the rate counts the steps done and the metrics cover them (here a limit already passed)."""
    results = timing.run_rows(1, [], "cpu", threads=1, repeats=1, record=1, config=SHORT, max_row_s=0.0,
                             log=lambda _: None)
    (row,) = results
    assert row["steps"] == 1 and row["env_steps_per_s"] > 0
    assert row["episode_steps"] == 4 and not report.whole_episodes(row)
    (whole,) = timing.run_rows(1, [], "cpu", threads=1, repeats=1, record=1, config=SHORT, log=lambda _: None)
    assert whole["steps"] == whole["episode_steps"] == SHORT.num_actions == 4 and report.whole_episodes(whole)
    (asked,) = timing.run_rows(1, [], "cpu", threads=1, repeats=1, record=1, config=SHORT, steps=2, log=lambda _: None)
    assert asked["steps"] == 2 and not report.whole_episodes(asked)  # `--steps 2`: not whole episodes either


def test_rows_report_progress_after_every_build_and_repeat():
    snapshots = []
    results = timing.run_rows(1, [], "cpu", threads=1, repeats=2, record=1, config=SHORT, log=lambda _: None,
                             on_progress=snapshots.append)
    assert len(snapshots) == 3  # built, then each of the two repeats
    (built,) = snapshots[0]
    assert built["engine"] == "clothsim" and "env_steps_per_s" not in built
    assert built["verdict"].startswith("built in ") and built["verdict"].endswith("not timed yet")
    assert "| clothsim | 1 | | |" in report.render(snapshots[0])  # a killed run's file names the row, untimed
    assert [s[0]["repeats"] for s in snapshots[1:]] == [1, 2]
    # the last snapshot is the result: the same rates and the same quality figures, computed once per repeat
    assert snapshots[-1] == results and snapshots[-1][0] is results[0]
    assert snapshots[1][0]["repeats"] == 1 and snapshots[1][0] is not results[0]


def test_ratio_line_prefers_valid_rows_and_names_the_closest_otherwise():
    config = SimConfig()

    def row(engine, rate, strain, penetration=0.0):
        metrics = {"finite": True, "max_strain": strain, "p99_strain": strain, "closest": 1.0,
                   "penetration": penetration, "pinch_error": 0.0, "fold_drift": None}
        return {"engine": engine, "batch": 1, "steps": 37, "episode_steps": 37, "env_steps_per_s": rate,
                "episodes": 1, "tasks": ["corner-to-side-fold"], **metrics,
                "verdict": peer_problem.verdict(metrics, config) or "valid", "shortfall": peer_problem.shortfall(metrics, config)}

    valid = [row("clothsim", 100.0, 0.09), row("A", 50.0, 0.09), row("B", 80.0, 0.5)]
    assert valid[1]["shortfall"] == 0 and valid[2]["shortfall"] == pytest.approx(4.0)
    assert ("2.0x the fastest valid Newton row (A; its checks cover 1 episode: corner-to-side-fold only)"
            in report.ratio_line(valid))
    valid[1]["episodes"], valid[1]["tasks"] = 3, sorted(peer_problem.TASK_NAMES)
    assert "(A; its checks cover 3 episodes, all three tasks)" in report.ratio_line(valid)
    # valid over a repeat cut short (4 of 37 steps) is not valid: no valid row then, and the fastest says so
    valid[1]["steps"] = 4
    line = report.ratio_line(valid)
    assert "no Newton row passes clothsim's checks over whole episodes" in line
    assert "1.2x the fastest Newton row (B: strain 0.5 >= 0.1)" in line
    valid[2]["env_steps_per_s"] = 20.0
    assert "2.0x the fastest Newton row (A: valid; over 4 of 37 steps)" in report.ratio_line(valid)
    # the least stretched row fell through the ground: the closest to valid is the other one
    invalid = [row("clothsim", 100.0, 0.09), row("B", 80.0, 0.05, penetration=0.3), row("C", 10.0, 0.2)]
    line = report.ratio_line(invalid)
    assert "1.2x the fastest Newton row (B: penetration 0.3 m > 0.0001)" in line
    assert "10.0x the closest to valid over whole episodes (C: strain 0.2 >= 0.1)" in line
    invalid[2]["steps"] = 4  # cut short: its quality covers 4 steps only, so it is not the closest over whole episodes
    assert "the closest to valid over whole episodes (B:" in report.ratio_line(invalid)
    # `--steps 2`: every row, clothsim's too, ran the first 2 of 37 steps; a valid row there is not valid over episodes
    short = [row("clothsim", 100.0, 0.09), row("A", 50.0, 0.09)]
    for r in short:
        r["steps"] = 2
    line = report.ratio_line(short)
    assert "no Newton row passes clothsim's checks over whole episodes" in line and "fastest valid" not in line
    assert "2.0x the fastest Newton row (A: valid; over 2 of 37 steps) (clothsim; over 2 of 37 steps)" in line


def _fake_cuda(monkeypatch, step_s: float) -> tuple[list, list]:
    """A CUDA device whose every wait on a step's event lasts `step_s` on the returned clock."""
    calls, clock = [], [0.0]

    class Stream:
        def record_event(self, event):
            calls.append(("record", event))
            return event

    class Device:
        is_cuda = True

    def wait(event):
        calls.append(("wait", event))
        clock[0] += step_s

    monkeypatch.setattr(timing.wp, "get_device", lambda device: Device())
    monkeypatch.setattr(timing.wp, "get_stream", lambda device: Stream())
    monkeypatch.setattr(timing.wp, "Event", lambda device: object())
    monkeypatch.setattr(timing.wp, "synchronize_event", wait)
    return calls, clock


def test_step_pacer_keeps_the_host_one_cuda_step_ahead(monkeypatch):
    """On a CUDA device each step's completion is recorded and the step before the latest waited for (so a time
    limit checked on the host sees finished steps); on the CPU nothing is recorded."""
    calls, clock = _fake_cuda(monkeypatch, step_s=0.05)
    pacer = timing.StepPacer("cuda:0", clock=lambda: clock[0])
    lags = []
    for _ in range(3):
        pacer.stepped()
        lags.append(pacer.lag)
    kinds = [kind for kind, _ in calls]
    assert kinds == ["record", "record", "wait", "record", "wait"]
    events = [e for kind, e in calls if kind == "record"]
    assert [e for kind, e in calls if kind == "wait"] == events[:2]  # after step k, step k - 1 is done
    assert lags == [1, 1, 1] and not pacer.serial  # the latest step still runs
    monkeypatch.undo()
    calls.clear()
    cpu = timing.StepPacer("cpu")
    cpu.stepped()
    assert calls == [] and cpu.lag == 0


def test_step_pacer_waits_for_every_step_once_they_are_slow(monkeypatch):
    """Steps of a second or more leave nothing queued: the host looks (limit, SIGTERM) as each one ends."""
    calls, clock = _fake_cuda(monkeypatch, step_s=2.0)
    pacer = timing.StepPacer("cuda:0", serial_after_s=1.0, clock=lambda: clock[0])
    lags = []
    for _ in range(3):
        pacer.stepped()
        lags.append(pacer.lag)
    events = [e for kind, e in calls if kind == "record"]
    assert [kind for kind, _ in calls] == ["record", "record", "wait", "wait", "record", "wait"]
    assert [e for kind, e in calls if kind == "wait"] == events  # from step 1 on, the step just queued
    assert lags == [1, 0, 0] and pacer.serial  # step 0's time (2 s) was known only once step 1 was queued
    assert clock[0] == 6.0


def test_section_title_names_the_rows_a_call_picked(tmp_path, monkeypatch):
    """Two calls at one batch for different rows write two sections: the second does not replace the first."""
    monkeypatch.setattr(report, "newton_version", lambda: "1.8.0")
    monkeypatch.setattr(timing, "run_rows", lambda batch, setups, *a, **k: [
        {"engine": s.label, "batch": batch, "verdict": "not run: time budget spent"} for s in setups])
    out = tmp_path / "peers.md"
    for only in (["1", "2"], ["8"]):
        assert compare.main(["--batch", "2", "--only", *only, "--out", str(out)]) == 0
    text = out.read_text()
    titles = [line for line in text.splitlines() if line.startswith("## ")]
    assert [t.split(", ", 1)[1] for t in titles] == ["batch 2, rows 1 2", "batch 2, rows 8"]
    first, second = text.split("<!-- section: ")[1:]
    assert "ke 10/10/10" in first and "1280 substeps" not in first
    assert "1280 substeps" in second and "ke 10/10/10" not in second


@pytest.mark.skipif(importlib.util.find_spec("newton") is None, reason="newton not installed (pip install -e '.[peers]')")
def test_tiny_newton_run_follows_the_pinch():
    config = SimConfig(episode_frames=3)
    problem = peer_problem.Problem.scripted(2, config=config)
    setup = engines.NewtonSetup("xpbd", False, substeps=4, stretch_ke=10.0, shear_ke=10.0, bend_ke=10.0)
    run = engines.NewtonRun(problem, np.arange(2), "cpu", 2, setup)
    # XPBD's springs are exactly clothsim's distance constraints (spring_kinds raises otherwise), per world
    assert run.model.spring_count == 2 * len(constraint_pairs(problem.template)[0])
    run.reset()
    for t in range(problem.steps):
        run.step(t)
    frames = run.frames()  # (2, T, N, 3) clothsim coordinates
    assert frames.shape == (2, config.episode_frames, problem.template.num_vertices, 3)
    np.testing.assert_allclose(frames[:, 0], problem.initial_positions(), atol=1e-6)
    metrics = peer_problem.batch_metrics(frames, problem)
    assert metrics["finite"] and metrics["pinch_error"] < 1e-5


def test_each_row_is_timed_before_the_next_is_built(monkeypatch):
    """A build that never ends (a Newton model too big for the call) costs no row before it its rate."""
    events = []

    class HungBuild:
        def __init__(self, *args, **kwargs):
            events.append("newton build")
            raise RuntimeError("stands in for a build the call's limit ends")

    monkeypatch.setattr(engines, "NewtonRun", HungBuild)
    setup = engines.NewtonSetup("xpbd", False)
    results = timing.run_rows(1, [setup], "cpu", threads=1, repeats=2, record=1, config=SHORT, log=events.append)
    timed_first = next(i for i, e in enumerate(events) if e.startswith("  repeat 1/2 clothsim"))
    assert timed_first < events.index("newton build")
    assert results[0]["verdict"].startswith("failed: RuntimeError")
    assert results[1]["engine"] == "clothsim" and results[1]["repeats"] == 2


def sigterm_self() -> None:
    os.kill(os.getpid(), signal.SIGTERM)


def test_sigterm_mid_repeat_writes_the_row_over_the_steps_it_did(tmp_path, monkeypatch, capsys):
    """`timeout` at a call's limit: the repeat under way ends after its current step, the row is written over the
    steps done, nothing after it is built or repeated, the run exits 143 and SIGTERM's handler is put back."""
    monkeypatch.setattr(report, "newton_version", lambda: "1.8.0")
    steps, built = [], []

    class TermOnSecondTimedStep(engines.ClothsimRun):
        def step(self, t):
            super().step(t)
            steps.append(t)
            if len(steps) == 3:  # the warm-up step in the build, then two timed ones
                sigterm_self()

    monkeypatch.setattr(engines, "ClothsimRun", TermOnSecondTimedStep)
    monkeypatch.setattr(engines, "NewtonRun", lambda *a, **k: built.append("newton"))
    handler = signal.getsignal(signal.SIGTERM)
    out = tmp_path / "peers.md"
    rc = compare.main(["--device", "cpu", "--batch", "1", "--steps", "4", "--repeats", "2", "--only", "1",
                     "--out", str(out)])
    assert rc == 143 and signal.getsignal(signal.SIGTERM) is handler
    assert steps == [0, 0, 1] and built == []
    text = out.read_text()
    assert "| clothsim | 1 | 1 | 2 |" in text and "ke 10/10/10" not in text
    log = capsys.readouterr()
    assert "over 2 steps (stopped: SIGTERM)" in log.out and "repeat 2/2" not in log.out
    assert "stopped by SIGTERM: wrote" in log.err


def test_sigterm_in_a_build_exits_at_once_keeping_the_rows_before(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(report, "newton_version", lambda: "1.8.0")
    after_signal = []

    def build_ended_by_timeout(*args, **kwargs):
        sigterm_self()
        after_signal.append("the build went on")  # never: the handler raises at once

    monkeypatch.setattr(engines, "NewtonRun", build_ended_by_timeout)
    out = tmp_path / "peers.md"
    rc = compare.main(["--device", "cpu", "--batch", "1", "--steps", "2", "--repeats", "1", "--only", "1",
                     "--out", str(out)])
    assert rc == 143 and after_signal == []
    assert "| clothsim | 1 | 1 | 2 |" in out.read_text()  # timed before the build began, written then
    assert "stopped by SIGTERM before the next row was timed" in capsys.readouterr().err


def test_step_log_prints_rate_and_time_left_at_most_every_interval():
    lines = []
    step_log = timing.StepLog("row", steps=10, batch=4, log=lines.append, every_s=30.0)
    for done, seconds in [(0, 0.0), (1, 10.0), (3, 30.0), (4, 40.0), (6, 61.0)]:
        step_log(done, seconds)
    assert lines == ["    row: step 3/10, 0.40 env-steps/s, 10.00 s a step, 1.2 min left",  # 3 x 4 / 30 s; 7 left
                     "    row: step 6/10, 0.39 env-steps/s, 10.17 s a step, 0.7 min left"]


def test_a_timed_repeat_reports_each_finished_step():
    problem = peer_problem.Problem.scripted(1, config=SHORT)
    row = timing.Row(lambda rows, record: engines.ClothsimRun(problem, rows, "cpu", record), problem, threads=1, record=1)
    calls = []
    row.time_episodes(problem.steps, on_step=lambda done, seconds: calls.append((done, seconds)))
    row.close()
    assert [done for done, _ in calls] == [1, 2, 3]  # every step but the last (the repeat's own end reports that)
    seconds = [s for _, s in calls]
    assert seconds == sorted(seconds) and seconds[0] >= 0
