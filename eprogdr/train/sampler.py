"""The stream of training batches: epochs of seeded permutations, cut into global batches, sharded by rank.

Global batch k holds positions [k·B, (k+1)·B) of the concatenated epochs; process r of W takes every W-th
of them. The stream is a function of (seed, step), so one process with batch B and W processes with
batch B/W each see the same global batches, and a run resumed at step k continues where it stopped.
Items are ``(epoch, index)`` keys of ``RoiDataset`` (the epoch seeds the augmentation).
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch.utils.data import Sampler


class GlobalBatchSampler(Sampler[list[tuple[int, int]]]):
    def __init__(
        self,
        n_items: int,
        global_batch: int,
        rank: int,
        world_size: int,
        seed: int,
        start_step: int = 0,
        max_steps: int | None = None,
    ):
        if global_batch % world_size:
            raise ValueError(f"batch_size {global_batch} is not divisible by {world_size} processes")
        self.n, self.batch, self.rank, self.world = n_items, global_batch, rank, world_size
        self.seed, self.start, self.max_steps = seed, start_step, max_steps

    def _perm(self, epoch: int) -> torch.Tensor:
        g = torch.Generator().manual_seed(self.seed * 100003 + epoch)
        return torch.randperm(self.n, generator=g)

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        step = self.start
        pos = step * self.batch
        epoch, off = divmod(pos, self.n)
        perm = self._perm(epoch)
        while self.max_steps is None or step < self.max_steps:
            keys = []
            while len(keys) < self.batch:
                take = min(self.batch - len(keys), self.n - off)
                keys += [(epoch, int(i)) for i in perm[off : off + take]]
                off += take
                if off == self.n:
                    epoch, off = epoch + 1, 0
                    perm = self._perm(epoch)
            yield keys[self.rank :: self.world]
            step += 1

    def __len__(self) -> int:
        if self.max_steps is None:
            raise TypeError("an unbounded batch stream has no length")
        return max(self.max_steps - self.start, 0)
