"""Figures say what they cannot draw, and label their axes with the values tried."""

from __future__ import annotations

import pytest

import pipeline.figures as figures
from pipeline.learning import Curves


@pytest.fixture
def drawn(monkeypatch):
    """The figure each drawing function hands to save_figure."""
    figs = []
    monkeypatch.setattr(figures, "save_figure", lambda fig, path: figs.append(fig) or path)
    return figs


def test_learning_curves_without_validation_or_probe_say_so_instead_of_empty_panels(drawn, tmp_path):
    train = [{"step": s, "loss": 1.0 / s, "train_s": float(s)} for s in range(1, 6)]
    figures.learning_curves({"prior": Curves("prior", train=train)}, tmp_path / "lc.png")
    loss, val, probe = drawn[0].axes
    assert loss.axison and len(loss.lines) == 2  # training loss, raw and smoothed
    for ax, note in ((val, "no validation logged"), (probe, "no rollout probe logged")):
        assert not ax.axison and not ax.lines
        assert any(note in t.get_text() for t in ax.texts)


def test_learning_curves_with_validation_draw_it(drawn, tmp_path):
    train = [{"step": s, "loss": 1.0 / s, "train_s": float(s)} for s in range(1, 6)]
    val = [{"step": s, "val_loss": 2.0 / s, "train_s": float(s)} for s in (2, 4)]
    figures.learning_curves({"prior": Curves("prior", train=train, val=val)}, tmp_path / "lc.png")
    _, val_ax, probe = drawn[0].axes
    assert val_ax.axison and len(val_ax.lines) == 1 and not probe.axison


def test_nfe_axes_show_the_nfe_values_tried(drawn, tmp_path):
    rows = [{"solver": "none", "nfe": 0, "global_mse": {"15": 2e-5}, "ms_per_window": 1.0}]
    rows += [{"solver": s, "nfe": n, "global_mse": {"15": 1e-5 / n}, "ms_per_window": float(n)}
             for s in ("heun", "euler") for n in (2, 3, 10)]
    result = {"horizons": [15], "rows": rows, "device": "cpu", "gamma": 1.0, "lambda": 0.0, "split": "val",
              "episodes": 3}
    figures.nfe_curves(result, tmp_path / "nfe.png")
    for ax in drawn[0].axes:
        drawn[0].canvas.draw()
        assert [t.get_text() for t in ax.get_xticklabels()] == ["2", "3", "10"]
        assert not ax.xaxis.get_minor_ticks() or not any(t.label1.get_text() for t in ax.xaxis.get_minor_ticks())
