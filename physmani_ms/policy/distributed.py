"""Data-parallel training across processes, as ``torchrun`` launches them: NCCL on CUDA (one GPU
per process, ``cuda:LOCAL_RANK``), gloo on CPU.

Every rank draws the same global batch (indices and noise, from the same seeded generator) and
trains on its contiguous share of its rows; DistributedDataParallel averages the gradients, so a
step on W ranks is a step of one process on the union batch. Rank 0 alone writes the run's files.
Without ``torchrun`` (no ``WORLD_SIZE`` > 1 in the environment) it is one process.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class Ranks:
    rank: int
    world: int
    device: torch.device

    @property
    def main(self) -> bool:
        return self.rank == 0

    def rows(self, batch_size: int) -> slice:
        """This rank's rows of a global batch."""
        share = batch_size // self.world
        return slice(self.rank * share, (self.rank + 1) * share)

    def barrier(self) -> None:
        if self.world > 1:
            dist.barrier()

    def mean(self, values: list[float]) -> list[float]:
        """``values`` averaged over the ranks (each rank's are means over its equal share)."""
        if self.world == 1:
            return values
        total = torch.tensor(values, dtype=torch.float64)
        dist.all_reduce(total)
        return (total / self.world).tolist()

    def wrap(self, model: torch.nn.Module) -> torch.nn.Module:
        """``model`` in DistributedDataParallel across the ranks (itself in one process)."""
        if self.world == 1:
            return model
        ids = [self.device.index] if self.device.type == "cuda" else None
        return torch.nn.parallel.DistributedDataParallel(model, device_ids=ids)


def start(batch_size: int) -> Ranks:
    """Join the ``torchrun`` process group if there is one; a one-line error if the global
    ``batch_size`` does not split evenly over the ranks."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    cuda = torch.cuda.is_available()
    if world == 1:
        return Ranks(0, 1, torch.device("cuda" if cuda else "cpu"))
    if batch_size % world:
        raise ValueError(f"batch size {batch_size} does not split over {world} ranks; allowed: a multiple of {world}")
    if cuda:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")
    if not dist.is_initialized():
        dist.init_process_group("nccl" if cuda else "gloo")
    return Ranks(dist.get_rank(), dist.get_world_size(), device)


def stop(ranks: Ranks) -> None:
    if ranks.world > 1 and dist.is_initialized():
        dist.destroy_process_group()
