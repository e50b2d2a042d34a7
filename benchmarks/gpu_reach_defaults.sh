#!/usr/bin/env bash
# One device call (~9 min on an H100/H200): train.py as a new user types it on Reach (PPO,
# HER, MSR-HER; start to summary.json, first run, no compile cache), then the wall time to
# 90 % success of each of the six rows (time_to_success.py).
# Usage (on the GPU machine, with .wheels carried): bash benchmarks/gpu_reach_defaults.sh OUT_DIR
set -u
out=${1:?out dir}
source "$(dirname "$0")/device_env.sh"
timeout 330 python benchmarks/default_runs.py --task reach --runs "ppo" "her" "her --msr" --timeout 110 --out "$out"
timeout 230 python benchmarks/time_to_success.py --task reach --out "$out"
