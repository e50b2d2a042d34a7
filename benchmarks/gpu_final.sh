#!/usr/bin/env bash
# One device call (~8 min on an H100/H200), in order of need, each with its own limit:
#  1. four rows of the Reach table again (PPO's loss now scaled as the paper's code; MSR no
#     longer clips a relabelled out-of-box goal further than its perturbation, which HER's
#     rows meet), merged into the committed table (GC-SAC's rows keep their run and device);
#  2. the VVC pool over the host's 16 cores (cpu_scaling-16core.json);
#  3. the PPO Reach chunk's compile time and speed under XLA flag sets;
#  4. MSR-HER's time to 90 % success on Reach.
# Usage (on the GPU machine, with .wheels carried): bash benchmarks/gpu_final.sh OUT_DIR
# (ROWS=... and TABLE_S=... narrow step 1 to fit the device time left.)
set -u
out=${1:?out dir}
source "$(dirname "$0")/device_env.sh"
tag=$(python -c "from msr_jax.runner.devices import device_tag; print(device_tag())") || exit 1
t0=$(date +%s)
left() { echo $(( ${1} - ($(date +%s) - t0) )); }
table=benchmarks/results/reproduce-reach-fast-nvidia-h200
timeout "${TABLE_S:-330}" python -m msr_jax.reproduce --task reach --seeds 5 --preset fast --rows "${ROWS:-ppo,ppo-msr,her,her-msr}" \
  --merge --force \
  --out "$table" --no-progress --no-compile-cache
tar czf "$out/reproduce-reach-ppo.tgz" --exclude=checkpoints "$table"
timeout 80 python benchmarks/cpu_scaling.py --workers 1 2 4 8 16 --steps 40 --envs-per-worker 16 --out "$out"
[ "$(left 470)" -gt 60 ] && timeout "$(left 470)" python benchmarks/compile_time.py --algo ppo --task reach --out "$out"
[ "$(left 520)" -gt 50 ] && timeout "$(left 520)" python benchmarks/time_to_success.py --task reach --rows her-msr \
  --out "$out" --tag "$tag-her-msr"
exit 0
