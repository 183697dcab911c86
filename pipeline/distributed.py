"""torch.distributed set-up for every way ranks get started: torchrun (one or many nodes), SLURM (srun), or none.

NCCL on CUDA, gloo on CPU. One process per GPU; rank 0 logs and writes checkpoints. Everything here degrades to a
no-op for a single process so the trainer has one code path.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class LaunchEnv:
    """Where this process sits among the ranks, as a launcher described it in the environment."""

    rank: int
    local_rank: int
    world_size: int
    master_addr: str
    master_port: int


@dataclass(frozen=True)
class DistContext:
    """The process group this process joined (world_size 1 = plain single process) and its device."""

    rank: int
    local_rank: int
    world_size: int
    device: torch.device

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def _env_int(env: Mapping[str, str], name: str) -> int:
    try:
        return int(env[name])
    except ValueError:
        raise ValueError(f"environment variable {name}={env[name]!r} is not an integer") from None


def detect_launch_env(env: Mapping[str, str] | None = None) -> LaunchEnv | None:
    """Rank layout from torchrun (RANK, LOCAL_RANK, WORLD_SIZE, MASTER_ADDR, MASTER_PORT) or SLURM
    (SLURM_PROCID, SLURM_LOCALID, SLURM_NTASKS); None when this is a lone process.

    torchrun wins over SLURM, so `srun torchrun ...` (one task per node, torchrun spawning the GPUs) works too.
    """
    env = os.environ if env is None else env
    if "RANK" in env and "WORLD_SIZE" in env:
        rank, world = _env_int(env, "RANK"), _env_int(env, "WORLD_SIZE")
        local = _env_int(env, "LOCAL_RANK") if "LOCAL_RANK" in env else rank
    elif "SLURM_PROCID" in env and "SLURM_NTASKS" in env:
        rank, world = _env_int(env, "SLURM_PROCID"), _env_int(env, "SLURM_NTASKS")
        local = _env_int(env, "SLURM_LOCALID") if "SLURM_LOCALID" in env else 0
    else:
        return None
    if world <= 1:
        return None
    if not 0 <= rank < world:
        raise ValueError(f"rank {rank} is outside world size {world}")
    addr = env.get("MASTER_ADDR") or env.get("SLURM_LAUNCH_NODE_IPADDR")
    if not addr:
        raise ValueError("MASTER_ADDR is not set: export the address of rank 0's node for a multi-process run")
    port = _env_int(env, "MASTER_PORT") if "MASTER_PORT" in env else 29500
    return LaunchEnv(rank=rank, local_rank=local, world_size=world, master_addr=addr, master_port=port)


def use_tensor_cores(device: torch.device) -> None:
    """On CUDA let float32 matmuls run on TF32 tensor cores (as DiT's reference training does; cuDNN already
    does by default). What stays float32 here is the mesh prior outside autocast (its rollouts for the residual
    stage, the sweep and evaluation); TF32's 10-bit mantissa is far below that model's error. The CPU is left as it
    is."""
    if device.type == "cuda":
        torch.set_float32_matmul_precision("high")


def init_distributed(device: str = "cpu", env: Mapping[str, str] | None = None) -> DistContext:
    """Join the process group the launcher set up (if any) and pick this rank's device.

    device "cuda" becomes cuda:<local_rank>; the backend is NCCL for CUDA and gloo for CPU.
    """
    launch = detect_launch_env(env)
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} requested but CUDA is not available")
    use_tensor_cores(dev)
    if launch is None:
        return DistContext(rank=0, local_rank=0, world_size=1, device=dev)
    if dev.type == "cuda":
        dev = torch.device("cuda", launch.local_rank % torch.cuda.device_count())
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        # Multicast (NVLS) must stay off on the lent machines; harmless elsewhere.
        os.environ.setdefault("NCCL_NVLS_ENABLE", "0")
        dist.init_process_group(
            backend="nccl" if dev.type == "cuda" else "gloo",
            init_method=f"tcp://{launch.master_addr}:{launch.master_port}",
            rank=launch.rank, world_size=launch.world_size,
            device_id=dev if dev.type == "cuda" else None,
        )
    return DistContext(rank=launch.rank, local_rank=launch.local_rank, world_size=launch.world_size, device=dev)


def cleanup_distributed() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


# ------------------------------------------------------------------------------------------------
#                                      Collectives (no-ops for one process)
# ------------------------------------------------------------------------------------------------

def all_reduce_mean(values: torch.Tensor, ctx: DistContext) -> torch.Tensor:
    """The mean of `values` over the ranks (in place for several ranks)."""
    if ctx.enabled:
        dist.all_reduce(values, op=dist.ReduceOp.SUM)
        values /= ctx.world_size
    return values


def all_gather_objects(obj: Any, ctx: DistContext) -> list[Any]:
    """[obj of rank 0, obj of rank 1, ...] on every rank."""
    if not ctx.enabled:
        return [obj]
    out: list[Any] = [None] * ctx.world_size
    dist.all_gather_object(out, obj)
    return out


def broadcast_object(obj: Any, ctx: DistContext) -> Any:
    """Rank 0's `obj` on every rank."""
    if not ctx.enabled:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def barrier(ctx: DistContext) -> None:
    if ctx.enabled:
        dist.barrier()


def cpu_model() -> str:
    """The CPU's model name and logical core count, e.g. "Intel(R) Xeon(R) Processor (16 logical cores)"."""
    import platform
    import re
    from pathlib import Path

    try:
        match = re.search(r"^model name\s*:\s*(.+)$", Path("/proc/cpuinfo").read_text(), re.MULTILINE)
        name = match.group(1).strip() if match else platform.machine()
    except OSError:
        name = platform.processor() or platform.machine()
    return f"{name} ({os.cpu_count()} logical cores)"


def device_name(device: torch.device) -> str:
    """The one name of a device in run records and results files: the CUDA card's name as CUDA reports it (e.g.
    "NVIDIA H100 80GB HBM3"), or the CPU's model and core count (`cpu_model`)."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return cpu_model()
