"""Which shard a caching process computes next: claimed from one shared counter, not split in advance.

Every process (each torchrun rank, each ``--workers`` process through its rank, each Ray actor through the
driver) asks for its next shard when it finished the last one, so a slow process costs at most the one shard
it holds, where a static split (every ``n``-th shard) made the whole run wait for its slowest share. The
counter is the process group's store (``torch.distributed``'s TCP store, an atomic ``add``) under torchrun,
a plain counter in one process. Which process computes which shard changes nothing in the files.
"""

from __future__ import annotations

import itertools
import uuid
from typing import Callable, Sequence

__all__ = ["Claims", "local_claims", "group_claims"]


class Claims:
    """The shards of ``todo`` handed out one at a time, each exactly once, by a counter shared by the claimants."""

    def __init__(self, todo: Sequence[str], add: Callable[[], int]) -> None:
        self.todo = list(todo)
        self._add = add              # returns the counter's new value (1, 2, …), atomically across claimants

    def next(self) -> str | None:
        """The next unclaimed shard, or None when every one is claimed."""
        i = self._add() - 1
        return self.todo[i] if i < len(self.todo) else None


def local_claims(todo: Sequence[str]) -> Claims:
    """Claims within one process (it hands shards to its own workers)."""
    counter = itertools.count(1)
    return Claims(todo, lambda: next(counter))


def group_claims(todo: Sequence[str]) -> Claims:
    """Claims shared by every rank of the process group, through its store (every rank calls this together:
    rank 0 names the counter, a fresh one per run)."""
    import torch.distributed as dist
    from torch.distributed import distributed_c10d

    from pipelines.common.distributed import broadcast_object

    name = broadcast_object(uuid.uuid4().hex if dist.get_rank() == 0 else None)
    store = dist.PrefixStore("datakit-cache-claims/", distributed_c10d._get_default_store())
    return Claims(todo, lambda: int(store.add(name, 1)))
