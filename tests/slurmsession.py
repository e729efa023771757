"""docs/scale-out.md's SLURM recipe on a single-node SLURM cluster of its own: an array of parts, an afterok merge.

Run by tests/datakit/ingest/test_slurm.py as ``python -m tests.slurmsession WORKDIR PORT OUT.json``. It starts
munged (a fresh key, its own socket), slurmctld and slurmd (ports PORT and PORT+1, every address they use
127.0.0.1; they listen on the wildcard address, SLURM 22.05 has no bind option, and in a network namespace
holding only loopback slurmctld cannot resolve its node) from a slurm.conf in WORKDIR, submits exactly the
recipe's two ``sbatch`` commands, waits for the merge (bounded), compares the dataset with a one-shot ingest
and stops every daemon it started (by its pid file).
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

CONF = """ClusterName=datakit
SlurmctldHost=localhost(127.0.0.1)
SlurmctldPort={port}
SlurmdPort={port1}
AuthType=auth/munge
AuthInfo=socket={w}/munge.socket
CredType=cred/munge
SlurmUser=root
SlurmdUser=root
StateSaveLocation={w}/state
SlurmdSpoolDir={w}/spool
SlurmctldPidFile={w}/slurmctld.pid
SlurmdPidFile={w}/slurmd.pid
SlurmctldLogFile={w}/slurmctld.log
SlurmdLogFile={w}/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
MpiDefault=none
ReturnToService=2
JobCompType=jobcomp/none
AccountingStorageType=accounting_storage/none
NodeName=localhost NodeAddr=127.0.0.1 CPUs=2 RealMemory=1000 State=UNKNOWN
PartitionName=debug Nodes=localhost Default=YES MaxTime=INFINITE State=UP
"""


def _files(out: Path) -> dict[str, str]:
    return {p.relative_to(out).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(out.rglob("*")) if p.is_file() and p.name not in (".datakit.lock", "config.json")}


def _daemons(w: Path, port: int) -> dict[str, str]:
    for d in ("state", "spool"):
        (w / d).mkdir(exist_ok=True)
    key = w / "munge.key"
    key.write_bytes(os.urandom(1024))
    key.chmod(0o400)
    w.chmod(0o755)                               # munged wants its socket's folders searchable by all
    (w / "slurm.conf").write_text(CONF.format(w=w, port=port, port1=port + 1))
    env = {**os.environ, "SLURM_CONF": str(w / "slurm.conf")}
    subprocess.run(["munged", "-f", f"--socket={w}/munge.socket", f"--key-file={key}", f"--pid-file={w}/munged.pid",
                    f"--log-file={w}/munged.log", f"--seed-file={w}/munge.seed"], check=True)
    subprocess.run(["slurmctld", "-f", str(w / "slurm.conf")], check=True, env=env)
    subprocess.run(["slurmd", "-f", str(w / "slurm.conf"), "-N", "localhost"], check=True, env=env)
    for _ in range(100):
        state = subprocess.run(["sinfo", "-h", "-o", "%t"], capture_output=True, text=True, env=env).stdout.strip()
        if state == "idle":
            break
        time.sleep(0.2)
    return env


def _stop(w: Path) -> None:
    for name in ("slurmd", "slurmctld", "munged"):
        pid = w / f"{name}.pid"
        if pid.exists():
            try:
                os.kill(int(pid.read_text().strip()), signal.SIGTERM)
            except (ProcessLookupError, ValueError):
                pass


def main(workdir: str, port: str, path: str) -> None:
    from datakit.ingest import IngestConfig, ingest
    from tests.datakit.factories import write_native_episode

    w = Path(workdir)
    raw, ds, one = w / "raw", w / "ds", w / "one"
    for k in range(5):
        write_native_episode(raw, f"ep_{k:02d}", frames=4 + k % 3, size=16, seed=k)
    ingest(IngestConfig(raw=raw, out=one, shard_samples=4, val_fraction=0.3, fsync=False))
    result: dict[str, object] = {}
    try:
        env = _daemons(w, int(port))
        datakit = f"{sys.executable} -m pipelines.cli"
        n = 3
        subprocess.run(f"{datakit} ingest {raw} --out {ds} --plan {n} --shard-samples 4 --val-fraction 0.3 "
                       f"--no-progress", shell=True, check=True, env=env)
        # the recipe (docs/scale-out.md § SLURM): an array of parts, then a merge after all of them succeeded
        array = subprocess.run(["sbatch", "--parsable", f"--array=0-{n - 1}", f"--output={w}/part-%a.log",
                                "--wrap", f"{datakit} ingest {raw} --out {ds} --no-progress "
                                          f"--part $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT"],
                               capture_output=True, text=True, check=True, env=env, cwd=Path.cwd()).stdout.strip()
        merged = subprocess.run(["sbatch", "--parsable", "--wait", f"--dependency=afterok:{array}",
                                 f"--output={w}/merge.log", "--wrap", f"{datakit} ingest --merge {ds} --no-progress"],
                                capture_output=True, text=True, env=env, cwd=Path.cwd(), timeout=180)
        result["merge_exit"] = merged.returncode
        result["logs"] = {p.name: p.read_text()[-500:] for p in sorted(w.glob("*.log")) if p.name.startswith(("part",
                                                                                                              "merge"))}
        result["identical"] = (ds / "index.json").exists() and _files(ds) == _files(one)
    finally:
        _stop(w)
    Path(path).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3])
