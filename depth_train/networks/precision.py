"""Mixed precision: bf16 autocast of the convolutions and attention, float32 everywhere else."""

from __future__ import annotations

import torch


def autocast(x: torch.Tensor, precision: str):
    """bf16 autocast on x's device (AMX / AVX512-BF16 CPUs, Ampere+ GPUs), or nothing for fp32."""
    return torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=precision == "bf16")
