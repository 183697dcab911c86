"""experiments/eval_cost.py: per-window seconds of the published weights, and the sweep + evaluation extrapolated."""

import re
import subprocess
import sys
from pathlib import Path

from experiments import eval_cost

ROOT = Path(__file__).resolve().parents[1]


def test_the_cost_of_the_cpu_weights_is_measured_and_extrapolated(tmp_path, monkeypatch):
    out = tmp_path / "eval-cost.md"
    monkeypatch.setattr(sys, "argv", ["eval_cost.py", "--results", str(ROOT / "results" / "cpu"), "--config", "cpu",
                                      "--batch", "1", "--out", str(out)])
    assert eval_cost.main() == 0
    text = out.read_text()
    seconds = {name: float(s) for name, s in re.findall(r"^\| (GNN-Only|MeshPriorDiT[^|]*|DiT-DDPM[^|]*) \| "
                                                        r"([\d.]+) \|", text, re.MULTILINE)}
    assert len(seconds) == 3 and all(s > 0 for s in seconds.values())  # no ordering: timings on a shared machine
    # The cpu config: sweep 5 x 3 points (gamma = 0 rolled out once) x episodes x 3 windows, evaluation 4 rows.
    from pipeline.config import load_config
    ev = load_config("cpu").eval
    sampled = sum(g != 0.0 for g in ev.gammas) * len(ev.lambdas)
    sweep_windows = int(re.search(r"\| `mpd sweep` \| ([\d,]+) \|", text).group(1).replace(",", ""))
    assert sweep_windows == (sampled + 1) * ev.sweep_max_episodes * (ev.sweep_horizon // 5)
    evaluate_windows = int(re.search(r"\| `mpd evaluate` \| ([\d,]+) \|", text).group(1).replace(",", ""))
    assert evaluate_windows == 4 * ev.max_episodes * (max(ev.horizons) // 5)


def test_missing_weights_are_one_error_line(tmp_path):
    missing = "ddpm.pt"
    (tmp_path / "checkpoints").mkdir()
    for name in ("prior.pt", "residual.pt", "ddpm.pt"):
        if name != missing:
            (tmp_path / "checkpoints" / name).write_bytes(b"")
    result = subprocess.run([sys.executable, "-m", "experiments.eval_cost", "--results", str(tmp_path),
                             "--out", str(tmp_path / "out.md")], capture_output=True, text=True, cwd=ROOT)
    assert result.returncode != 0 and not (tmp_path / "out.md").exists()
    assert result.stderr.strip().splitlines() == [f"error: {tmp_path}/checkpoints lacks {missing}"]
