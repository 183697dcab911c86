"""The CLI surface: every command is listed, and user mistakes give one `error:` line and exit code 2."""

import pytest
from typer.testing import CliRunner

from cli import app

runner = CliRunner()


def test_help_lists_every_command():
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    for command in ("sim", "data", "train", "generate", "split", "rollout", "evaluate", "sweep", "report", "run"):
        assert command in result.output
    for group, commands in (("sim", ("demo", "bench")), ("data", ("info", "check")),
                            ("train", ("prior", "residual", "ddpm"))):
        sub = runner.invoke(app, [group, "--help"])
        assert sub.exit_code == 0
        assert all(c in sub.output for c in commands)


def _error_lines(result) -> list[str]:
    return [line for line in result.stderr.splitlines() if line.strip()]


@pytest.mark.parametrize("args, fragment", [
    (["evaluate", "--config", "no-such-config"], "no-such-config"),
    (["evaluate", "--set", "eval.not_a_key=1"], "eval.not_a_key"),
    (["evaluate", "--horizon", "7"], "multiple of H=5"),
    (["evaluate", "--split", "train"], "val or test"),
    (["sweep", "--split", "test"], "never on test"),
    (["evaluate", "--set", "eval.horizons=[15, 5]"], "eval.horizons"),
    (["evaluate", "--out-of-sample", "--set", "eval.sampling_seeds=[1, 1]"], "eval.sampling_seeds must be distinct"),
    (["rollout", "--model", "transformer"], "unknown model"),
    (["rollout", "--model", "gnn", "--gamma", "0.5"], "meshpriordit only"),
    (["evaluate", "--device", "cuda"], "CUDA is not available"),
    (["run", "--set", "generate.episodes=0"], "episodes"),
    (["split", "/no/such/raw/dir"], "/no/such/raw/dir"),
    (["train", "prior", "--set", 'train_prior.init_from="/no/such/prior.pt"'],
     "train_prior.init_from checkpoint not found: /no/such/prior.pt"),
    (["sweep", "--split", "train"], "val split only, got 'train'"),
    (["train", "prior", "--nnodes", "0"], "--nnodes must be >= 1, got 0"),
    (["nfe", "--horizon", "12"], "--horizon must be a positive multiple of H=5, got 12"),
    (["rollout", "--horizon", "0"], "--horizon must be a positive multiple of H=5, got 0"),
    (["run", "--set", 'residual.flow_loss="balanced"'], "'residual.flow_loss' = 'balanced' was removed: use"),
])
def test_bad_inputs_give_one_error_line_and_exit_2(args, fragment, tmp_path):
    result = runner.invoke(app, [*args, "--run-dir", str(tmp_path / "run")] if args[0] != "split" else args)
    assert result.exit_code == 2, result.output
    lines = _error_lines(result)
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert fragment in lines[0]


def test_missing_run_artifacts_are_named(tmp_path):
    result = runner.invoke(app, ["evaluate", "--run-dir", str(tmp_path)])
    assert result.exit_code == 2
    assert "mpd split" in result.stderr and str(tmp_path) in result.stderr
    result = runner.invoke(app, ["report", "--run-dir", str(tmp_path)])
    assert result.exit_code == 2 and "mpd evaluate" in result.stderr


def test_sim_bench_uses_every_core_by_default():
    # `mpd sim bench` on the CPU splits the batch over all cores unless told otherwise (what issue #2's CPU target
    # and bench/sim.py measure); a bad thread count is one error line.
    import os

    result = runner.invoke(app, ["sim", "bench", "--device", "cpu", "--batch", "2", "--steps", "1"])
    assert result.exit_code == 0, result.output
    assert f"threads={min(os.cpu_count() or 1, 2)} " in result.output and "env-steps/s" in result.output
    one = runner.invoke(app, ["sim", "bench", "--device", "cpu", "--batch", "2", "--steps", "1", "--threads", "1"])
    assert one.exit_code == 0 and "threads=1 " in one.output
    bad = runner.invoke(app, ["sim", "bench", "--device", "cpu", "--batch", "2", "--threads", "-1"])
    assert bad.exit_code == 2
    lines = _error_lines(bad)
    assert len(lines) == 1 and "threads must be a positive integer" in lines[0]


def test_mpd_uses_the_kernel_cache_make_uses(tmp_path):
    # Kernels compiled by `make smoke` / `make test` (WARP_CACHE_PATH in the Makefile) serve a plain `mpd` call too.
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = {k: v for k, v in os.environ.items() if k != "WARP_CACHE_PATH"}
    code = "import os, cli; print(os.environ['WARP_CACHE_PATH'])"
    out = subprocess.run([sys.executable, "-c", code], env={**env, "HOME": str(tmp_path)}, capture_output=True,
                         text=True, cwd=Path(__file__).resolve().parents[1], check=True).stdout.strip()
    assert out == str(tmp_path / ".cache" / "meshpriordit" / "warp")
    mine = subprocess.run([sys.executable, "-c", code], env={**env, "WARP_CACHE_PATH": str(tmp_path / "own")},
                          capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1], check=True)
    assert mine.stdout.strip() == str(tmp_path / "own")


@pytest.mark.skipif(not __import__("pathlib").Path("/dev/shm").is_dir(), reason="no /dev/shm: writer threads")
def test_generate_writes_through_writer_processes_when_asked(tmp_path):
    # --writer-processes (the GPU default with 2+ writers) on the CPU, with the smoke config's small cloth: the run
    # log records the choice, the data set is complete.
    import json

    out = tmp_path / "raw"
    result = runner.invoke(app, ["generate", "--episodes", "3", "--batch", "3", "--writers", "2", "--writer-processes",
                                 "--shard-size", "2", "--config", "smoke", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "episodes written 3" in result.output
    start = json.loads((out / "generate.jsonl").read_text().splitlines()[0])
    assert start["writer_processes"] is True and start["writers"] == 2
    assert sorted(p.name for p in (out / "shards").iterdir()) == ["shard-00000.zarr", "shard-00001.zarr"]


def test_sim_bench_names_the_bad_argument():
    bad = runner.invoke(app, ["sim", "bench", "--batch", "0", "--threads", "1"])
    assert bad.exit_code == 2 and _error_lines(bad) == ["error: batch must be a positive integer, got 0"]


def test_an_output_is_not_made_at_the_filesystem_root(tmp_path):
    import uuid
    from pathlib import Path

    top = Path("/") / f"mpd-no-such-{uuid.uuid4().hex[:8]}"
    result = runner.invoke(app, ["sim", "demo", "--out", str(top / "dir" / "x.gif")])
    assert result.exit_code == 2 and not top.exists()
    assert _error_lines(result) == [f"error: --out {top / 'dir' / 'x.gif'}: {top} does not exist; create it first "
                                    "if it is meant"]
    ok = runner.invoke(app, ["sim", "demo", "--out", str(tmp_path / "new" / "x.gif"), "--seed", "1"])
    assert ok.exit_code == 0 and (tmp_path / "new" / "x.gif").is_file()  # below an existing folder: made


def test_a_bad_horizon_is_refused_before_torch_is_imported():
    import subprocess
    import sys
    from pathlib import Path

    code = ("import sys\nfrom cli import app\n"
            "code = app(['evaluate', '--horizon', '7'], standalone_mode=False)\n"
            "print(code, 'torch' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.stdout.split() == ["2", "False"], out.stderr
    assert "--horizon must be a positive multiple of H=5, got 7" in out.stderr


def test_standalone_nfe_studies_the_configs_horizon_unless_told(monkeypatch, tmp_path):
    import pipeline.evaluation_stages as evaluation_stages

    seen = []
    monkeypatch.setattr(evaluation_stages, "nfe_run",
                        lambda ctx, split, horizon, episodes: seen.append(horizon) or tmp_path)
    from pipeline.config import load_config

    assert runner.invoke(app, ["nfe", "--run-dir", str(tmp_path)]).exit_code == 0
    assert runner.invoke(app, ["nfe", "--horizon", "10", "--run-dir", str(tmp_path)]).exit_code == 0
    assert seen == [max(load_config("smoke").eval.horizons), 10]


def test_a_report_without_its_evaluation_names_the_command_that_makes_it(tmp_path):
    from pipeline.report import evaluation_json

    (tmp_path / "evaluation_val.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match=r"found only val .*run `mpd evaluate --split test` first"):
        evaluation_json(tmp_path, "test")
