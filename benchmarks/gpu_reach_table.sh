#!/usr/bin/env bash
# One device call (<= 9 min on an H100/H200): the paper's six Reach rows x 5 seeds in one
# command (three compiled programs: each row beside its MSR twin), fast preset.
# Usage (on the GPU machine, with .wheels carried): bash benchmarks/gpu_reach_table.sh OUT_DIR
set -u
out=${1:?out dir}
source "$(dirname "$0")/device_env.sh"
tag=$(python -c "import envs; from msr_jax.run import device_tag; print(device_tag())") || exit 1
dir=/tmp/reproduce-reach-fast-$tag
timeout 540 python -m msr_jax.reproduce --task reach --seeds 5 --preset fast --out "$dir" --no-progress
# table.md/json and the heatmaps come back as written; the run dirs (checkpoints aside) in one archive
tar czf "$out/reproduce-reach.tgz" --exclude=checkpoints -C /tmp "reproduce-reach-fast-$tag"
