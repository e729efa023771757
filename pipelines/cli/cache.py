"""``datakit cache-embeddings``: parse, build the ``CacheConfig``, run it (``docs/embedding-cache.md``).

Under ``torchrun --nproc-per-node N -m pipelines.cli cache-embeddings …`` every process computes its own
shards; rank 0 draws the progress bar, writes the manifest and prints the summary line.
"""

from __future__ import annotations

import os
from enum import Enum
from pathlib import Path
from typing import Annotated, Any

import typer

from datakit.cli.common import run_command
from datakit.cli.configfile import build_config, config_option
from datakit.cli.options import ProgressOpt, workers_option
from datakit.cli.progress import ProgressBar
from pipelines.cli.options import Device, DeviceOpt, VectorDtype, Which, WhichOpt

__all__ = ["app"]

app = typer.Typer(add_completion=False)


class Model(str, Enum):
    mpn = "mpn"
    dpn = "dpn"
    brn = "brn"


CacheConfigFile = config_option(aliases={"splits": "split"})
CacheWorkers = workers_option("Caching processes on this machine, each on its own shards.", low=1)


@app.command("cache-embeddings")
def cache_embeddings(
    ctx: typer.Context,
    dataset: Annotated[Path, typer.Argument(help="Processed dataset directory (datakit ingest).")],
    model: Annotated[Model, typer.Option("--model", help="The frozen network: mpn, dpn, or brn (a BRN-only "
                                                         "policy's BRN, for train-apn --freeze-brn).")],
    checkpoint: Annotated[Path, typer.Option("--checkpoint", help="The network's run directory (train-mpn, "
                                                                  "train-dpn, train-apn --combo brn).")],
    which: WhichOpt = Which.best,
    split: Annotated[str, typer.Option("--split", help="Comma-separated splits to compute now (default: every "
                                                       "split; the manifest needs them all).")] = "",
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Cache directory (default: "
                                                                 "DATASET/cache/<model>-<key>).")] = None,
    dtype: Annotated[VectorDtype, typer.Option("--dtype", help="Storage dtype of the vectors.")] = VectorDtype.fp16,
    verify: Annotated[int, typer.Option("--verify", help="Recompute N random samples and compare with the "
                                                         "cache (within the dtype's tolerance).")] = 0,
    workers: CacheWorkers = 1,
    loader_workers: Annotated[int, typer.Option("--loader-workers", min=0, help="Decoding processes per caching "
                                                                                "process (0: in process).")] = 1,
    batch_size: Annotated[int, typer.Option("--batch-size", "-b", help="Windows per forward pass.")] = 64,
    threads: Annotated[int, typer.Option("--threads", help="torch threads per caching process (0: default).")]
    = 0,
    device: DeviceOpt = Device.auto,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the samples --verify draws.")] = 0,
    engine: Annotated[str, typer.Option("--engine", help="local, or ray: a pool of Ray actors (RAY_ADDRESS or a "
                                                         "local cluster).")] = "local",
    actors: Annotated[int, typer.Option("--actors", min=0, help="Ray actors with --engine ray (0: one per "
                                                                "CPU).")] = 0,
    progress: ProgressOpt = True,
    config: CacheConfigFile = None,
) -> None:
    """Run a frozen network once over the dataset; store its vectors per input shard, keyed by content."""

    def make() -> Any:
        from pipelines.cache.config import CacheConfig

        return CacheConfig(dataset=str(dataset), model=model.value, checkpoint=str(checkpoint), which=which.value,
                           splits=tuple(s.strip() for s in split.split(",") if s.strip()),
                           out=str(out) if out else "", dtype=dtype.value, verify=verify, workers=workers,
                           loader_workers=loader_workers, batch_size=batch_size, threads=threads,
                           device=device.value, seed=seed, engine=engine, actors=actors)

    cfg = run_command(build_config, ctx, make)
    from pipelines.cache.run import run

    shown = progress and int(os.environ.get("RANK", "0")) == 0
    with ProgressBar(f"cache-embeddings {cfg.model}", "shards", rate_of="samples", rate_unit="samples",
                     enabled=shown, samples=0) as bar:
        def report(done: int, total: int, samples: int) -> None:
            bar.update(done, total, samples=samples)

        summary = run_command(run, cfg, progress=report if shown else None)
    if int(os.environ.get("RANK", "0")) == 0:
        typer.echo(summary.line())
