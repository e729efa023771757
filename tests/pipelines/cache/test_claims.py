"""Shards are claimed, not split in advance: each computed once, and a slow rank holds up at most one."""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

import torch
import torch.multiprocessing as mp

from pipelines.cache import CacheConfig, run
from pipelines.cache.claims import local_claims
from tests.pipelines.cache.test_run import _cfg, _free_port


def test_claims_hand_out_each_shard_once_across_threads() -> None:
    shards = [f"s{i}" for i in range(50)]
    claims = local_claims(shards)
    got: list[str] = []
    lock = threading.Lock()

    def take() -> None:
        while (s := claims.next()) is not None:
            with lock:
                got.append(s)
    threads = [threading.Thread(target=take) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(got) == sorted(shards)


def _slow_rank_main(rank: int, world: int, port: int, cfg: dict, out: str) -> None:
    import importlib

    cache_run = importlib.import_module("pipelines.cache.run")     # the module (the package exports run())
    claims_module = importlib.import_module("pipelines.cache.claims")

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    flag, mine = Path(out, "rank0-out-of-shards"), []
    real_compute, real_next = cache_run.compute_shards, claims_module.Claims.next

    def compute(net, writer, shards, *a, **kw):            # rank 1 is slow: it holds its shard until rank 0 is done
        mine.extend(shards)
        while rank == 1 and not flag.exists():
            time.sleep(0.05)
        return real_compute(net, writer, shards, *a, **kw)

    def next_shard(self):
        shard = real_next(self)
        if rank == 0 and shard is None:
            flag.touch()
        return shard
    cache_run.compute_shards = compute
    claims_module.Claims.next = next_shard
    summary = run(CacheConfig.from_dict(cfg))
    Path(out, f"rank{rank}.json").write_text(json.dumps({"shards": mine, "summary": summary.to_dict()}))


def test_a_slow_rank_costs_at_most_one_shard(policy_sources, tmp_path: Path) -> None:
    cfg = _cfg(policy_sources, "dpn", out=str(tmp_path / "c")).to_dict()
    mp.spawn(_slow_rank_main, args=(2, _free_port(), cfg, str(tmp_path)), nprocs=2, join=True)
    ranks = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert len(ranks[1]["shards"]) <= 1                        # the slow rank: at most the one it held
    computed = ranks[0]["shards"] + ranks[1]["shards"]
    assert sorted(computed) == sorted(set(computed)) and len(computed) == ranks[0]["summary"]["computed"] == 6
    assert ranks[0]["summary"]["manifest"] and ranks[0]["summary"] == ranks[1]["summary"]
