"""The test session's one Ray cluster: every Ray scenario of the suite, run in one process, results as JSON.

Run by the ``ray_session`` fixture (tests/conftest.py) as ``python -m tests.raysession OUT.json`` inside a
network namespace of its own that holds only the loopback device (``unshare -n``): Ray 2.60's gRPC servers
bind the wildcard address whatever ``_node_ip_address`` says, and find the node's address by routing
towards a public one; in a namespace with nothing but ``lo`` both stay on this machine, and every socket
listens on loopback (checked here, reported, asserted by the tests). Usage statistics are off
(``RAY_USAGE_STATS_ENABLED=0``), there is no dashboard, the object store is capped.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any, Callable

os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
os.environ.setdefault("OMP_NUM_THREADS", "1")

LOOPBACK = ("127.0.0.1", "::1", "::ffff:127.0.0.1")


def _listening() -> list[str]:
    """Every listening socket of this process and its children (Ray's raylet, GCS, workers, agents)."""
    import psutil

    pids = {os.getpid()} | {c.pid for c in psutil.Process().children(recursive=True)}
    return sorted({f"{c.laddr.ip}:{c.laddr.port}" for c in psutil.net_connections(kind="inet")
                   if c.pid in pids and c.status == psutil.CONN_LISTEN})


def _files(out: Path) -> dict[str, str]:
    import hashlib

    return {p.relative_to(out).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(out.rglob("*")) if p.is_file() and p.name not in (".datakit.lock", "config.json")}


def _ingest_scenarios(tmp: Path) -> dict[str, Any]:
    from datakit.errors import DatakitError
    from datakit.ingest import IngestConfig, ingest
    from datakit.ingest.rayengine import RayOptions, ingest_on_ray, run_parts_on_ray
    from tests.datakit.factories import corrupt_frame, write_native_episode

    raw = tmp / "raw"
    for k in range(6):
        write_native_episode(raw, f"ep_{k:02d}", frames=5 + k % 3, size=16, seed=k)
    corrupt_frame(raw / "ep_01", 2, "truncated_jpg")
    opts = dict(shard_samples=4, val_fraction=0.3, fsync=False)
    one = tmp / "one"
    ingest(IngestConfig(raw=raw, out=one, **opts))
    out: dict[str, Any] = {}

    t = time.perf_counter()
    ray_out = tmp / "ray"
    ingest(IngestConfig(raw=raw, out=ray_out, engine="ray", parts=3, **opts))
    out["identical"] = _files(ray_out) == _files(one)
    out["seconds"] = time.perf_counter() - t

    faults = tmp / "faults"
    faults.mkdir()
    first_slow = tmp / "first-slow"               # the merge runs beside the parts and waits for part 0
    ingest_on_ray(IngestConfig(raw=raw, out=first_slow, engine="ray", parts=3, **opts),
                  options=RayOptions(faults={0: "slow:2"}, fault_dir=str(faults), poll_s=0.1))
    out["first_slow"] = {"identical": _files(first_slow) == _files(one), "marker": (faults / "fault-0").exists()}

    crashed = tmp / "crashed"                     # a part whose worker dies: retried, the same bytes
    ingest(IngestConfig(raw=raw, out=crashed, plan=3, **opts))
    report = run_parts_on_ray(IngestConfig(raw=raw, out=crashed, **opts),
                              RayOptions(faults={1: "crash"}, fault_dir=str(faults)))
    ingest(IngestConfig(raw=raw, out=crashed, merge=True, **opts))
    out["crash"] = {"identical": _files(crashed) == _files(one), "committed": report.committed,
                    "marker": (faults / "fault-1").exists()}

    slow = tmp / "slow"                           # a straggler: one speculative duplicate, the first commit wins
    ingest(IngestConfig(raw=raw, out=slow, plan=3, **opts))
    t = time.perf_counter()
    report = run_parts_on_ray(IngestConfig(raw=raw, out=slow, **opts),
                              RayOptions(faults={2: "slow:30"}, fault_dir=str(faults), speculate_after_s=1.0,
                                         poll_s=0.1))
    ingest(IngestConfig(raw=raw, out=slow, merge=True, **opts))
    out["straggler"] = {"identical": _files(slow) == _files(one), "speculative": report.speculative,
                        "attempts": report.attempts, "seconds": time.perf_counter() - t}

    final = tmp / "final"                         # a datakit error in a part: final, named, not retried
    ingest(IngestConfig(raw=raw, out=final, plan=2, **opts))
    try:
        run_parts_on_ray(IngestConfig(raw=tmp / "gone", out=final, **opts))
        out["final"] = {"error": None}
    except DatakitError as e:
        out["final"] = {"error": f"{type(e).__name__}: {e}"}
    return out


def main(path: str) -> None:
    import ray

    result: dict[str, Any] = {}
    t = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1", object_store_memory=80 * 2**20,
             log_to_driver=False, configure_logging=False)
    result["init_seconds"] = time.perf_counter() - t
    scenarios: dict[str, Callable[[Path], dict[str, Any]]] = {"ingest": _ingest_scenarios}
    extra = os.environ.get("DATAKIT_RAY_SCENARIOS", "")
    if extra:                                     # more scenarios by module:function (the cache's)
        import importlib

        for spec in extra.split(","):
            mod, fn = spec.split(":")
            scenarios[fn] = getattr(importlib.import_module(mod), fn)
    for name, fn in scenarios.items():
        with tempfile.TemporaryDirectory(prefix=f"datakit-ray-{name}-") as tmp:
            try:
                result[name] = fn(Path(tmp))
            except Exception:  # noqa: BLE001 - reported to the test, which fails naming it
                result[name] = {"exception": traceback.format_exc()}
    result["listening"] = _listening()
    ray.shutdown()
    Path(path).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main(sys.argv[1])
