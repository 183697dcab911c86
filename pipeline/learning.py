"""Learning curves of a run's trained models, read back from `checkpoints/<kind>/metrics.jsonl` and `last.pt`.

What a reader needs to judge whether a model trained: its training and validation loss against step and against
training minutes, its rollout error on validation episodes beside Hold-still's (the trainer's rollout probe), the
prior's one-step error beside Hold-still's and Constant-velocity's, and whether the validation loss is flat over the
last fifth of the run (a plateau) or still falling (more budget would help).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

KINDS = ("prior", "residual", "ddpm")
MODEL_LABELS = {"prior": "GNN-Only (mesh prior)", "residual": "Residual DiT", "ddpm": "DiT-DDPM"}
PLATEAU_FRACTION = 0.2   # "the last fifth of its training"
PLATEAU_TOLERANCE = 0.05  # flat: the validation loss moved by at most 5 % over it


@dataclass
class Curves:
    """One model's logged records, split by kind of record."""

    kind: str
    train: list[dict] = field(default_factory=list)      # records with "loss"
    val: list[dict] = field(default_factory=list)        # records with "val_loss"
    checkpoint: dict = field(default_factory=dict)       # step, scheduled_steps, train_seconds, finished, ...

    def val_key(self) -> str:
        """The validation loss of the weights that are exported: the EMA's when kept."""
        return "val_loss_ema" if self.val and "val_loss_ema" in self.val[-1] else "val_loss"

    def probe_key(self) -> str | None:
        keys = [k for k in (self.val[-1] if self.val else {}) if k.startswith("probe_rollout")]
        return keys[0] if keys else None


def read_curves(run_dir: Path, kind: str) -> Curves | None:
    """The curves of `kind`, or None if the stage never logged."""
    from pipeline.checkpoint import load_file

    d = Path(run_dir) / "checkpoints" / kind
    path = d / "metrics.jsonl"
    if not path.is_file():
        return None
    curves = Curves(kind)
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        record = json.loads(line)
        if "loss" in record:
            curves.train.append(record)
        elif "val_loss" in record:
            curves.val.append(record)
    if (d / "last.pt").is_file():
        ckpt = load_file(d / "last.pt")
        curves.checkpoint = {k: ckpt.get(k) for k in ("step", "scheduled_steps", "train_seconds", "finished",
                                                      "init_from")}
        curves.checkpoint["batch_size"] = (ckpt.get("train_config") or {}).get("batch_size")
    return curves


def plateau(curves: Curves) -> dict:
    """Relative change of the (EMA) validation loss over the last fifth of the steps logged.

    `flat` when it moved by at most PLATEAU_TOLERANCE; `falling` tells the direction. None when fewer than two
    validations fall inside the run (the curve cannot say)."""
    if len(curves.val) < 2:
        return {"flat": None, "change": None, "from_step": None, "to_step": None}
    key = curves.val_key()
    last = curves.val[-1]
    start_step = (1.0 - PLATEAU_FRACTION) * last["step"]
    earlier = [r for r in curves.val if r["step"] <= start_step]
    ref = earlier[-1] if earlier else curves.val[0]
    change = (last[key] - ref[key]) / abs(ref[key]) if ref[key] else float("nan")
    return {"flat": abs(change) <= PLATEAU_TOLERANCE, "change": change, "falling": change < 0,
            "from_step": ref["step"], "to_step": last["step"]}


def summary(curves: Curves) -> dict:
    """The numbers the report states for one model."""
    ckpt = curves.checkpoint
    out = {"kind": curves.kind, "label": MODEL_LABELS[curves.kind], "steps": ckpt.get("step"),
           "scheduled_steps": ckpt.get("scheduled_steps"), "finished": ckpt.get("finished"),
           "train_minutes": None if ckpt.get("train_seconds") is None else ckpt["train_seconds"] / 60.0,
           "batch_size": ckpt.get("batch_size"), "plateau": plateau(curves)}
    if curves.val:
        last = curves.val[-1]
        out["val_loss"] = last[curves.val_key()]
        probe = curves.probe_key()
        if probe is not None:
            out["probe"] = {"key": probe, "model": last[probe], "hold": last.get(probe.replace("probe_", "probe_hold_"))}
        if "val_step_rmse_m_ema" in last or "val_step_rmse_m" in last:
            sfx = "_ema" if "val_step_rmse_m_ema" in last else ""
            out["step_rmse_m"] = {"model": last[f"val_step_rmse_m{sfx}"], "hold": last.get(f"val_hold_step_rmse_m{sfx}"),
                                  "cv": last.get(f"val_cv_step_rmse_m{sfx}")}
    return out


def run_curves(run_dir: Path) -> dict[str, Curves]:
    return {kind: c for kind in KINDS if (c := read_curves(run_dir, kind)) is not None}
