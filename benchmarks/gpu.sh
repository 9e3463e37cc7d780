#!/usr/bin/env bash
# Issue 19's GPU check, at most 10 minutes on a machine with one GPU:
#   bash benchmarks/gpu.sh                 # 10k, 100k, 1M particles, float64 and float32, 64-member sweep
#   bash benchmarks/gpu.sh --sizes 300 --members 2 --steps 2 --repeats 1 --out /tmp/x   # a CPU smoke run
# Installs nothing: run it from a checkout with jslug installed (pip install -e .) and, for
# the GPU, JAX's CUDA build (pip install -U "jax[cuda12]"). Writes benchmarks/results/gpu.md
# (gpu_cpu.md on a CPU) row by row, so a run cut short keeps what it measured; the script
# itself stops itself after 570 s (JSLUG_GPU_TIMEOUT_S) and skips a size it estimates to
# end past 540 s.
set -euo pipefail
cd "$(dirname "$0")/.."
if command -v nvidia-smi > /dev/null 2>&1; then
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
fi
# memory grows as needed (the default preallocates 75 % and hides the real peak)
export XLA_PYTHON_CLIENT_PREALLOCATE="${XLA_PYTHON_CLIENT_PREALLOCATE:-false}"
exec timeout --signal=INT "${JSLUG_GPU_TIMEOUT_S:-570}" python benchmarks/gpu.py "$@"
