#!/usr/bin/env bash
# GPU readiness check: on a machine with one NVIDIA GPU and CUDA JAX, run the throughput
# benchmark at GPU-sized batches (4096 envs x 64 seeds for env stepping, 64 seeds x 256 envs
# for PPO) and print a table. Budget: under 8 minutes; each part is capped by `timeout`.
#   bash benchmarks/gpu_check.sh            # uses .venv if present, else python3
# Installs CUDA JAX into a separate venv (.venv-gpu) when the current JAX has no GPU.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
if ! "$PY" -c "import jax, sys; sys.exit(0 if jax.default_backend() == 'gpu' else 1)" 2>/dev/null; then
  echo "no GPU backend in $PY; trying a CUDA JAX in .venv-gpu"
  python3 -m venv .venv-gpu
  .venv-gpu/bin/pip install --quiet -c constraints.txt -e . 2>/dev/null || .venv-gpu/bin/pip install --quiet -e .
  .venv-gpu/bin/pip install --quiet "jax[cuda12]==$("$PY" -c 'import jax; print(jax.__version__)' 2>/dev/null || echo 0.10.2)"
  PY=.venv-gpu/bin/python
fi
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader || true
timeout 420 "$PY" benchmarks/scale_throughput.py --num-envs 4096 --seeds 64 --ppo-envs 256 \
  --updates 3 --json gpu_check.json
