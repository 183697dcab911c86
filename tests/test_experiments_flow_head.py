"""experiments/flow_head.py: its variants, the flow's own estimate of the conditional mean, and a flow that learns one."""

import dataclasses

import pytest
import torch
from residual_windows import OffsetPrior

from clothsim.template import grid_template
from experiments import flow_head as head
from models.dit import DIT_SIZES
from models.graph import MeshGraph
from models.residual_dit import ResidualDiT, ResidualDiTConfig
from pipeline.trainer import TrainConfig


def tiny(prediction: str = "velocity", flow_loss: str = "velocity") -> ResidualDiT:
    config = ResidualDiTConfig(backbone=dataclasses.replace(DIT_SIZES["XS"], num_patches=4), prediction=prediction,
                               flow_loss=flow_loss)
    net = ResidualDiT(config, MeshGraph.from_template(grid_template(4, 4)))
    net.residual_scale.fill_(4e-3)
    net.scale_fitted.fill_(True)
    return net


def test_every_variant_names_a_valid_head_and_loss():
    base = ResidualDiTConfig(backbone=DIT_SIZES["XS"])
    assert head.VARIANTS == ("velocity", "velocity/endpoint", "sample", "sample/endpoint", "regressor")
    for variant in head.VARIANTS:
        config = head.variant_config(base, variant)
        config.validate()
        if variant == "regressor":
            assert config == base
        else:
            prediction, _, loss = variant.partition("/")
            assert (config.prediction, config.flow_loss) == (prediction, loss or "velocity")
            assert config.tau_sampling == "uniform"
    early = head.variant_config(base, "sample/endpoint", (-1.0, 0.5))
    assert (early.tau_sampling, early.tau_logit_mean, early.tau_logit_std) == ("logit_normal", -1.0, 0.5)


def test_the_flows_mean_estimate_is_its_endpoint_at_tau_zero():
    torch.manual_seed(0)
    windows = OffsetPrior(grid_template(4, 4), 6).get_batch(torch.arange(6))
    # a fresh endpoint head points at 0 from any X_0 at tau = 0 (R_hat = 0)
    estimate = head.endpoint_at_zero(tiny("sample"), windows, 3, torch.Generator().manual_seed(0))
    assert estimate.shape == windows["prior_disp"].shape and torch.all(estimate == 0)
    # a fresh velocity head (v = 0) leaves X_0 where it is: the estimate is the draws' mean, times S
    net = tiny()
    estimate = head.endpoint_at_zero(net, windows, 1, torch.Generator().manual_seed(5))
    x0 = torch.randn(windows["prior_disp"].shape, generator=torch.Generator().manual_seed(5))
    free = (~windows["grasp_mask"])[:, None, :, None].float()
    assert torch.allclose(estimate, x0 * free * 4e-3)


def test_a_flow_learns_a_predictable_residual_and_its_mean_estimate_finds_it():
    torch.manual_seed(0)
    template = grid_template(4, 4)
    train, val = OffsetPrior(template, 32), OffsetPrior(template, 8)
    val_batch = val.get_batch(torch.arange(len(val)))
    net = tiny("sample", "endpoint")
    before = head.window_mse(val_batch, val_batch["prior_disp"])
    tcfg = TrainConfig(steps=200, batch_size=16, lr=3e-3, warmup_steps=10, weight_decay=0.0)

    def mean_error() -> dict:
        estimate = head.endpoint_at_zero(net, val_batch, 4, torch.Generator().manual_seed(1))
        return {"mean": head.window_mse(val_batch, val_batch["prior_disp"] + estimate)}

    curve = head.train_timed(net, train, tcfg, 120.0, 100, 0, lambda n, b: n.loss(b, b["prior_disp"])[0],
                             mean_error, max_steps=200, label="test")
    assert [p["step"] for p in curve] == [0, 100, 200]
    assert curve[0]["mean"] == pytest.approx(before)
    assert curve[-1]["mean"] < 0.2 * before


def test_bad_or_removed_variants_or_a_run_without_checkpoints_are_one_line_and_exit_2(tmp_path, capsys):
    for variants in ("velocity,noise", "preconditioned", "preconditioned/balanced"):
        assert head.main(["--variants", variants, "--run-dir", str(tmp_path)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: --variants") and "\n" not in err
    out = tmp_path / "r.md"
    assert head.main(["--config", "smoke", "--run-dir", str(tmp_path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and not out.exists()


def test_the_results_files_preamble_is_the_studys_and_records_the_removed_variants():
    """write_results replaces the text before the first section with the study's preamble: the results file keeps
    the removed variants' description because the preamble carries it."""
    text = (head.ROOT / "results" / "studies" / "flow-head.md").read_text()
    preamble = text[:text.find("<!-- section: ")]
    assert head.__doc__.split("\n\n    python")[0] in preamble
    assert " ".join(preamble.split()).endswith(head.REMOVED_VARIANTS)
    assert "preconditioned/balanced" in text  # their sections stay
