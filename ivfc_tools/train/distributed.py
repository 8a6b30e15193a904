"""DistributedDataParallel plumbing for the trainer: the process group from torchrun's environment, collectives
the loop needs, and ``ivfc train --ddp N`` (N local processes through ``torch.distributed.run``).

Launch: ``torchrun --nproc-per-node N -m ivfc_tools.train ARGS`` (any torchrun options: several nodes, a
rendezvous endpoint) or ``ivfc train --ddp N ARGS`` (one machine, ``torchrun --standalone``). Each process reads
RANK / WORLD_SIZE / LOCAL_RANK from the environment; the backend is NCCL on CUDA and gloo on CPU.
"""
from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist


@dataclass
class Dist:
    """This process's place in the run: rank, world size, local rank, its device, and whether we opened the
    process group (and close it)."""
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    owner: bool = False

    @property
    def main(self) -> bool:
        """Rank 0: the one process that writes config.json, log.jsonl and checkpoints."""
        return self.rank == 0

    def close(self) -> None:
        if self.owner and dist.is_initialized():
            dist.destroy_process_group()

    @contextlib.contextmanager
    def rank0_first(self):
        """Rank 0 runs the block first (e.g. fetching shards into the cache), the other ranks after it."""
        if self.world > 1 and not self.main:
            dist.barrier()
        yield
        if self.world > 1 and self.main:
            dist.barrier()

    def mean(self, values: torch.Tensor) -> torch.Tensor:
        """The ranks' mean of a float64 vector (itself with one process)."""
        if self.world == 1:
            return values
        v = values.to(self.device, torch.float64)
        dist.all_reduce(v)
        return (v / self.world).cpu()

    def any(self, flag: bool) -> bool:
        """True on every rank if ``flag`` is true on any."""
        if self.world == 1:
            return bool(flag)
        t = torch.tensor([int(flag)], device=self.device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item())

    def gather(self, obj) -> list:
        """Every rank's ``obj`` (picklable; exchanged between our own processes), in rank order."""
        if self.world == 1:
            return [obj]
        out = [None] * self.world
        dist.all_gather_object(out, obj)
        return out


def setup(device: str | None) -> Dist:
    """The process group of a torchrun launch (WORLD_SIZE > 1), joined here; a single process otherwise.
    device : 'cuda' / 'cpu' / None (CUDA if available); under DDP on CUDA each rank takes cuda:LOCAL_RANK."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if world <= 1:
        return Dist(device=dev)
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if dev.type == "cuda":
        dev = torch.device("cuda", local)
        torch.cuda.set_device(dev)
    owner = not dist.is_initialized()
    if owner:
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return Dist(dist.get_rank(), dist.get_world_size(), local, dev, owner)


def rank_seed(seed: int, rank: int) -> int:
    """Seed of rank r's global torch RNG (dropout, drop-path) under DDP; rank 0 keeps the one-process stream."""
    return int(np.random.SeedSequence([int(seed), int(rank), 0xD0]).generate_state(1)[0])


def wrap(model: torch.nn.Module, d: Dist) -> torch.nn.Module:
    """The model as the loop calls it: DDP-wrapped under a process group (BatchNorm synchronised across ranks on
    CUDA with SyncBatchNorm; torch's SyncBatchNorm has no CPU kernel, so gloo runs keep per-rank statistics)."""
    if d.world == 1:
        return model
    from torch.nn.parallel import DistributedDataParallel as DDP
    if d.device.type == "cuda":
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
        return DDP(model, device_ids=[d.device.index])
    return DDP(model)


def launch_local(nproc: int, argv: list[str]) -> int:
    """Run ``python -m ivfc_tools.train ARGV`` in ``nproc`` local processes (``torchrun --standalone``); the exit
    status (1 if any rank failed: each rank prints its own one-line error)."""
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError
    from torch.distributed.run import parse_args, run
    args = parse_args(["--standalone", "--nproc-per-node", str(int(nproc)), "--module", "ivfc_tools.train", *argv])
    try:
        run(args)
    except ChildFailedError:
        return 1
    return 0
