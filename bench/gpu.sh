#!/usr/bin/env bash
# The GPU path in ≤ 8 minutes: train-mpn, train-dpn, cache-embeddings, train-apn and drive on one CUDA device at
# 256 px, a few hundred steps each; prints one JSON object (samples/s and peak GPU memory per stage).
# Without CUDA it says so ({"cuda": false, …}) and exits 0. `--tiny`: the CPU smoke test (32 px, 2 steps).
#
#   bash bench/gpu.sh                   # on a CUDA machine
#   bash bench/gpu.sh --steps 100 -- …  # options of bench/gpu.py (--steps, --workers, --out, --tiny)
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-.venv/bin/python}"
test -x "$PY" || PY=python3
# 480 s in all; a stage still running then is stopped and the script fails (exit 124) rather than hang a machine
exec timeout --kill-after=10 480 "$PY" bench/gpu.py "$@"
