"""Data-parallel training under torchrun: the process group, the rank, and the few collectives
the trainer needs.

torchrun (or any launcher that sets WORLD_SIZE, RANK and LOCAL_RANK) starts one process per
device; each joins the group here, gloo on the CPU and NCCL on CUDA. Without those variables
everything is a no-op and training runs in the one process.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class Distributed:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str = "gloo"  # nccl (CUDA) or gloo (CPU)

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0 writes the run folder (config, checkpoints, history) and shows progress."""
        return self.rank == 0

    def device(self, name: str) -> torch.device:
        """`cuda` becomes this process's GPU (cuda:LOCAL_RANK); other names stay as given."""
        if name == "cuda" and self.enabled:
            return torch.device("cuda", self.local_rank)
        return torch.device(name)

    @property
    def collective_device(self) -> torch.device:
        """Where tensors of a collective must live: NCCL reduces only CUDA tensors (this
        process's GPU), gloo CPU tensors."""
        return torch.device("cuda", self.local_rank) if self.backend == "nccl" else torch.device("cpu")

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()

    def mean(self, values: dict[str, float]) -> dict[str, float]:
        """The mean of each value over the processes (every process gets the result)."""
        if not self.enabled or not values:
            return values
        keys = sorted(values)
        t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=self.collective_device)
        dist.all_reduce(t)
        return {k: float(v) / self.world_size for k, v in zip(keys, t)}


def init_distributed(device: str) -> Distributed:
    """Join the process group that the launcher describes in the environment (once)."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return Distributed()
    backend = "nccl" if device.startswith("cuda") else "gloo"
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if backend == "nccl":
        torch.cuda.set_device(local_rank)  # NCCL's collectives run on the current device
    if not dist.is_initialized():
        dist.init_process_group(backend)
    return Distributed(dist.get_rank(), dist.get_world_size(), local_rank, backend)
