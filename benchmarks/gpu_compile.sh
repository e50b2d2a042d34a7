#!/usr/bin/env bash
# One device call (about 7 min on an H100/H200), in order of need, each step with its own limit:
#  1. where a first run's compilation goes: the PPO Reach chunk's trace/lower and XLA compile,
#     XLA's defaults against --xla_gpu_autotune_level=0 (XLA's compile timers logged);
#  2. train.py as typed (cold cache) with the faster flag set: PPO on 8192 envs x 16 steps
#     (the same samples per rollout as 4096 x 32);
#  3. the HER Reach chunk under the same two flag sets;
#  4. the MSR profile of a SAC step (msr_profile.py), and MSR-SAC's cost at N = 16 with its
#     perturbed passes in float32 and in bfloat16 (msr_overhead.py --precision);
#  5. C MuJoCo on 1-16 of the host's threads (the FFI step on this jaxlib, and its parallel efficiency);
#  6. train.py HER Reach with the faster flag set; then Brax's PPO beside ours (vs_brax.py).
# Archives and logs go into one extras.tgz at the end (few files come back).
# Usage (on the GPU machine, with .wheels carried): bash benchmarks/gpu_compile.sh OUT_DIR
# END=seconds (default 420) is where the last step must end.
set -u
out=${1:?out dir}
end=${END:-420}
source "$(dirname "$0")/device_env.sh"
python -c "import tensorboardX, brax, yaml, PIL" || echo "a package is missing"
tag=$(python -c "from msr_jax.runner.devices import device_tag; print(device_tag())") || exit 1
t0=$(date +%s)
left() { echo $(( ${1} - ($(date +%s) - t0) )); }
ct=benchmarks/compile_time.py
export TF_CPP_VMODULE=gpu_compiler=1,nvptx_compiler=1,gemm_fusion_autotuner=1,autotuner_util=1,gemm_algorithm_picker=1
timeout 120 python $ct --algo ppo --task reach --chunks 2 --flags "|--xla_gpu_autotune_level=0" --logs /tmp/ctlogs --out "$out"
unset TF_CPP_VMODULE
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
[ "$(left 200)" -gt 50 ] && XLA_FLAGS="$best" timeout "$(left 200)" python benchmarks/default_runs.py --task reach \
  --runs "ppo --num-envs 8192 --algo.n-steps 16" --timeout 90 --tag "$tag-ppo8192" --out "$out"
[ "$(left 300)" -gt 50 ] && timeout "$(left 300)" python $ct --algo her --task reach --chunks 1 \
  --flags "|--xla_gpu_autotune_level=0" --out "$out"
[ "$(left 350)" -gt 30 ] && timeout "$(left 350)" python benchmarks/msr_profile.py --repeats 3 --chunks 3 --out /tmp/mp
[ "$(left 350)" -gt 60 ] && timeout "$(left 350)" python benchmarks/msr_overhead.py --algos sac --n 16 --repeats 3 \
  --precision float32 bfloat16 --tag "$tag-precision" --out "$out"
[ "$(left 350)" -gt 60 ] && JAX_PLATFORMS=cpu timeout "$(left 350)" python benchmarks/throughput.py --task reach --backend mujoco --raw \
  --batches 1024 --threads 1 2 4 8 16 --steps 50 --repeats 2 --tag "$tag-mujoco-threads" --out /tmp/tp
[ "$(left "$end")" -gt 50 ] && XLA_FLAGS="$best" timeout "$(left "$end")" python benchmarks/default_runs.py --task reach \
  --runs "her" --timeout 80 --tag "$tag-her" --out "$out"
[ "$(left "$end")" -gt 100 ] && XLA_FLAGS="$best" timeout "$(left "$end")" python benchmarks/vs_brax.py --task reach \
  --sides ppo,brax-ppo --out /tmp/vb
tar czf "$out/extras.tgz" -C /tmp $(cd /tmp && ls -d ctlogs mp tp vb 2>/dev/null)
exit 0
