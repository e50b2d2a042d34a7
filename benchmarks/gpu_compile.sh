#!/usr/bin/env bash
# One device call (~9.5 min on an H100/H200), in order of need, each step with its own limit:
#  1. where a first run's compilation goes: the PPO and HER Reach chunks' trace/lower and XLA
#     compile, XLA's defaults against --xla_gpu_autotune_level=0 (XLA's compile timers logged);
#  2. train.py as typed (cold cache) with the faster flag set: PPO on 8192 envs x 16 steps
#     (the same samples per rollout as 4096 x 32), HER;
#  3. the MSR profile of a SAC step (msr_profile.py);
#  4. Brax's PPO beside ours on MJX Reach (vs_brax.py), then Brax's SAC beside our HER.
# Usage (on the GPU machine, with .wheels carried): bash benchmarks/gpu_compile.sh OUT_DIR
set -u
out=${1:?out dir}
source "$(dirname "$0")/device_env.sh"
python -c "import tensorboardX, brax, yaml, PIL" || echo "a package is missing"
tag=$(python -c "import envs; from msr_jax.run import device_tag; print(device_tag())") || exit 1
t0=$(date +%s)
left() { echo $(( ${1} - ($(date +%s) - t0) )); }
ct=benchmarks/compile_time.py
export TF_CPP_VMODULE=gpu_compiler=1,nvptx_compiler=1,gemm_fusion_autotuner=1,autotuner_util=1,gemm_algorithm_picker=1
timeout 120 python $ct --algo ppo --task reach --chunks 2 --flags "|--xla_gpu_autotune_level=0" --logs /tmp/ctlogs --out "$out"
timeout "$(left 220)" python $ct --algo her --task reach --chunks 1 --flags "|--xla_gpu_autotune_level=0" --out "$out"
unset TF_CPP_VMODULE
tar czf "$out/compile_logs.tgz" -C /tmp ctlogs 2>/dev/null
best=$(python - "$out/compile_time-ppo-reach-$tag.json" <<'PY'
import json, sys
try:
    rows = [r for r in json.load(open(sys.argv[1]))["rows"] if "compile_s" in r]
except (OSError, ValueError, KeyError):
    rows = []
base = next((r for r in rows if r["flags"] == ""), None)
fast = [r for r in rows if base and r["steps_per_second"] >= 0.95 * base["steps_per_second"]]
print(min(fast, key=lambda r: r["lower_s"] + r["compile_s"])["flags"] if fast else "")
PY
)
echo "flags for the train.py runs: '$best'"
[ "$(left 390)" -gt 60 ] && XLA_FLAGS="$best" timeout "$(left 390)" python benchmarks/default_runs.py --task reach \
  --runs "ppo --num-envs 8192 --algo.n-steps 16" "her" --timeout 100 --tag "$tag-flags" --out "$out"
[ "$(left 450)" -gt 40 ] && timeout "$(left 450)" python benchmarks/msr_profile.py --out /tmp/mp \
  && tar czf "$out/msr_profile.tgz" -C /tmp mp  # at most 8 files come back
[ "$(left 580)" -gt 60 ] && XLA_FLAGS="$best" timeout "$(left 580)" python benchmarks/vs_brax.py --task reach \
  --sides ppo,brax-ppo,brax-sac,her --out "$out"
exit 0
