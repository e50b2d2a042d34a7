#!/usr/bin/env bash
# One device call (~8 min on an H100/H200): where a first run's compilation goes and what
# cuts it. 1. the PPO Reach chunk's trace/lower and XLA compile under flag sets; 2. XLA's
# own timers (glog, with timestamps) for the default flags; 3. PPO on 8192 envs x 16 steps
# (the same samples per rollout); 4. HER's chunk under the two main flag sets; 5. train.py
# PPO Reach on 8192 x 16 with the flag set of step 1 that compiled fastest at full speed.
# Usage (on the GPU machine, with .wheels carried): bash benchmarks/gpu_compile.sh OUT_DIR
set -u
out=${1:?out dir}
source "$(dirname "$0")/device_env.sh"
python -c "import tensorboardX, brax, yaml, PIL" || echo "a package is missing"
tag=$(python -c "import envs; from msr_jax.run import device_tag; print(device_tag())") || exit 1
t0=$(date +%s)
left() { echo $(( ${1} - ($(date +%s) - t0) )); }
ct=benchmarks/compile_time.py
timeout 250 python $ct --algo ppo --task reach --out "$out" \
  --flags "|--xla_gpu_autotune_level=0|--xla_llvm_disable_expensive_passes=true|--xla_gpu_autotune_level=0 --xla_llvm_disable_expensive_passes=true"
TF_CPP_MIN_LOG_LEVEL=0 TF_CPP_VMODULE=gpu_compiler=1,nvptx_compiler=1,gemm_fusion_autotuner=1,autotuner_util=1,gemm_algorithm_picker=1,hlo_pass_pipeline=1,compile_module_to_llvm_ir=1,llvm_gpu_backend=1,nvptx_backend=1,ptx_compiler_impl=1 \
  timeout "$(left 320)" python $ct --child --algo ppo --task reach --chunks 1 2>&1 | head -c 15000000 > "$out/compile_vlog-ppo-reach.txt"
[ "$(left 380)" -gt 40 ] && timeout "$(left 380)" python $ct --algo ppo --task reach --set num_envs=8192 n_steps=16 --flags "" --tag 8192x16 --out "$out"
[ "$(left 470)" -gt 60 ] && timeout "$(left 470)" python $ct --algo her --task reach --flags "|--xla_gpu_autotune_level=0" --out "$out"
best=$(python - "$out/compile_time-ppo-reach-$tag.json" <<'PY'
import json, sys
rows = json.load(open(sys.argv[1]))["rows"]
ok = [r for r in rows if "compile_s" in r]
base = next((r for r in ok if r["flags"] == ""), None)
fast = [r for r in ok if base and r["steps_per_second"] >= 0.95 * base["steps_per_second"]]
print(min(fast, key=lambda r: r["lower_s"] + r["compile_s"])["flags"] if fast else "")
PY
)
echo "flags for the train.py run: '$best'"
[ "$(left 560)" -gt 60 ] && XLA_FLAGS="$best" timeout "$(left 560)" python benchmarks/default_runs.py --task reach \
  --runs "ppo --num-envs 8192 --algo.n-steps 16" --timeout 120 --tag "$tag-ppo8192x16" --out "$out"
exit 0
