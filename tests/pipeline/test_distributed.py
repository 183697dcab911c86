"""DDP over gloo on 2 CPU processes equals one process on the same global batch; launcher env detection."""

from __future__ import annotations

import faulthandler
import socket

import pytest
import torch
import torch.multiprocessing as mp
from trainer_toy import ToyModel, ToyWindows

from pipeline.checkpoint import load_file
from pipeline.distributed import DistContext, cleanup_distributed, detect_launch_env, init_distributed
from pipeline.trainer import TrainConfig, train

CFG = TrainConfig(steps=3, batch_size=8, lr=1e-2, warmup_steps=1, log_every=1, val_every=3, val_batches=1,
                  ckpt_every=0, ema_decay=0.5, grad_clip=0.5)
META = {"kind": "prior", "config": {}, "template_hash": "h"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _model() -> ToyModel:
    torch.manual_seed(0)
    return ToyModel(noise=0.0, blocks=2)  # no per-rank noise: the two runs must see identical inputs


def _rank_main(rank: int, world: int, port: int, out_dir: str, cfg: TrainConfig = CFG) -> None:
    # a rank that aborts (once: SIGABRT, "terminate called without an active exception", not reproduced) then shows
    # where in Python it was
    faulthandler.enable()
    torch.set_num_threads(1)
    env = {"RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": str(world),
           "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)}
    ctx = init_distributed("cpu", env=env)
    assert ctx.enabled and ctx.rank == rank
    try:
        model = _model()
        if rank == 1:  # DDP broadcasts rank 0's initial weights; a different init here must not matter
            torch.nn.init.zeros_(model.net[0].weight)
        train(model, ToyWindows(), ToyWindows(num=16, seed=1), cfg, out_dir, ctx=ctx, seed=4, meta=META,
              progress=False)
    finally:
        cleanup_distributed()



@pytest.mark.parametrize("compiled", [False, True], ids=["eager", "compiled-blocks"])
def test_gloo_two_ranks_equal_one_process(tmp_path, compiled):
    # compiled: each rank compiles its model's blocks in place inside the DDP wrap (cfg.compile, scope "blocks")
    cfg = TrainConfig(**{**CFG.__dict__, "compile": compiled})
    mp.spawn(_rank_main, args=(2, _free_port(), str(tmp_path / "ddp"), cfg), nprocs=2, join=True)
    single = DistContext(rank=0, local_rank=0, world_size=1, device=torch.device("cpu"))
    train(_model(), ToyWindows(), ToyWindows(num=16, seed=1), cfg, tmp_path / "one", ctx=single, seed=4, meta=META,
          progress=False)
    ddp, one = load_file(tmp_path / "ddp" / "last.pt"), load_file(tmp_path / "one" / "last.pt")
    for key in ("model", "ema"):
        for name, value in one[key].items():
            if value.is_floating_point():
                torch.testing.assert_close(ddp[key][name], value, rtol=1e-5, atol=1e-6, msg=f"{key}.{name}")
    assert ddp["step"] == one["step"] == 3
    # the weights moved (the comparison is not between two untouched initialisations)
    assert not torch.allclose(one["model"]["net.0.weight"], _model().state_dict()["net.0.weight"])


def test_detect_torchrun_env():
    env = {"RANK": "9", "LOCAL_RANK": "1", "WORLD_SIZE": "16", "MASTER_ADDR": "node0", "MASTER_PORT": "29501"}
    launch = detect_launch_env(env)
    assert (launch.rank, launch.local_rank, launch.world_size, launch.master_addr, launch.master_port) == (
        9, 1, 16, "node0", 29501)


def test_detect_slurm_env():
    env = {"SLURM_PROCID": "11", "SLURM_LOCALID": "3", "SLURM_NTASKS": "16", "MASTER_ADDR": "n1"}
    launch = detect_launch_env(env)
    assert (launch.rank, launch.local_rank, launch.world_size, launch.master_port) == (11, 3, 16, 29500)
    # torchrun inside an srun allocation: torchrun's variables win
    both = {**env, "RANK": "2", "LOCAL_RANK": "2", "WORLD_SIZE": "8"}
    assert detect_launch_env(both).world_size == 8


def test_single_process_and_bad_env():
    assert detect_launch_env({}) is None
    assert detect_launch_env({"SLURM_PROCID": "0", "SLURM_NTASKS": "1"}) is None  # a 1-task allocation
    assert init_distributed("cpu", env={}).world_size == 1
    with pytest.raises(ValueError, match="MASTER_ADDR"):
        detect_launch_env({"RANK": "0", "WORLD_SIZE": "2"})
    with pytest.raises(ValueError, match="WORLD_SIZE"):
        detect_launch_env({"RANK": "0", "WORLD_SIZE": "two", "MASTER_ADDR": "x"})


def test_tensor_cores_on_cuda_only():
    from pipeline.distributed import use_tensor_cores

    before = torch.get_float32_matmul_precision()
    try:
        torch.set_float32_matmul_precision("highest")
        use_tensor_cores(torch.device("cpu"))
        assert torch.get_float32_matmul_precision() == "highest"
        use_tensor_cores(torch.device("cuda", 0))  # the setting needs no GPU
        assert torch.get_float32_matmul_precision() == "high"
    finally:
        torch.set_float32_matmul_precision(before)
