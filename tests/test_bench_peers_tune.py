"""bench/peers/tune.py: the variants a --vary makes, the per-episode judging of a run (here clothsim's own run standing
in for Newton's, so it needs no newton) and its one-line refusals of bad input."""

import os
import signal

import pytest

from bench.peers import engines, report, tune
from bench.peers import rows as peer_rows
from bench.peers.problem import Problem, episode_metrics, verdict
from clothsim.config import SimConfig

SHORT = SimConfig(episode_frames=5)  # 4 control steps


def test_vary_makes_the_cartesian_product_of_the_values():
    vary = tune.parse_vary(["stretch_ke=2e4,5e4", "iterations=16,32,64"])
    assert vary == {"stretch_ke": [2e4, 5e4], "iterations": [16, 32, 64]}
    assert isinstance(vary["iterations"][0], int)
    base = peer_rows.newton_setups()[10]
    made = tune.variants(base, vary)
    assert len(made) == 6
    assert {(c["stretch_ke"], c["iterations"]) for c, _ in made} == {(s, i) for s in (2e4, 5e4) for i in (16, 32, 64)}
    for change, setup in made:
        assert (setup.stretch_ke, setup.iterations) == (change["stretch_ke"], change["iterations"])
        assert (setup.solver, setup.shear_ke, setup.bend_ke) == (base.solver, base.shear_ke, base.bend_ke)
    assert tune.variants(base, {}) == [({}, base)]


@pytest.mark.parametrize("item", ["stretch_ke", "solver=vbd", "mass=1", "iterations=a", "bend_ke="])
def test_vary_refuses_what_is_not_a_numeric_field(item):
    with pytest.raises(ValueError, match="--vary"):
        tune.parse_vary([item])


def test_each_episode_is_judged_on_its_own(monkeypatch):
    monkeypatch.setattr(engines, "NewtonRun",
                        lambda problem, rows, device, record, setup: engines.ClothsimRun(problem, rows, device,
                                                                                            record))
    rows = tune.run_variant(peer_rows.newton_setups()[10], [0, 2], "cpu", SHORT)
    assert [r["episode"] for r in rows] == [0, 2]
    assert [r["task"] for r in rows] == ["corner-to-side-fold", "vertical-lift"]
    from clothsim import simulate

    episodes = simulate([0, 2], seed=0, config=SHORT, tasks=[0, 2])
    problem = Problem.scripted(3, config=SHORT)
    for r, frames, ep in zip(rows, episodes.positions, (0, 2), strict=True):
        expected = episode_metrics(frames, problem.plans[ep], problem.template, SHORT, problem.tasks[ep])
        assert all(r[k] == expected[k] for k in expected)
        assert r["verdict"] == (verdict(expected, SHORT) or "valid") and r["rate"] > 0
    assert rows[0]["fold_drift"] is not None and rows[1]["fold_drift"] is None  # a lift has no fold drift
    assert "| (the row) | 2 | vertical-lift |" in tune.render(peer_rows.newton_setups()[10], [({}, rows)])


@pytest.mark.parametrize("argv, message", [
    (["--row", "99"], "--row takes 0.."),
    (["--row", "10", "--vary", "colour=1"], "--vary takes FIELD="),
    (["--row", "10", "--episodes", "-1"], "--episodes are indices"),
])
def test_bad_input_is_one_line_and_exit_2(monkeypatch, capsys, tmp_path, argv, message):
    monkeypatch.setattr(report, "newton_version", lambda: "1.8.0")
    assert tune.main([*argv, "--out", str(tmp_path / "t.md")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err and "\n" not in err
    assert not (tmp_path / "t.md").exists()


def test_sigterm_mid_variant_judges_it_over_the_steps_done_and_exits_143(monkeypatch, tmp_path, capsys):
    """`timeout` at a call's limit: the variant under way stops after its current step, is written judged over
    the steps it did, no later variant starts, the run exits 143 and SIGTERM's handler is put back."""
    monkeypatch.setattr(report, "newton_version", lambda: "1.8.0")
    steps, built = [], []

    class TermOnSecondTimedStep(engines.ClothsimRun):
        def step(self, t):
            super().step(t)
            steps.append(t)
            if len(steps) == 3:  # the warm-up step in the build, then two timed ones
                os.kill(os.getpid(), signal.SIGTERM)

    def make(problem, rows, device, record, setup):
        built.append(setup.iterations)
        return TermOnSecondTimedStep(problem, rows, device, record)

    monkeypatch.setattr(engines, "NewtonRun", make)
    handler = signal.getsignal(signal.SIGTERM)
    out = tmp_path / "tune.md"
    rc = tune.main(["--row", "10", "--episodes", "0", "--vary", "iterations=16,32", "--out", str(out)])
    assert rc == 143 and signal.getsignal(signal.SIGTERM) is handler
    assert built == [16] and steps == [0, 0, 1]  # the second variant never built
    text = out.read_text()
    assert "| iterations=16 | 0 | corner-to-side-fold |" in text and "| 2/37 | valid over the steps done |" in text
    assert "iterations=32" not in text
    assert "stopped by SIGTERM: wrote" in capsys.readouterr().err


def test_sigterm_in_a_build_exits_143_keeping_the_variants_before(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(report, "newton_version", lambda: "1.8.0")
    built = []

    def make(problem, rows, device, record, setup):
        built.append(setup.iterations)
        if setup.iterations == 32:
            os.kill(os.getpid(), signal.SIGTERM)
            built.append("the build went on")  # never: the handler raises at once
        return engines.ClothsimRun(problem, rows, device, record)

    monkeypatch.setattr(engines, "NewtonRun", make)
    out = tmp_path / "tune.md"
    rc = tune.main(["--row", "10", "--episodes", "0", "--vary", "iterations=16,32", "--out", str(out)])
    assert rc == 143 and built == [16, 32]
    assert "| iterations=16 | 0 | corner-to-side-fold |" in out.read_text() and "| 37/37 | valid |" in out.read_text()
    assert "stopped by SIGTERM in a build" in capsys.readouterr().err
