#!/usr/bin/env bash
# One device session (about 9 minutes): what MSR costs per training step, then Panda
# throughput on the GPU (MJX, up to 65k envs) and beside C MuJoCo on the host's cores.
# Usage (on the GPU machine, with .wheels carried): bash benchmarks/gpu_session.sh OUT_DIR
set -u
out=${1:?out dir}
source "$(dirname "$0")/device_env.sh"
tag=$(python -c "from msr_jax.runner.devices import device_tag; print(device_tag())") || exit 1
echo "device tag: $tag"
timeout 300 python benchmarks/msr_overhead.py --repeats 5 --sac-steps 500 --no-flops --out "$out"
timeout 100 python benchmarks/throughput.py --task reach --backend mjx --batches 1024 8192 65536 --steps 25 --repeats 2 --out "$out"
timeout 150 python benchmarks/throughput.py --task push --backend mjx --batches 1024 8192 32768 --steps 25 --repeats 2 --out "$out"
timeout 70 python benchmarks/throughput.py --task reach --backend mjx mujoco --batches 256 1024 4096 --steps 25 --repeats 2 \
  --tag "$tag-vs-mujoco-$(nproc)core" --out "$out"
