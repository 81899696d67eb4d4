"""Data-parallel training over `torch.distributed`: the process group, this rank's shard of a batch, the
collectives the training loop needs, and the random streams that keep N ranks equal to one process.

A run of N processes (ranks; `torchrun` or `train-policy --nproc N`, `policy.launch`) trains one policy. Every
rank computes the same global batches (`policy.iteration.batch_at` is a pure function of seed and batch number),
rolls out and backwards its contiguous slice of each (`Shard.take`: rank order is batch order), and the
gradients are summed by `all_reduce_gradients` once per iteration. Each rank divides its loss terms by the
GLOBAL batch size, so the sum is the gradient of the single-process loss, and every rank then clips and steps
the same gradient: the weights stay equal on every rank without a broadcast.

Why not `DistributedDataParallel`: DDP hooks `forward()`, while the loss pass calls the policy's
`encode_panorama`, `encode_instruction` and `score_nodes`, and it backwards once per loss chunk, a number that
differs between ranks (`policy.iteration.loss_chunks`); its reducer would fire on no backward or on the wrong one.
One bucketed all-reduce after the last backward is the same average, exactly and without hooks.

A collective that fails (a rank died, or stopped answering for `TIMEOUT`) raises `RankLost`.
"""

from __future__ import annotations

import errno
import os
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import timedelta
from typing import Any, TypeVar

import numpy as np
import torch

from pipeline.common.errors import InputError

T = TypeVar("T")
# how long a rank waits for the others in one collective before `RankLost`: evaluations are sharded and a
# checkpoint write takes seconds, so a longer wait means a rank hangs (a dead one is seen at once: its sockets close)
TIMEOUT = timedelta(minutes=10)
BUCKET_BYTES = 25 << 20  # gradients per all-reduce (DDP's default bucket)


class RankLost(ConnectionError):
    """A collective failed: another rank exited or stopped answering. The run directory holds the last complete
    checkpoint (every write is atomic), so the run continues with `--resume`."""


@dataclass(frozen=True)
class Shard:
    """This process's place in the run: rank `rank` of `world`."""

    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        """Rank 0: the only one that writes the run directory and draws the progress bar."""
        return self.rank == 0

    def bounds(self, n: int) -> tuple[int, int]:
        """[lo, hi) of this rank's contiguous slice of n items; the slices of ranks 0..world-1 tile range(n)."""
        return self.rank * n // self.world, (self.rank + 1) * n // self.world

    def take(self, items: Sequence[T]) -> list[T]:
        lo, hi = self.bounds(len(items))
        return list(items[lo:hi])


SOLO = Shard()


def shard_from_env() -> Shard:
    """RANK and WORLD_SIZE as torchrun (and `policy.launch`) set them; neither set = one process."""
    raw = {k: os.environ.get(k, "") for k in ("RANK", "WORLD_SIZE")}
    if not raw["WORLD_SIZE"]:
        return SOLO
    try:
        rank, world = int(raw["RANK"] or 0), int(raw["WORLD_SIZE"])
    except ValueError:
        raise InputError("RANK/WORLD_SIZE", f"expected integers, got {raw}") from None
    if not 0 <= rank < world:
        raise InputError("RANK/WORLD_SIZE", f"expected 0 <= RANK < WORLD_SIZE, got {raw}")
    return Shard(rank, world)


def backend(device: torch.device) -> str:
    """gloo for CPU tensors, nccl for CUDA ones."""
    return "nccl" if device.type == "cuda" else "gloo"


@contextmanager
def process_group(device: torch.device = torch.device("cpu")) -> Iterator[Shard]:
    """Join the run's process group for the block (MASTER_ADDR / MASTER_PORT from the environment, torchrun's
    contract) and yield this rank's `Shard`; one process (no WORLD_SIZE, or 1) joins nothing and gets `SOLO`."""
    shard = shard_from_env()
    if shard.world == 1:
        yield SOLO
        return
    import torch.distributed as dist

    if device.type == "cuda":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    try:
        dist.init_process_group(backend(device), rank=shard.rank, world_size=shard.world, timeout=TIMEOUT)
    except (RuntimeError, ValueError) as e:
        raise _lost(shard, e) from None
    try:
        yield shard
    finally:
        dist.destroy_process_group()


def _lost(shard: Shard, e: BaseException) -> RankLost:
    first = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
    return RankLost(errno.ECONNRESET, f"rank {shard.rank} of {shard.world} lost the other ranks ({first})")


@contextmanager
def _collective(shard: Shard) -> Iterator[None]:
    try:
        yield
    except RuntimeError as e:  # DistBackendError and gloo's connection errors are RuntimeErrors
        raise _lost(shard, e) from None


def all_reduce_gradients(
    params: Iterable[torch.nn.Parameter], shard: Shard, values: Sequence[float] = ()
) -> list[float]:
    """Sum every parameter's gradient over the ranks, in place, and return `values` (loss, counts) summed too.

    A parameter keeps grad None only where it is None on every rank: a zero gradient would still move it
    (AdamW's weight decay and moments), so a rank whose shard left one unused joins with zeros only where
    another rank used it. Gradients go in buckets of `BUCKET_BYTES`, one flat buffer each.
    """
    params = list(params)
    if shard.world == 1:
        return list(values)
    import torch.distributed as dist

    head = torch.tensor([p.grad is not None for p in params] + list(values), dtype=torch.float64)
    with _collective(shard):
        dist.all_reduce(head)
    used = [p for p, n in zip(params, head[: len(params)].tolist(), strict=True) if n > 0]
    for p in used:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    for bucket in _buckets(used):
        flat = torch.cat([p.grad.reshape(-1) for p in bucket])
        with _collective(shard):
            dist.all_reduce(flat)
        offset = 0
        for p in bucket:
            p.grad.copy_(flat[offset : offset + p.numel()].view_as(p.grad))
            offset += p.numel()
    return head[len(params) :].tolist()


def _buckets(params: list[torch.nn.Parameter]) -> Iterator[list[torch.nn.Parameter]]:
    """Consecutive runs of parameters of one dtype, up to `BUCKET_BYTES` each (at least one parameter)."""
    bucket: list[torch.nn.Parameter] = []
    size = 0
    for p in params:
        nbytes = p.numel() * p.element_size()
        if bucket and (size + nbytes > BUCKET_BYTES or p.grad.dtype != bucket[0].grad.dtype):
            yield bucket
            bucket, size = [], 0
        bucket.append(p)
        size += nbytes
    if bucket:
        yield bucket


def broadcast(obj: Any, shard: Shard) -> Any:
    """Rank 0's `obj` (any picklable value) on every rank."""
    if shard.world == 1:
        return obj
    import torch.distributed as dist

    box = [obj if shard.main else None]
    with _collective(shard):
        dist.broadcast_object_list(box, src=0)
    return box[0]


def gather(items: list[T], shard: Shard) -> list[T]:
    """Every rank's `items` concatenated in rank order, on every rank (with `Shard.take`: the global order)."""
    if shard.world == 1:
        return list(items)
    import torch.distributed as dist

    parts: list[Any] = [None] * shard.world
    with _collective(shard):
        dist.all_gather_object(parts, items)
    return [x for part in parts for x in part]


# the last word of an episode's draw seed (`episode_draws`): nonzero, so [seed, stream, k, p, tag] never equals
# another stream's seed list padded with zeros (numpy's SeedSequence pads short entropy with zeros)
DRAW_TAG = 0x5A17


def episode_draws(seed: int, stream: int, batch: int, n: int) -> list[np.random.Generator]:
    """One generator per position of global batch `batch` of `stream`: an episode's sampled actions are a function
    of (seed, stream, batch, position) and the weights, whichever rank rolls it out and whoever its batch-mates."""
    return [np.random.default_rng([seed, stream, batch, p, DRAW_TAG]) for p in range(n)]


@contextmanager
def rank_rng(shard: Shard) -> Iterator[None]:
    """torch's RNG for one iteration's rollouts and loss pass (dropout masks) on this rank.

    One process: torch's RNG as it is (a single process keeps its stream, bit for bit). N ranks: every rank holds
    the same torch RNG state (seeded alike, restored alike from rank 0's checkpoint); the block draws one int64
    from it and runs on a fork seeded from (that int, rank), so the ranks' dropout masks differ from one another
    and the shared state, the one a checkpoint saves, advances by one draw on every rank, whatever each rank's
    shard drew. Dropout masks still depend on the shard's shapes: with dropout on, N ranks train a policy of the
    same distribution as one process, not the same bits (sampled actions do not depend on it: `episode_draws`).
    """
    if shard.world == 1:
        yield
        return
    base = int(torch.randint(0, 2**62, (), dtype=torch.int64))
    seed = int(np.random.SeedSequence([base, shard.rank, DRAW_TAG]).generate_state(1, np.uint64)[0] >> 1)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield
