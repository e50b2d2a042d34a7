#!/usr/bin/env bash
# One device session: install carried wheels, then the GPU benchmarks in order.
# Usage (on the GPU machine): bash benchmarks/gpu_session.sh OUT_DIR
set -u
out=${1:?out dir}
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .wheels/*.whl >/dev/null 2>&1
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
nvidia-smi -L
python -c "import jax, flax, optax, tyro, mujoco.mjx; print(jax.__version__, jax.devices())" || exit 1
timeout 250 python benchmarks/msr_overhead.py --repeats 3 --sac-steps 300 --ppo-rollouts 1 --out "$out"
timeout 130 python benchmarks/throughput.py --task reach --batches 64 1024 8192 32768 --steps 50 --out "$out"
timeout 130 python benchmarks/throughput.py --task push --batches 64 1024 8192 --steps 50 --out "$out"
