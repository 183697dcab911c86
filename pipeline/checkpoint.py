"""Checkpoints: atomic writes, `weights_only=True` loads, and refusal of the wrong model kind or template.

Two files per stage in `runs/<name>/checkpoints/<kind>/`:
- `last.pt`   the exported model: `model` (state dict, optionally bf16), `ema` (if kept), `config` (the experiment
              config as a dict), `normalizers`, `step`, `template_hash`, `kind`, `seed`, `finished`, and for a
              warm start `init_from` and `origin` (what it began from: pipeline.training_stages.origin_record).
- `resume.pt` everything an exact resume needs: float32 `model` and `ema`, `optimizer`, `scheduler`, per-rank `rng`
              states, `step`. Kept apart so the exported file stays small (optimizer moments are 2x the weights).
"""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

from clothsim.fileio import write_atomically

MODEL_KINDS = ("prior", "residual", "ddpm")


def save_atomic(obj: Any, path: str | Path) -> Path:
    """torch.save to a temp file in the same directory, then os.replace: a crash never leaves half a file.

    torch.save writes through an open Python file, so a failed write surfaces as the OSError behind it (no space
    left, file-size limit) rather than the zip writer's "unexpected pos" RuntimeError, which never says why."""

    def save(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            try:
                torch.save(obj, fh)
            except RuntimeError as exc:
                if isinstance(exc.__context__, OSError):
                    raise exc.__context__ from None
                raise

    return write_atomically(path, save)


def load_file(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """torch.load with weights_only=True (no pickled code runs); every failure is one line naming the path."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    size = path.stat().st_size
    if size == 0:
        raise ValueError(f"{path} is empty (0 bytes): not a checkpoint")
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; anything else is not one of ours
        with open(path, "rb") as fh:
            zip_start = fh.read(4) == b"PK\x03\x04"
        if zip_start:  # the archive's directory sits at its end: a cut-off write loses it
            raise ValueError(f"checkpoint {path} is unreadable: truncated or damaged ({size:,} bytes)")
        raise ValueError(f"{path} is not a checkpoint (not a torch.save archive; {size:,} bytes)")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError:  # weights_only refused an object that is not tensors / plain containers
        raise ValueError(f"checkpoint {path} holds objects other than weights; refusing to unpickle it") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile) as exc:  # truncated or damaged archive
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"checkpoint {path} is unreadable: {reason}") from None
    if not isinstance(ckpt, dict):
        raise ValueError(f"{path} is not a checkpoint (holds a {type(ckpt).__name__}, not a dict)")
    return ckpt


def check_checkpoint(ckpt: dict, path: str | Path, kind: str, template_hash: str | None) -> None:
    """ValueError (one line) unless `ckpt` is a `kind` checkpoint trained on the template with `template_hash`."""
    got_kind = ckpt.get("kind")
    if got_kind != kind:
        raise ValueError(f"checkpoint {path} holds a {got_kind!r} model, expected {kind!r}")
    got_hash = ckpt.get("template_hash")
    if template_hash is not None and got_hash != template_hash:
        raise ValueError(f"checkpoint {path} was trained on template {str(got_hash)[:12]}..., "
                         f"this data uses template {template_hash[:12]}...")


def load_model_checkpoint(path: str | Path, kind: str, template_hash: str | None,
                          map_location: str | torch.device = "cpu") -> dict:
    """Load an exported checkpoint and refuse a different model kind or template."""
    if kind not in MODEL_KINDS:
        raise ValueError(f"unknown model kind {kind!r}; expected one of {', '.join(MODEL_KINDS)}")
    ckpt = load_file(path, map_location)
    check_checkpoint(ckpt, path, kind, template_hash)
    return ckpt


def state_dict_to(state: dict[str, torch.Tensor], dtype: torch.dtype | None,
                  cast_keys: set[str] | None = None) -> dict[str, torch.Tensor]:
    """A CPU copy of a state dict; floating tensors cast to `dtype` when given (bf16 export). `cast_keys` limits the
    cast to those entries (the parameters): buffers such as normalizer statistics keep their precision."""
    out = {}
    for k, v in state.items():
        v = v.detach().to("cpu")
        if dtype is not None and v.is_floating_point() and (cast_keys is None or k in cast_keys):
            v = v.to(dtype)
        out[k] = v.clone()
    return out
