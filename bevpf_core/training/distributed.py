"""Training on several processes with PyTorch's `DistributedDataParallel`, as `torchrun` launches it.

torchrun starts one process per device (per GPU, or several on a CPU host) and tells each its place in
environment variables: `RANK` (0 … W − 1 over all nodes), `LOCAL_RANK` (its index on this node),
`WORLD_SIZE` (W), `LOCAL_WORLD_SIZE`, and `MASTER_ADDR` / `MASTER_PORT` of the rendezvous.
`DistributedContext.from_environment` reads them; `process_group` joins the group they describe (NCCL
on CUDA devices, gloo on CPUs). Without them, or with `WORLD_SIZE=1`, the run is one process and
nothing here communicates.

Convention: the global batch `training.batch_size` is one optimiser step whatever W is. Every rank
draws the same epoch permutation; rank r takes rows [r·b, (r + 1)·b) of each global batch, b =
batch_size / W (`GlobalBatchSampler`), and `gather_rows` concatenates the ranks' rows in rank order,
so the gathered batch is, row for row, the batch a single process would hold at that step.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TypeVar

import torch
import torch.distributed as dist
import torch.distributed._functional_collectives as funcol
from torch import Tensor
from torch.utils.data import Sampler

__all__ = [
    "DistributedContext",
    "GlobalBatchSampler",
    "barrier",
    "broadcast_from_main",
    "gather_rows",
    "process_group",
]

T = TypeVar("T")


@dataclass(frozen=True)
class DistributedContext:
    """This process's place among the training processes; the defaults are a single process.

    Attributes:
        rank: index of the process over all nodes, 0 … world_size − 1; rank 0 writes the run's files.
        local_rank: index of the process on its node (its CUDA device is `cuda:local_rank`).
        world_size: processes in the run, W.
        local_world_size: processes on this node (they share its CPU cores).
    """

    rank: int = 0
    local_rank: int = 0
    world_size: int = 1
    local_world_size: int = 1

    @classmethod
    def from_environment(cls, environ: Mapping[str, str] | None = None) -> DistributedContext:
        """The context torchrun describes in `environ` (default `os.environ`); a single process when
        `WORLD_SIZE` is absent or 1."""
        env = os.environ if environ is None else environ
        world_size = int(env.get("WORLD_SIZE", "1"))
        if world_size <= 1:
            return cls()
        context = cls(
            rank=int(env["RANK"]),
            local_rank=int(env["LOCAL_RANK"]),
            world_size=world_size,
            local_world_size=int(env.get("LOCAL_WORLD_SIZE", str(world_size))),
        )
        if not (0 <= context.rank < world_size and 0 <= context.local_rank < context.local_world_size):
            raise ValueError(f"inconsistent torchrun environment: {context}")
        return context

    @property
    def enabled(self) -> bool:
        """More than one process: gradients, batches and files are coordinated."""
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0, the one process that writes files, progress bars and logs."""
        return self.rank == 0

    def local_batch_size(self, batch_size: int) -> int:
        """The rows of a global batch of `batch_size` this process takes.

        Raises:
            ValueError: `batch_size` is not a multiple of the world size.
        """
        if batch_size % self.world_size:
            raise ValueError(
                f"training.batch_size={batch_size} is not divisible by the {self.world_size} training processes: "
                f"the global batch is split evenly over them (use a multiple of {self.world_size})"
            )
        return batch_size // self.world_size


def _rank_device(device: str | torch.device, context: DistributedContext) -> torch.device:
    """The device of this rank: `cuda:local_rank` for "cuda" (or "auto" with CUDA present), else the CPU."""
    if str(device) == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    requested = torch.device(device)
    if requested.type == "cpu":
        return requested
    if requested.type != "cuda":
        raise ValueError(f"device {device!r}: distributed training runs on 'cpu' or 'cuda'")
    if requested.index is not None:
        raise ValueError(
            f"device {device!r} under torchrun: give 'cuda'; each process takes the GPU of its local rank"
        )
    count = torch.cuda.device_count()
    if context.local_rank >= count:
        raise ValueError(
            f"torchrun started {context.local_world_size} processes on this node but {count} CUDA device(s) are "
            f"visible: local rank {context.local_rank} has no GPU (use --nproc-per-node {count} or fewer)"
        )
    return torch.device("cuda", context.local_rank)


def _cpu_count() -> int:
    """CPU cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


@contextmanager
def process_group(context: DistributedContext, device: str | torch.device) -> Iterator[torch.device]:
    """Join torchrun's process group for the duration of a run, and leave it afterwards.

    On CUDA the backend is NCCL and the process's device is `cuda:LOCAL_RANK`; on the CPU it is gloo,
    and torch's intra-op threads are set to this node's CPU cores shared by its processes (torchrun's
    default `OMP_NUM_THREADS=1` leaves cores idle), restored on exit. The rendezvous is torchrun's
    (`env://`: `MASTER_ADDR`, `MASTER_PORT`).

    Args:
        context: this process's place (`DistributedContext.from_environment()`); must be `enabled`.
        device: "cpu", "cuda" or "auto".

    Yields:
        This process's device.
    """
    dev = _rank_device(device, context)
    threads = torch.get_num_threads()
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
        dist.init_process_group("nccl", rank=context.rank, world_size=context.world_size, device_id=dev)
    else:
        torch.set_num_threads(max(1, _cpu_count() // context.local_world_size))
        dist.init_process_group("gloo", rank=context.rank, world_size=context.world_size)
    try:
        yield dev
    finally:
        dist.destroy_process_group()
        torch.set_num_threads(threads)


class GlobalBatchSampler(Sampler[int]):
    """This rank's rows of the global batches of one epoch: a seeded permutation of `range(n)`.

    The epoch's order is `randperm(n)` from a generator seeded with (seed, epoch): the same on every
    rank and for every world size. It is cut into `n // batch_size` global batches (a trailing partial
    one is dropped); rank r yields rows [r·b, (r + 1)·b) of each, b = batch_size / world_size, from
    global batch `start_step` on (to resume mid-epoch). Read it with a `DataLoader` of batch size b.

    Args:
        n: samples in the dataset.
        seed, epoch: select the permutation.
        batch_size: the global batch.
        start_step: the first global batch to yield.
        context: this process's place (default: a single process, which yields every row).
    """

    def __init__(
        self, n: int, seed: int, epoch: int, *, batch_size: int, start_step: int = 0,
        context: DistributedContext | None = None,
    ) -> None:
        self.context = context or DistributedContext()
        self.local = self.context.local_batch_size(batch_size)
        self.n, self.seed, self.epoch, self.batch_size, self.start_step = n, seed, epoch, batch_size, start_step

    def __iter__(self) -> Iterator[int]:
        gen = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        steps = self.n // self.batch_size
        order = torch.randperm(self.n, generator=gen)[: steps * self.batch_size]
        # (steps, W, b): global batch, rank, row within the rank's share.
        shares = order.view(steps, self.context.world_size, self.local)
        return iter(shares[self.start_step :, self.context.rank].reshape(-1).tolist())

    def __len__(self) -> int:
        return max(self.n // self.batch_size - self.start_step, 0) * self.local


def gather_rows(tensor: Tensor) -> Tensor:
    """Every rank's `tensor` concatenated along dim 0 in rank order: (b, ...) → (W·b, ...).

    Differentiable: the gradient reaching a rank's own rows is the sum of what every rank's loss sends
    them (the backward pass is a reduce-scatter). Every rank must call it with the same shape and dtype;
    bool tensors travel as uint8.
    """
    if tensor.dtype == torch.bool:
        return gather_rows(tensor.to(torch.uint8)).bool()
    return funcol.wait_tensor(funcol.all_gather_single(tensor.contiguous(), 0, dist.group.WORLD))


def broadcast_from_main(obj: T, context: DistributedContext) -> T:
    """Rank 0's `obj` (any picklable value) on every rank; `obj` itself in a single process."""
    if not context.enabled:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def barrier(context: DistributedContext) -> None:
    """Wait until every rank gets here (nothing in a single process)."""
    if context.enabled:
        dist.barrier()
