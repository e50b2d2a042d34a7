#!/usr/bin/env bash
# One device call (<= 9.5 min on an H100/H200): the paper's six Reach rows x 5 seeds in one
# command (three compiled programs: each row beside its MSR twin), fast preset; then, in what
# time is left, the time to 90 % success of HER and MSR-HER.
# Usage (on the GPU machine, with .wheels carried): bash benchmarks/gpu_reach_table.sh OUT_DIR
set -u
out=${1:?out dir}
source "$(dirname "$0")/device_env.sh"
tag=$(python -c "from msr_jax.runner.devices import device_tag; print(device_tag())") || exit 1
dir=/tmp/reproduce-reach-fast-$tag
t0=$(date +%s)
timeout 500 python -m msr_jax.reproduce --task reach --seeds 5 --preset fast --out "$dir" --no-progress \
  --no-compile-cache
echo "reproduce: $(( $(date +%s) - t0 )) s from the command's start to its end"
# table.md/json and the heatmaps come back as written; the run dirs (checkpoints aside) in one archive
tar czf "$out/reproduce-reach.tgz" --exclude=checkpoints -C /tmp "reproduce-reach-fast-$tag"
left=$(( 560 - ($(date +%s) - t0) ))
[ "$left" -gt 60 ] && timeout "$left" python benchmarks/time_to_success.py --task reach --rows her,her-msr \
  --out "$out" --tag "$tag-her"
exit 0
