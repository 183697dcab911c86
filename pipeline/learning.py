"""Learning curves of a run's trained models, read back from `checkpoints/<kind>/metrics.jsonl` and `last.pt`.

What a reader needs to judge whether a model trained: its training and validation loss against step and against
training minutes, its rollout error on validation episodes beside Hold-still's (the trainer's rollout probe), the
prior's one-step error beside Hold-still's and Constant-velocity's, and whether the validation loss is flat over the
last fifth of the run (a plateau) or still falling (more budget would help).

A warm-started model (`--init-from`, train_<kind>.init_from) counts its origin's steps and training minutes in its
totals (its checkpoint's "origin", pipeline.training_stages.origin_record); the plateau stays measured on its own
curve.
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
    origin: dict | None = None                           # what a warm start began from (origin_record), else None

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
    curves = records_to_curves(kind, [json.loads(line) for line in path.read_text().splitlines() if line.strip()])
    if (d / "last.pt").is_file():
        ckpt = load_file(d / "last.pt")
        curves.checkpoint = {k: ckpt.get(k) for k in ("step", "scheduled_steps", "train_seconds", "finished",
                                                      "init_from")}
        curves.checkpoint["batch_size"] = (ckpt.get("train_config") or {}).get("batch_size")
        curves.origin = ckpt.get("origin")
    return curves


def records_to_curves(kind: str, records: list[dict], step_offset: int = 0, seconds_offset: float = 0.0) -> Curves:
    """The training and validation records of a metrics log, their steps and training seconds shifted by the
    offsets (a warm start's curve drawn after its origin's)."""
    curves = Curves(kind)
    for record in records:
        shifted = {**record, "step": record["step"] + step_offset}
        if "train_s" in record:
            shifted["train_s"] = record["train_s"] + seconds_offset
        if "loss" in record:
            curves.train.append(shifted)
        elif "val_loss" in record:
            curves.val.append(shifted)
    return curves


def warm_start_offset(curves: Curves) -> tuple[int, float]:
    """(steps, training seconds) before this run's step 0: its origin's, summed over the origin's own warm starts;
    (0, 0.0) for a run from scratch."""
    o = curves.origin or {}
    return int(o.get("total_steps", 0)), float(o.get("total_train_seconds", 0.0))


def origin_nodes(origin: dict | None):
    """The records of a warm-start chain (pipeline.training_stages.origin_record): the one a run started from first,
    then the one that started from (its "origin"), ..."""
    while origin:
        yield origin
        origin = origin.get("origin")


def origin_chain(origin: dict) -> list[str]:
    """The files of a warm-start chain, the one a run started from first."""
    return [str(node.get("path")) for node in origin_nodes(origin)]


def with_origin(curves: Curves) -> Curves:
    """The origin's logged curve (where its checkpoint kept it) followed by this run's, on one axis of steps and
    training seconds from the start of the chain: what the learning-curve figure draws. The run itself unchanged
    when it started from scratch."""
    o = curves.origin
    if not o:
        return curves
    steps, seconds = warm_start_offset(curves)
    joined = Curves(curves.kind, checkpoint=curves.checkpoint, origin=o)
    if o.get("curve"):
        before = records_to_curves(curves.kind, o["curve"], steps - o["step"], seconds - o["train_seconds"])
        joined.train += before.train
        joined.val += before.val
    own = records_to_curves(curves.kind, curves.train + curves.val, steps, seconds)
    joined.train += own.train
    joined.val += own.val
    return joined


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
    own = None if ckpt.get("train_seconds") is None else ckpt["train_seconds"] / 60.0
    before_steps, before_seconds = warm_start_offset(curves)
    out = {"kind": curves.kind, "label": MODEL_LABELS[curves.kind], "steps": ckpt.get("step"),
           "scheduled_steps": ckpt.get("scheduled_steps"), "finished": ckpt.get("finished"),
           "train_minutes": None if own is None else own + before_seconds / 60.0,  # the origin's included
           "own_train_minutes": own, "batch_size": ckpt.get("batch_size"), "plateau": plateau(curves),
           "warm_start": None}
    if curves.origin:
        out["warm_start"] = {"path": curves.origin["path"], "sha256": curves.origin.get("sha256"),
                             "steps": before_steps,
                             "train_minutes": before_seconds / 60.0, "chain": origin_chain(curves.origin),
                             "other_data": list(curves.origin.get("other_data") or [])}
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
