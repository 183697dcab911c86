"""`mpd train <kind>`: train in this process, or relaunch through torchrun for several GPUs or nodes.

`--gpus` is the TOTAL number of GPUs; torchrun gets `--nproc_per_node gpus / nnodes`, so
`mpd train residual --gpus 16 --nnodes 2 --node_rank {0,1} --master_addr node0` runs unchanged on two 8-GPU nodes.
The ranks torchrun starts run `python -m pipeline.launch ...` (this module's `main`), which joins the process group
from torchrun's environment; a cluster launcher (srun) may start ranks directly with `mpd train` or the same module.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

from pipeline.checkpoint import MODEL_KINDS

# NVLink multicast (NVLS) must stay off on the lent multi-GPU machines.
CHILD_ENV = {"NCCL_NVLS_ENABLE": "0"}


def torchrun_argv(kind: str, config: str, overrides: list[str], run_dir: str | Path, gpus: int, nnodes: int = 1,
                  node_rank: int = 0, master_addr: str = "127.0.0.1", master_port: int = 29500,
                  resume: bool = False, cache_prior: bool = False, python: str = sys.executable,
                  init_from: str | Path | None = None, stop_after_s: float = 0.0, force: bool = False) -> list[str]:
    """The torchrun command line for `gpus` GPUs in total over `nnodes` nodes (pure: no side effects)."""
    if kind not in MODEL_KINDS:
        raise ValueError(f"unknown model kind {kind!r}; expected one of {', '.join(MODEL_KINDS)}")
    if nnodes < 1:
        raise ValueError(f"--nnodes must be >= 1, got {nnodes}")
    if gpus < 1:
        raise ValueError("--gpus must be >= 1 for a torchrun launch (it is the total over all nodes)")
    if gpus % nnodes:
        raise ValueError(f"--gpus {gpus} (total) is not divisible by --nnodes {nnodes}")
    if not 0 <= node_rank < nnodes:
        raise ValueError(f"--node_rank {node_rank} must be in [0, {nnodes})")
    argv = [
        python, "-m", "torch.distributed.run",
        "--nproc_per_node", str(gpus // nnodes), "--nnodes", str(nnodes), "--node_rank", str(node_rank),
        "--master_addr", master_addr, "--master_port", str(master_port),
        "-m", "pipeline.launch", kind, "--config", str(config), "--run-dir", str(run_dir),
    ]
    for item in [*overrides, 'device="cuda"']:  # last, so the GPUs win over a config's device = "cpu"
        argv += ["--set", item]
    if resume:
        argv.append("--resume")
    if force:
        argv.append("--force")
    if cache_prior:
        argv.append("--cache-prior")
    if init_from is not None:
        argv += ["--init-from", str(Path(init_from).resolve())]
    if stop_after_s:
        argv += ["--stop-after", repr(float(stop_after_s))]
    return argv


def train_command(kind: str, config: str, overrides: list[str], run_dir: Path | None = None, gpus: int = 0,
                  nnodes: int = 1, node_rank: int = 0, master_addr: str = "127.0.0.1", master_port: int = 29500,
                  resume: bool = False, extra: dict | None = None, force: bool = False) -> Path | None:
    """Train one stage; returns the exported checkpoint (None on a node that does not hold it).

    gpus = 0: this process on the config's device (or the ranks a cluster launcher started); gpus = 1: this process
    on cuda; gpus > 1 or nnodes > 1: torchrun with gpus / nnodes processes per node. An existing run of the stage
    is continued with `resume`, replaced with `force`, else refused (before any rank starts).
    """
    from pipeline.config import load_config, run_dir_for
    from pipeline.outputs import check_output_dir
    from pipeline.training_stages import (
        checkpoint_dir,
        checkpoint_path,
        claim_checkpoint_dir,
        train_stage,
    )

    extra = dict(extra or {})
    cache_prior = bool(extra.pop("cache_prior", False))
    init_from = extra.pop("init_from", None)
    stop_after_s = float(extra.pop("stop_after_s", 0.0) or 0.0)
    if extra:
        raise ValueError(f"unknown training options: {', '.join(sorted(extra))}")
    if gpus < 0:
        raise ValueError(f"--gpus must be >= 0, got {gpus}")
    if nnodes < 1:
        raise ValueError(f"--nnodes must be >= 1, got {nnodes}")
    overrides = list(overrides)
    if gpus == 1 and nnodes == 1:
        overrides.append('device="cuda"')
    cfg = load_config(config, overrides)  # fail on a bad config before starting any rank
    run = check_output_dir(run_dir_for(cfg, run_dir), "--run-dir").resolve()

    if gpus > 1 or nnodes > 1:
        argv = torchrun_argv(kind, config, overrides, run, gpus, nnodes, node_rank, master_addr, master_port,
                             resume=resume, cache_prior=cache_prior, init_from=init_from,
                             stop_after_s=stop_after_s, force=force)
        require_gpus(gpus // nnodes, gpus, nnodes)  # before torchrun: its failure is a page of tracebacks per rank
        claim_checkpoint_dir(checkpoint_dir(run, kind), kind, resume, force)  # refused before any rank starts
        rc = subprocess.run(argv, env={**os.environ, **CHILD_ENV}).returncode
        if rc != 0:
            raise SystemExit(rc)
        ckpt = checkpoint_path(run, kind)
        return ckpt if ckpt.exists() else None
    if gpus == 1:
        require_gpus(1, gpus, nnodes)
    return train_stage(cfg, run, kind, resume=resume, cache_prior=cache_prior, init_from=init_from,
                       stop_after_s=stop_after_s, force=force)


def require_gpus(per_node: int, gpus: int, nnodes: int) -> None:
    """ValueError (one line) unless this node has `per_node` CUDA devices visible."""
    import torch

    visible = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if visible < per_node:
        where = "this machine" if nnodes == 1 else f"each of the {nnodes} nodes (--gpus is the total)"
        have = "CUDA is not available" if visible == 0 else f"only {visible} GPU{'s' * (visible != 1)} visible"
        raise ValueError(f"--gpus {gpus} needs {per_node} GPU{'s' * (per_node != 1)} on {where}, but {have} here")


# ------------------------------------------------------------------------------------------------
#                                      Rank entry point (torchrun children)
# ------------------------------------------------------------------------------------------------

def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.launch", description="One training rank.")
    parser.add_argument("kind", choices=MODEL_KINDS)
    parser.add_argument("--config", required=True)
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--run-dir", required=True)
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--force", action="store_true")
    parser.add_argument("--cache-prior", action="store_true")
    parser.add_argument("--init-from", default=None)
    parser.add_argument("--stop-after", type=float, default=0.0)
    args = parser.parse_args(argv)

    from pipeline.config import load_config
    from pipeline.failures import failure_line
    from pipeline.training_stages import train_stage

    try:
        cfg = load_config(args.config, args.overrides)
        train_stage(cfg, Path(args.run_dir), args.kind, resume=args.resume, cache_prior=args.cache_prior,
                    init_from=args.init_from, stop_after_s=args.stop_after, force=args.force)
    except Exception as exc:
        if os.environ.get("MPD_DEBUG", "") not in ("", "0"):
            raise
        code, line = failure_line(exc)
        if int(os.environ.get("RANK", "0")) == 0:  # every rank hits the same error: one of them says it
            print(f"error: {line}", file=sys.stderr)
        return code
    return 0


if __name__ == "__main__":
    sys.exit(main())
