"""Data-parallel training with ``torch.distributed`` (DDP), launched by ``torchrun``.

``torchrun --nproc_per_node 2 -m pointenet train ...`` (or the ``pointenet`` script) starts one
process per rank; :func:`init_distributed` reads the ``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK``
variables torchrun sets and joins the process group (gloo on CPU, NCCL on CUDA).

How a global batch is split: every rank draws the *same* shuffled order and the same augmentation
from the shared seed, reads the whole global batch of ``train.batch_size`` shapes, and keeps its
contiguous ``batch_size / world_size`` rows (:func:`shard_rows`) before the forward pass. The
expensive part (forward, backward) is split; the sample order, the augmentation and — with
``train.sync_bn: true`` — the batch-norm statistics are exactly those of one process with the
same seed and batch size, so a distributed run reproduces a single-process run up to float
rounding (test ``test_ddp_matches_single_process``). Gradients are averaged by DDP; the training
loss and accuracy are summed over ranks; validation, logging and checkpoints happen on rank 0.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistInfo:
    """Where this process stands: ``rank`` of ``world`` processes, ``local_rank`` on its node."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device: torch.device) -> DistInfo:
    """Join the process group torchrun describes in the environment; single process otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    info = DistInfo(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return info


def shard_rows(batch_size: int, info: DistInfo) -> slice:
    """This rank's rows of a global batch of ``batch_size``; all ranks get the same number."""
    if batch_size % info.world:
        raise ValueError(f"train.batch_size={batch_size} must be divisible by the number of "
                         f"processes ({info.world}) in distributed training")
    n = batch_size // info.world
    return slice(info.rank * n, (info.rank + 1) * n)


def all_reduce_sum(values: list[float], info: DistInfo) -> list[float]:
    """Element-wise sum of ``values`` over the ranks (unchanged with one process)."""
    if not info.enabled:
        return values
    t = torch.tensor(values, dtype=torch.float64)
    dist.all_reduce(t)
    return t.tolist()


def broadcast_from_main(obj: Any, info: DistInfo) -> Any:
    """Rank 0's ``obj`` on every rank (unchanged with one process)."""
    if not info.enabled:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def barrier(info: DistInfo) -> None:
    if info.enabled:
        dist.barrier()


def shutdown_distributed(info: DistInfo) -> None:
    """Leave the process group once every rank is done (a process exiting with gloo's threads
    still running aborted now and then: "terminate called without an active exception")."""
    if info.enabled and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()
