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

from sfm_pseudo.errors import InputError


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
        return (
            torch.device("cuda", self.local_rank) if self.backend == "nccl" else torch.device("cpu")
        )

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()

    def mean(self, values: dict[str, float]) -> dict[str, float]:
        """The mean of each value over the processes (every process gets the result)."""
        if not self.enabled or not values:
            return values
        keys = sorted(values)
        t = torch.tensor(
            [values[k] for k in keys], dtype=torch.float64, device=self.collective_device
        )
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


def check_device(name: str) -> torch.device:
    """The torch device `name`, or InputError naming --device when it is not one or this
    machine does not have it (before any work, not as a traceback in the first step)."""
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as exc:
        raise InputError(
            "device", name, f"not a torch device ({str(exc).splitlines()[0][:120]})"
        ) from None
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise InputError(
                "device",
                name,
                "CUDA is not available on this machine (this torch build or driver)",
            )
        if device.index is not None and device.index >= count:
            raise InputError("device", name, f"this machine has {count} CUDA device(s)")
    elif device.type == "mps" and not torch.backends.mps.is_available():
        raise InputError("device", name, "MPS is not available on this machine")
    elif device.type not in ("cpu", "cuda", "mps"):
        raise InputError("device", name, "unsupported device type (cpu, cuda or mps)")
    return device
