#!/usr/bin/env bash
# A short device session (about 4 minutes): Panda throughput on the GPU and VVC
# pool scaling over the host's cores. Usage: bash benchmarks/gpu_quick.sh OUT_DIR
set -u
out=${1:?out dir}
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .wheels/*.whl >/dev/null 2>&1
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
nvidia-smi -L; nproc
python -c "import jax, mujoco.mjx; print(jax.__version__, jax.devices())" || exit 1
timeout 95 python benchmarks/throughput.py --task reach --batches 1024 8192 65536 --steps 25 --repeats 2 --out "$out"
timeout 75 python benchmarks/throughput.py --task push --batches 1024 8192 32768 --steps 25 --repeats 2 --out "$out"
timeout 70 python benchmarks/cpu_scaling.py --workers 1 2 4 8 16 --steps 40 --envs-per-worker 16 --out "$out"
