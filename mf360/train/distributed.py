"""DistributedDataParallel plumbing: who am I, process-group set-up, sum-reductions.

`torchrun --nproc-per-node N -m mf360 train ...` sets RANK, WORLD_SIZE, LOCAL_RANK and
MASTER_ADDR/PORT; the CLI reads them (`DistContext.from_env(os.environ)`), the library never does.
NCCL on GPU, gloo on CPU.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistContext:
    """This process's place in the job.

    Attributes:
        rank: global rank, 0 .. world_size - 1; only rank 0 writes files.
        world_size: number of processes.
        local_rank: rank within the node (selects the GPU).
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @classmethod
    def from_env(cls, environ: Mapping[str, str]) -> DistContext:
        """From torchrun's variables; a single process when they are absent."""
        world = int(environ.get("WORLD_SIZE", "1"))
        rank = int(environ.get("RANK", "0"))
        local = int(environ.get("LOCAL_RANK", str(rank)))
        if world < 1 or not 0 <= rank < world:
            raise ValueError(f"inconsistent torchrun environment: RANK={rank}, WORLD_SIZE={world}")
        return cls(rank, world, local)


def resolve_device(kind: str, ctx: DistContext) -> torch.device:
    """ "auto" | "cpu" | "cuda" | "mps" -> a device; with several processes on CUDA, GPU `local_rank`."""
    if kind == "auto":
        kind = "cuda" if torch.cuda.is_available() else "cpu"
    if kind == "cuda":
        if not torch.cuda.is_available():
            raise ValueError("--device cuda, but torch sees no CUDA device")
        return torch.device("cuda", ctx.local_rank % torch.cuda.device_count())
    if kind == "mps":
        if not torch.backends.mps.is_available():
            raise ValueError("--device mps, but torch sees no MPS device")
        return torch.device("mps")
    if kind != "cpu":
        raise ValueError(f"unknown device {kind!r}")
    return torch.device("cpu")


def init_process_group(
    ctx: DistContext, device: torch.device, init_method: str | None = None
) -> bool:
    """Join the process group when there are several processes; True if this call created it.

    Uses torchrun's `env://` rendezvous unless `init_method` (e.g. "tcp://127.0.0.1:PORT") is given.
    """
    if not ctx.distributed or dist.is_initialized():
        return False
    backend = "nccl" if device.type == "cuda" else "gloo"
    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group(
        backend, init_method=init_method or "env://", rank=ctx.rank, world_size=ctx.world_size
    )
    return True


def destroy_process_group() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def all_reduce_sum(values: list[float], ctx: DistContext, device: torch.device) -> list[float]:
    """Sum each value over the ranks (float64); identity for one process."""
    if not ctx.distributed:
        return [float(v) for v in values]
    t = torch.tensor(values, dtype=torch.float64, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t.tolist()


def barrier(ctx: DistContext) -> None:
    if ctx.distributed and dist.is_initialized():
        dist.barrier()


def all_gather_floats(
    values: list[float], ctx: DistContext, device: torch.device
) -> list[list[float]]:
    """Every rank's `values` (float64), in rank order; `[values]` for one process."""
    local = torch.tensor(values, dtype=torch.float64)
    if not ctx.distributed:
        return [local.tolist()]
    gathered = [torch.zeros_like(local) for _ in range(ctx.world_size)]
    if device.type == "cuda":
        gathered = [g.to(device) for g in gathered]
        dist.all_gather(gathered, local.to(device))
    else:
        dist.all_gather(gathered, local)
    return [g.cpu().tolist() for g in gathered]
