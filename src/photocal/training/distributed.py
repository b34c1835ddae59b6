"""One training process of several under ``torchrun``, or the only one.

``torchrun --nproc-per-node N -m photocal.cli train ...`` starts N copies of ``photocal train``
and tells each its place through the environment (``RANK``, ``LOCAL_RANK``, ``WORLD_SIZE``);
they form one process group (gloo on CPU, nccl on CUDA) and PyTorch's
``DistributedDataParallel`` averages their gradients each step. Without ``torchrun`` the same
code runs alone, and every collective below is a no-op.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch

__all__ = ["Processes", "join", "leave", "resolve_device"]


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """``auto`` (a CUDA GPU where there is one, else the CPU), ``cpu``, ``cuda`` (this
    process's GPU under torchrun) or ``cuda:N``; a GPU that is not there is an error."""
    name = name.strip().lower()
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda" or name.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise ValueError(f"device {name!r}: this machine has no CUDA GPU (use cpu or auto)")
        index = local_rank if name == "cuda" else int(name.split(":", 1)[1])
        if index >= torch.cuda.device_count():
            raise ValueError(
                f"device {name!r}: GPU {index} asked, {torch.cuda.device_count()} present"
            )
        return torch.device("cuda", index)
    raise ValueError(f"device {name!r}: expected auto, cpu, cuda or cuda:N")


@dataclass(frozen=True)
class Processes:
    """This process's place among the training processes, and their collectives."""

    rank: int = 0
    world: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        """The process that validates, writes checkpoints and metrics, and shows progress."""
        return self.rank == 0

    def any(self, flag: bool) -> bool:
        """True on every process if ``flag`` is true on any (end an epoch together)."""
        if self.world == 1:
            return flag
        t = torch.tensor([int(flag)], device=self.device)
        torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.MAX)
        return bool(t.item())

    def main_says(self, flag: bool) -> bool:
        """The main process's ``flag`` on every process (its validation's stop decision)."""
        if self.world == 1:
            return flag
        t = torch.tensor([int(flag)], device=self.device)
        torch.distributed.broadcast(t, src=0)
        return bool(t.item())

    def barrier(self) -> None:
        if self.world > 1:
            torch.distributed.barrier()

    def check_same(self, module: torch.nn.Module) -> None:
        """Raise if the processes' copies of ``module`` differ (a broken gradient average)."""
        if self.world == 1:
            return
        with torch.no_grad():
            total = sum(p.double().sum() + p.double().abs().sum() for p in module.parameters())
        low = total.detach().reshape(1).to(self.device)
        high = low.clone()
        torch.distributed.all_reduce(low, op=torch.distributed.ReduceOp.MIN)
        torch.distributed.all_reduce(high, op=torch.distributed.ReduceOp.MAX)
        if not torch.equal(low, high):
            raise RuntimeError(
                f"the {self.world} training processes' weights differ "
                f"(checksums {low.item():.9g} to {high.item():.9g})"
            )

    def wrap(self, module: torch.nn.Module) -> torch.nn.Module:
        """``module`` under DistributedDataParallel (its weights made rank 0's), or as is."""
        if self.world == 1:
            return module
        from torch.nn.parallel import DistributedDataParallel

        ids = [self.device.index] if self.device.type == "cuda" else None
        return DistributedDataParallel(module, device_ids=ids)


def join(device: str) -> Processes:
    """Join the process group torchrun set up, if any, on ``device`` (see resolve_device)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    dev = resolve_device(device, local_rank)
    if world > 1:
        if dev.type == "cuda":
            torch.cuda.set_device(dev)
        if not torch.distributed.is_initialized():
            torch.distributed.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return Processes(rank, world, dev)


def leave(procs: Processes) -> None:
    """Leave the process group (the end of a distributed run)."""
    if procs.world > 1 and torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()
