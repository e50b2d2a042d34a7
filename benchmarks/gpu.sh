#!/usr/bin/env bash
# The GPU machine's work as named steps, each one device call of at most ~9 minutes:
#
#   bash benchmarks/gpu.sh STEP OUT_DIR [MERGE_JSON ...]
#
# Steps (docs/benchmarks.md says which result file each one made):
#   msr-overhead  what MSR costs per SAC and PPO training step at N = 1, 4, 16, 64 (msr_overhead.py)
#   msr-precision MSR-SAC at N = 16 with its perturbed passes in float32 and in bfloat16
#   msr-profile   where MSR's extra time goes in a SAC step, kernel by kernel (msr_profile.py)
#   throughput    Reach and Push on MJX up to 65k / 32k envs, and Reach on MJX beside C MuJoCo on the
#                 host's cores (throughput.py)
#   mujoco-threads  C MuJoCo Reach at batch 1024 on 1-16 host threads beside bare mujoco.rollout
#   cpu-scaling   the VVC simulator pool on 1-16 of the host's cores (cpu_scaling.py)
#   compile-time  the PPO and HER Reach chunks' trace, lower and XLA compile, XLA's defaults against
#                 --xla_gpu_autotune_level=0, with XLA's compile timers logged (compile_time.py)
#   default-runs  `python train.py --algo ppo|her|her --msr --task reach` as typed, first run, start to
#                 summary (default_runs.py); RUNS='...' gives other runs (each the rest of a `--algo`
#                 command line) and TAG a suffix of the file name
#   time-to-success  wall time to 90 % success of the six Reach rows (ROWS=her,her-msr: those rows;
#                 TAG: a suffix of the file name)
#   reach-table   the six Reach rows x 5 seeds, fast preset (python -m msr_jax.reproduce), into
#                 benchmarks/results/reproduce-reach-fast-<device>/, every run trained anew (--force);
#                 ROWS=ppo,ppo-msr trains those rows and merges them into the table there
#   push-table, vvc-table  the same for Push and VVC, resumable: the same step called again on the
#                 same machine reuses the runs that finished and resumes the cut ones from their
#                 checkpoints, so a table longer than one call is made by calling it until it prints
#                 the table. KILL=seconds (default 540) cuts a call.
#   table         the same for TASK=<task> (TABLE_DIR: the output dir; TABLE_ARGS: more reproduce options)
#                 Each table step brings back its dir (no checkpoints) as one .tgz.
#   msr-sampler   HER and GC-SAC on Reach, 5 seeds: no MSR, uniform MSR and --algo.msr.sampler adversarial,
#                 with success, grid and worst-case D_KL, worst adjacent success and wall time per run
#                 (default_runs.py, warm cache), into default_runs-reach-<device>-msr-sampler.json;
#                 ALGOS=her (or sac) runs one algorithm's three
#   vs-brax       time to 90 % success on Reach, our PPO beside Brax's PPO on our env (vs_brax.py)
#   vvc-ab-1   HER on VVC, 5e5 steps, SEEDS seeds (default 3): ours against each of the authors' rules
#              alone and all together, and at one gradient step per env step (benchmarks/vvc_ab.py;
#              every run at once, one simulator process each, deterministic success every 128k steps);
#              SEEDS=2 is 14 runs, which fit one call; TOTAL=<steps> trains fewer. No continuity
#              evaluation: on one simulator process it would take minutes per run.
#   vvc-ab-2   the same for MSR-HER (ours, the authors' rules, their goal-box clamp) and GC-SAC
#   vvc-utd    HER on VVC, ours against one gradient step per env step alone (ours, utd1): a short call
#   vvc-her    HER and MSR-HER on VVC at one gradient step per env step (utd1, msr_utd1), SEEDS seeds
#              (default 3) of TOTAL steps (default 1e6), WORKERS simulator processes each (default 2),
#              deterministic success every EVAL_EVERY chunks of 8,000 steps (default 32)
# MERGE_JSON: earlier vvc_ab JSONs (e.g. the committed one) whose runs are kept, not rerun.
# KILL=seconds (default 560) cuts the runs still going; TB=minutes (default 6) of training per run,
# after which a run short of its steps stops, evaluates and says so: shorten both for a shorter call.
# XLA_FLAGS, where set, reaches every step's processes (default_runs.py records it).
# Everything it writes goes to OUT_DIR in at most 8 files (what a device call brings back):
# the result JSONs (and their PNGs), archives of what has more files, and this step's log.
set -u
step=${1:?step}
out=${2:?out dir}
shift 2
[ -n "${NO_WHEELS:-}" ] || source "$(dirname "$0")/device_env.sh"  # NO_WHEELS: this machine's packages
tag=$(python -c "from msr_jax.runner.devices import device_tag; print(device_tag())") || exit 1
merge=()
[ $# -gt 0 ] && merge=(--merge "$@")
ab() {  # name, then the variants; SEEDS seeds of each, all at once
  local name=$1; shift
  local seeds=${SEEDS:-3}
  python benchmarks/vvc_ab.py --variants "$@" --seeds "$seeds" --jobs $(($# * seeds)) ${TOTAL:+--total-steps "$TOTAL"} \
    --extra "--eval-episodes 200 --continuity-goals 0 --eval-every ${EVAL_EVERY:-16} --time-budget ${TB:-6}" \
    --workers "${WORKERS:-1}" --deadline 120 --kill-after "${KILL:-560}" --out /tmp/ab \
    --json "$out/vvc_ab-$name-$tag.json" --archive "$out/vvc_ab-$name-runs.tgz" "${merge[@]}" \
    2>&1 | tee "$out/vvc_ab-$name-$tag.log"
}
bench() {  # a benchmark script, then its options; its files into OUT_DIR
  local script=$1; shift
  python "benchmarks/$script.py" "$@" --out "$out"
}
logged() {  # a step's commands, their output also in OUT_DIR/<step>-<device>.log
  "$@" 2>&1 | tee "$out/$step-$tag.log"
  return "${PIPESTATUS[0]}"
}
suffix=${TAG:+-$TAG}
throughput() {
  bench throughput --task reach --backend mjx --batches 1024 8192 65536 --steps 25 --repeats 2
  bench throughput --task push --backend mjx --batches 1024 8192 32768 --steps 25 --repeats 2
  bench throughput --task reach --backend mjx mujoco --batches 256 1024 4096 --steps 25 --repeats 2 \
    --tag "$tag-vs-mujoco-$(nproc)core"
}
compile_time() {  # XLA's compile timers in the children's logs, archived
  TF_CPP_VMODULE=gpu_compiler=1,nvptx_compiler=1,gemm_fusion_autotuner=1,autotuner_util=1,gemm_algorithm_picker=1 \
    bench compile_time --algo ppo --task reach --chunks 2 --flags "|--xla_gpu_autotune_level=0" \
    --logs /tmp/compile_time-logs
  bench compile_time --algo her --task reach --chunks 1 --flags "|--xla_gpu_autotune_level=0"
  tar czf "$out/compile_time-logs-$tag.tgz" -C /tmp compile_time-logs
}
default_runs() {
  local runs=("ppo" "her" "her --msr")
  [ -n "${RUNS:-}" ] && IFS=';' read -ra runs <<< "$RUNS"
  bench default_runs --task reach --runs "${runs[@]}" --timeout 110 --tag "$tag$suffix"
}
msr_sampler() {  # no MSR, uniform MSR and adversarial MSR (K = 1) on Reach, 5 seeds each, warm cache
  local runs=() algo
  for algo in ${ALGOS:-her sac}; do
    runs+=("$algo --num-seeds 5" "$algo --msr --num-seeds 5" "$algo --msr --algo.msr.sampler adversarial --num-seeds 5")
  done
  bench default_runs --task reach --runs "${runs[@]}" --cache --timeout 150 --tag "$tag-msr-sampler"
}
table() {  # TASK: the paper's six rows x SEEDS seeds (default 5), fast preset, into TABLE_DIR
  local task=$1 dir=${TABLE_DIR:-benchmarks/results/reproduce-$1-fast-$tag} rc merge=()
  [ -f "$dir/table.json" ] && merge=(--merge)  # the rows of the table there that this call does not train
  # Finished runs are reused and cut ones resume (--checkpoint-every 1), unless FORCE retrains.
  timeout "${KILL:-540}" python -m msr_jax.reproduce --task "$task" --seeds "${SEEDS:-5}" --preset fast \
    ${ROWS:+--rows "$ROWS"} "${merge[@]}" ${FORCE:+--force} ${COLD:+--no-compile-cache} --checkpoint-every 1 \
    --out "$dir" --no-progress ${TABLE_ARGS:-}
  rc=$?
  [ "$rc" -eq 124 ] && echo "cut after ${KILL:-540} s: call this step again on this machine to go on"
  [ -d "$dir" ] && tar czf "$out/reproduce-$task-fast-$tag.tgz" --exclude=checkpoints -C "$(dirname "$dir")" \
    "$(basename "$dir")"
  return "$rc"
}
case $step in
  msr-overhead) logged bench msr_overhead --repeats 5 --sac-steps 500 --no-flops ;;
  msr-precision) logged bench msr_overhead --algos sac --n 16 --repeats 3 --precision float32 bfloat16 \
                   --tag "$tag-precision" ;;
  # XLA's command buffers run a step's kernels as one graph whose nodes the profiler does not name
  # after their HLO ops (every kernel came out "unmatched"): off here, so each kernel maps to its op
  msr-profile) XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_command_buffer=" logged bench msr_profile \
                 --repeats 3 --chunks 3 ;;
  throughput) logged throughput ;;
  mujoco-threads) JAX_PLATFORMS=cpu logged bench throughput --task reach --backend mujoco --raw --batches 1024 \
                    --threads 1 2 4 8 16 --steps 50 --repeats 2 --tag "$tag-mujoco-threads" ;;
  cpu-scaling) logged bench cpu_scaling --workers 1 2 4 8 16 --steps 40 --envs-per-worker 16 ;;
  compile-time) logged compile_time ;;
  default-runs) logged default_runs ;;
  time-to-success) logged bench time_to_success --task reach ${ROWS:+--rows "$ROWS"} --tag "$tag$suffix" ;;
  reach-table) FORCE=1 COLD=1 logged table reach ;;
  push-table) logged table push ;;
  vvc-table) logged table vvc ;;
  table) logged table "${TASK:?TASK=<task>}" ;;
  msr-sampler) logged msr_sampler ;;
  vs-brax) logged bench vs_brax --task reach --sides ppo,brax-ppo ;;
  vvc-ab-1) ab her ours timeout relabel_sb3 relabel_sb3_scaled goal_input flycraft utd1 ;;
  vvc-ab-2) ab msr msr msr_flycraft msr_no_widen sac ;;
  vvc-utd) ab utd ours utd1 ;;
  vvc-her) TOTAL=${TOTAL:-1000000} WORKERS=${WORKERS:-2} EVAL_EVERY=${EVAL_EVERY:-32} ab her-utd1 utd1 msr_utd1 ;;
  *) echo "unknown step $step"; exit 2 ;;
esac
