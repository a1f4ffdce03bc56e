"""Data-parallel training under ``torchrun``.

``torchrun --nproc_per_node=N`` starts N copies of a recipe and tells each, in the environment
variables ``WORLD_SIZE``, ``RANK`` and ``LOCAL_RANK``, who it is. :func:`init` joins them into one
process group (NCCL on CUDA, each rank on GPU ``LOCAL_RANK``; gloo on CPU). Without those
variables it does nothing: one process, on the CPU unless :func:`use_device` chose a GPU, and every function here then
computes what one process computed (no copy, no collective), so single-process results do not
change, bit for bit.

How a recipe uses it, so that N processes compute what one process computes on the same global
batch:

- Every rank draws the whole global batch from the same seeded generators (the numpy one that
  picks the items, torch's that masks them), so the data position is the same on every rank and
  rank 0's saved state is every rank's; each rank then keeps its rows, :func:`rows`.
- :func:`wrap` puts the step's whole loss computation (every pass through the model) in one
  ``DistributedDataParallel`` forward; DDP averages the gradients over the ranks.
- A loss that is a mean over a varying number of items (masked codes, real token pairs) is
  computed per rank as a sum and passed to :func:`share`: sum * N / (the count summed over the
  ranks), whose DDP average is exactly the global batch's mean. A mean over equal-sized shards
  (pixels, images) needs nothing: the mean of the shards' means is the global mean.
- Logged figures are averaged over the ranks (:func:`mean`), and every decision (a non-finite
  loss or gradient) is taken on all-reduced values, so every rank takes the same one.
- Only rank 0 (:func:`is_main`) writes: checkpoints, states, logs, the progress bar.
"""

from __future__ import annotations

import atexit
import contextlib
import os
from collections.abc import Callable, Iterator

import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel


def init() -> torch.device:
    """Join the process group torchrun describes, once (later calls only return the device);
    the group is left at exit. Returns this rank's device (:func:`device`)."""
    if "WORLD_SIZE" in os.environ and not is_distributed():
        cuda = torch.cuda.is_available()
        if cuda:
            torch.cuda.set_device(int(os.environ["LOCAL_RANK"]))
        dist.init_process_group("nccl" if cuda else "gloo")
        atexit.register(cleanup)
    return device()


def is_distributed() -> bool:
    """Whether this process is one rank of a process group (:func:`init` ran under torchrun)."""
    return dist.is_available() and dist.is_initialized()


def world_size() -> int:
    """How many processes train together (1 without torchrun)."""
    return dist.get_world_size() if is_distributed() else 1


def rank() -> int:
    """This process's rank, 0 to :func:`world_size` - 1 (0 without torchrun)."""
    return dist.get_rank() if is_distributed() else 0


def is_main() -> bool:
    """Whether this process is rank 0, the one that writes."""
    return rank() == 0


_single_device = torch.device("cpu")


def use_device(chosen: torch.device) -> None:
    """Train a single-process run (no torchrun) on ``chosen``; under torchrun each rank's device
    is set by :func:`init` and this is refused."""
    global _single_device
    if "WORLD_SIZE" in os.environ:
        raise ValueError("under torchrun each rank trains on its own GPU (or the CPU); give no --device")
    _single_device = chosen


def device() -> torch.device:
    """This rank's device: GPU ``LOCAL_RANK`` under torchrun with NCCL, the CPU under torchrun with
    gloo, and the device :func:`use_device` chose (the CPU by default) in a single process."""
    if not is_distributed():
        return _single_device
    return torch.device("cuda", torch.cuda.current_device()) if dist.get_backend() == "nccl" else torch.device("cpu")


def barrier() -> None:
    """Wait until every rank gets here."""
    if is_distributed():
        dist.barrier()


def cleanup() -> None:
    """Leave the process group (registered at exit by :func:`init`)."""
    if is_distributed():
        dist.destroy_process_group()


@contextlib.contextmanager
def main_first() -> Iterator[None]:
    """Run the block on rank 0 first and on the others once it is done: for work that writes a
    cache the other ranks then read."""
    if not is_main():
        barrier()
    yield
    if is_main():
        barrier()


def rows(batch_size: int) -> slice:
    """The rows of a global batch of ``batch_size`` items that this rank trains on."""
    n = world_size()
    if batch_size % n:
        raise ValueError(f"the global batch size {batch_size} is not divisible by the {n} processes")
    part = batch_size // n
    return slice(rank() * part, (rank() + 1) * part)


def wrap(
    model: nn.Module, losses: Callable[..., dict[str, Tensor]], unused: bool = False
) -> Callable[..., dict[str, Tensor]]:
    """``losses`` (a step's loss computation on ``model``, every pass of it) as one
    ``DistributedDataParallel`` forward over ``model``'s parameters; ``losses`` itself in one
    process. ``unused``: some parameters may get no gradient on a rank in some steps (DDP's
    ``find_unused_parameters``; they get the other ranks' average, as one process would)."""
    if not is_distributed():
        return losses
    ids = [device().index] if device().type == "cuda" else None
    return DistributedDataParallel(_Objective(model, losses), device_ids=ids, find_unused_parameters=unused)


def share(total: Tensor, count: Tensor) -> Tensor:
    """This rank's part of a mean over the global batch: ``total``, the sum of the loss over this
    rank's items, times the world size over ``count``, its number of items, summed over every
    rank. DDP averages the parts' gradients, which is the gradient of the global mean (and
    :func:`mean` of the parts is its value). One process: ``total / count``. A mean over no item
    at all (every rank's ``count`` 0, and its ``total`` 0) is 0."""
    if not is_distributed():
        return total / count.clamp(min=1)
    count = count.detach().clone()
    dist.all_reduce(count)
    return total * world_size() / count.clamp(min=1)


def total(value: Tensor) -> Tensor:
    """``value`` summed over the ranks (a new tensor; ``value`` itself in one process)."""
    if not is_distributed():
        return value
    value = value.detach().clone()
    dist.all_reduce(value)
    return value


def gather(value: Tensor, dim: int = 0) -> Tensor:
    """Every rank's ``value`` (the same shape on each) concatenated along ``dim`` in rank order:
    the global batch's rows when ``value`` holds this rank's. ``value`` itself in one process."""
    if not is_distributed():
        return value
    parts = [torch.empty_like(value) for _ in range(world_size())]
    dist.all_gather(parts, value.contiguous())
    return torch.cat(parts, dim)


def mean(value: Tensor) -> Tensor:
    """``value`` averaged over the ranks (``value`` itself in one process)."""
    return total(value) / world_size() if is_distributed() else value


def same_random_state() -> None:
    """Give every rank rank 0's torch generators (the CPU one and, on a GPU, its device's); the
    loop calls it before every step. The recipes draw the same on every rank, so an uninterrupted
    run is unchanged by it; it makes rank 0's saved state every rank's by construction, which a
    resumed run relies on: it restores rank 0's generators on every rank, and on GPUs what rank 0
    kept for device r is not the generator rank r drew from (the VQ codebook draws on each
    rank's device)."""
    if not is_distributed():
        return
    cpu = torch.get_rng_state().to(device())
    dist.broadcast(cpu, 0)
    torch.set_rng_state(cpu.cpu())
    if device().type == "cuda":
        cuda = torch.cuda.get_rng_state().to(device())
        dist.broadcast(cuda, 0)
        torch.cuda.set_rng_state(cuda.cpu())


class _Objective(nn.Module):
    """``losses`` as the forward of a module that holds ``model``, so that DDP sees the model's
    parameters and one forward covers every pass of the step."""

    def __init__(self, model: nn.Module, losses: Callable[..., dict[str, Tensor]]):
        super().__init__()
        self.model, self.losses = model, losses

    def forward(self, *args: object) -> dict[str, Tensor]:
        return self.losses(*args)
