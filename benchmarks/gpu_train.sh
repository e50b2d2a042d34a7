#!/usr/bin/env bash
# A second device session (about 9 minutes; each Reach row took ~185 s on an H200): VVC pool scaling over the host's cores,
# then HER and MSR-HER on Panda Reach (fast preset, 5 vmapped seeds) on the GPU.
# Usage (on the GPU machine, with .wheels carried): bash benchmarks/gpu_train.sh OUT_DIR
set -u
out=${1:?out dir}
source "$(dirname "$0")/device_env.sh"
timeout 75 python benchmarks/cpu_scaling.py --workers 1 2 4 8 16 --steps 40 --envs-per-worker 16 --out "$out"
timeout 450 python -m msr_jax.reproduce --task reach --seeds 5 --preset fast --rows her,her-msr \
  --out /tmp/repro --no-progress
cp /tmp/repro/table.md /tmp/repro/table.json "$out"/ 2>/dev/null
for r in her her-msr; do cp /tmp/repro/heatmaps/$r.png "$out/heatmap-$r.png" 2>/dev/null; done
cat /tmp/repro/table.md 2>/dev/null
