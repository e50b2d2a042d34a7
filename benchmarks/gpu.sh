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
#                 --xla_gpu_autotune_level=0 (FLAGS='|<set>|<set>': other XLA flag sets, '|'-separated,
#                 the empty one XLA's defaults, FLAGS= those alone; SEED_AXIS='map vmap': the chunk also under
#                 jax.vmap), with XLA's compile timers logged (compile_time.py); then the PPO run's final
#                 evaluation compiled ahead with XLA on 1 and on all cores (EVAL_WORKERS='1 16'; empty: not)
#   default-runs  `python train.py --algo ppo|her|her --msr --task reach` as typed, first run, start to
#                 summary (default_runs.py); RUNS='...' gives other runs (each the rest of a `--algo`
#                 command line) and TAG a suffix of the file name
#   time-to-success  wall time to 90 % success of the six Reach rows (ROWS=her,her-msr: those rows;
#                 TAG: a suffix of the file name)
#   panda-speed   what the Panda tasks cost on one call: MJX Reach and Push at 4096 envs with and without
#                 the table contacts (FLOPs and bytes beside), `train.py --algo ppo|her --task reach` as
#                 typed, cold, and the time to 90 % success of GC-PPO and HER on Reach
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
#   vvc-ab-utd HER on VVC at one gradient step per env step: ours, the terminal timeout, SB3's relabelling
#              and all of the authors' rules (utd1, timeout_utd1, relabel_sb3_utd1, flycraft_utd1), and the
#              CPU shape's 4 per vector step (utd4); a run its time budget (TB) stops resumes on the next
#              call of the step on the same machine, so SEEDS=3 TOTAL=500000 grows over calls
# On an accelerator the fast preset's VVC HER already takes one gradient step per env step: there
# `ours` is `utd1`, and `utd4` is the CPU shape's ratio.
#   vvc-her    HER and MSR-HER on VVC at one gradient step per env step (utd1, msr_utd1), SEEDS seeds
#              (default 3) of TOTAL steps (default 1e6), WORKERS simulator processes each (default 2),
#              deterministic success every EVAL_EVERY chunks of 8,000 steps (default 32)
#   vvc-seeds  HER on VVC at one gradient step per env step, SEEDS seeds (default 5) three ways: one seed
#              alone, all of them in one process over one pool (--num-seeds), and one process each at
#              once; env steps/s of their learning chunks (benchmarks/vvc_seeds.py). The HER twin
#              itself, 5 seeds each of HER and MSR-HER in one program: ROWS=her,her-msr SEEDS=5 vvc-table
# MERGE_JSON: earlier vvc_ab JSONs (e.g. the committed one) whose runs are kept, not rerun.
# KILL=seconds (default 560) cuts the runs still going; TB=minutes (default 6) of training per run,
# after which a run short of its steps stops, evaluates and says so: shorten both for a shorter call.
# XLA_FLAGS, where set, reaches every step's processes (default_runs.py records it).
# DRY=1 runs a step at a tiny size on this machine to check the step itself (tests/test_gpu_sh.py
# runs every step so, on a CPU): its training runs take the accelerator's defaults (--shape
# accelerator: MJX, the worst-case search, the accelerator's envs, updates and batches) at a few
# envs and steps, and its timings one repeat of the smallest size. A dry step's options come last
# on its command lines, so they win over the step's own; its default runs keep the compile cache
# (default-runs and panda-speed share their programs). What a dry step writes is no result.
# The steps that time a row whose task only names what they time (compile-time, time-to-success,
# msr-sampler, vs-brax) run it on point when dry; default-runs and the table steps keep their task.
# Everything it writes goes to OUT_DIR in at most 8 files (what a device call brings back):
# the result JSONs (and their PNGs), archives of what has more files, and this step's log.
set -u
step=${1:?step}
out=${2:?out dir}
shift 2
[ -n "${NO_WHEELS:-}" ] || source "$(dirname "$0")/device_env.sh"  # NO_WHEELS: this machine's packages
dry=${DRY:+1}
if [ -n "$dry" ]; then  # the sizes of a dry step's runs (train.py options)
  tiny_eval="--shape accelerator --eval-episodes 4 --continuity-goals 2 --continuity-grid 3 --eval-batch 8 --log none"
  tiny_ppo="--num-envs 8 --algo.chunk-steps 256 --total-steps 512 $tiny_eval"
  tiny_sac="--num-envs 4 --algo.chunk-steps 400 --total-steps 800 --algo.learning-starts 600 --algo.batch-size 256 \
$tiny_eval"
  tiny_vvc="--algo.chunk-steps 128 --algo.learning-starts 64 --algo.batch-size 32 --algo.hidden 16 16 --eval-episodes 2"
  SEEDS=${SEEDS:-1} TOTAL=${TOTAL:-256} KILL=${KILL:-590} ALGOS=${ALGOS:-her} EVAL_WORKERS=${EVAL_WORKERS-2}
  # one row per table, each task's family and an algorithm default-runs leaves out
  case $step in reach-table) ROWS=${ROWS:-sac} ;; push-table) ROWS=${ROWS:-her-msr} ;; *) ROWS=${ROWS:-ppo} ;; esac
fi
tag=$(python -c "from msr_jax.runner.devices import device_tag; print(device_tag())") || exit 1
merge=()
[ $# -gt 0 ] && merge=(--merge "$@")
ab() {  # name, then the variants; SEEDS seeds of each, all at once
  local name=$1; shift
  local seeds=${SEEDS:-3}
  python benchmarks/vvc_ab.py --variants "$@" --seeds "$seeds" --jobs $(($# * seeds)) ${TOTAL:+--total-steps "$TOTAL"} \
    --extra "--eval-episodes 200 --continuity-goals 0 --eval-every ${EVAL_EVERY:-16} --time-budget ${TB:-6} ${dry:+$tiny_vvc}" \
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
tiny_timing=${dry:+--steps 2 --repeats 1}
throughput() {
  bench throughput --task reach --backend mjx --batches 1024 8192 65536 --steps 25 --repeats 2 ${dry:+--batches 4} \
    $tiny_timing
  bench throughput --task push --backend mjx --batches 1024 8192 32768 --steps 25 --repeats 2 ${dry:+--batches 4} \
    $tiny_timing
  bench throughput --task reach --backend mjx mujoco --batches 256 1024 4096 --steps 25 --repeats 2 \
    --tag "$tag-vs-mujoco-$(nproc)core" ${dry:+--batches 4} $tiny_timing
}
panda_speed() {
  local b=${dry:+4}
  bench throughput --task reach --backend mjx --batches "${b:-4096}" --steps 25 --repeats 3 --table-contacts on off \
    --cost --tag "$tag-table-contacts-cost" $tiny_timing
  bench throughput --task push --backend mjx --batches "${b:-4096}" --steps 25 --repeats 3 --table-contacts on off \
    --cost --tag "$tag-table-contacts-cost" $tiny_timing
  local runs=("ppo" "her")
  [ -n "$dry" ] && runs=("ppo $tiny_ppo")  # its command line; default-runs runs both dry
  bench default_runs --task reach --runs "${runs[@]}" --timeout 240 --tag "$tag-panda-speed" \
    ${dry:+--timeout 600 --cache}
  bench time_to_success --task reach --rows ppo,her --tag "$tag-panda-speed" \
    ${dry:+--task point --total-steps 8192 --shape accelerator}
}
compile_time() {  # XLA's compile timers in the children's logs, archived
  local task=${dry:+point} small=${dry:+--shape accelerator --chunks 1} flags=${FLAGS-|--xla_gpu_autotune_level=0}
  local axis=(--seed-axis ${SEED_AXIS:-map})
  # TF_CPP_MIN_LOG_LEVEL=0: without it the VMODULE lines (the HLO passes' and backend's timers) are dropped
  TF_CPP_MIN_LOG_LEVEL=0 TF_CPP_VMODULE=gpu_compiler=1,nvptx_compiler=1,gemm_fusion_autotuner=1,autotuner_util=1,gemm_algorithm_picker=1 \
    bench compile_time --algo ppo --task "${task:-reach}" --chunks 2 --flags "$flags" "${axis[@]}" \
    --logs /tmp/compile_time-logs ${TAG:+--tag "$TAG"} $small
  bench compile_time --algo her --task "${task:-reach}" --chunks 1 --flags "$flags" "${axis[@]}" ${TAG:+--tag "$TAG"} \
    $small
  local workers=${EVAL_WORKERS-1 $(nproc)}
  [ -z "$workers" ] || bench compile_time --algo ppo --task "${task:-reach}" --flags "" --eval-workers $workers \
    ${TAG:+--tag "$TAG"} $small
  tar czf "$out/compile_time-logs-$tag.tgz" -C /tmp compile_time-logs
}
default_runs() {
  local runs=("ppo" "her" "her --msr")
  [ -n "$dry" ] && runs=("ppo $tiny_ppo" "her $tiny_sac" "her --msr $tiny_sac")
  [ -n "${RUNS:-}" ] && IFS=';' read -ra runs <<< "$RUNS"
  bench default_runs --task reach --runs "${runs[@]}" --timeout 240 --tag "$tag$suffix" ${dry:+--timeout 600 --cache}
}
msr_sampler() {  # no MSR, uniform MSR and adversarial MSR (K = 1) on Reach, 5 seeds each, warm cache
  local runs=() algo seeds="--num-seeds 5${dry:+ $tiny_sac --num-seeds 1}" task=${dry:+point}
  for algo in ${ALGOS:-her sac}; do
    runs+=("$algo $seeds" "$algo --msr $seeds" "$algo --msr --algo.msr.sampler adversarial $seeds")
  done
  bench default_runs --task "${task:-reach}" --runs "${runs[@]}" --cache --timeout 150 --tag "$tag-msr-sampler" \
    ${dry:+--timeout 600}
}
tiny_table() {  # a dry table's run options: a chunk of 8 vector steps (vvc: one PPO rollout), 2 goals' grids
  local steps=64 goals=2
  [ "$1" = vvc ] && steps=4096 goals=0
  echo "--shape accelerator --num-envs 8 --total-steps $steps --chunk-steps $steps --eval-episodes 4 --eval-batch 8" \
    "--continuity-goals $goals --log none"
}
table() {  # TASK: the paper's six rows x SEEDS seeds (default 5), fast preset, into TABLE_DIR
  local task=$1 dir=${TABLE_DIR:-benchmarks/results/reproduce-$1-fast-$tag} rc merge=()
  [ -f "$dir/table.json" ] && merge=(--merge)  # the rows of the table there that this call does not train
  # Finished runs are reused and cut ones resume (--checkpoint-every 1), unless FORCE retrains.
  timeout "${KILL:-540}" python -m msr_jax.reproduce --task "$task" --seeds "${SEEDS:-5}" --preset fast \
    ${ROWS:+--rows "$ROWS"} "${merge[@]}" ${FORCE:+--force} ${COLD:+--no-compile-cache} --checkpoint-every 1 \
    --out "$dir" --no-progress ${TABLE_ARGS:-} \
    ${dry:+$(tiny_table "$task")}
  rc=$?
  [ "$rc" -eq 124 ] && echo "cut after ${KILL:-540} s: call this step again on this machine to go on"
  [ -d "$dir" ] && tar czf "$out/reproduce-$task-fast-$tag.tgz" --exclude=checkpoints -C "$(dirname "$dir")" \
    "$(basename "$dir")"
  return "$rc"
}
case $step in
  msr-overhead) logged bench msr_overhead --repeats 5 --sac-steps 500 --no-flops ${dry:+--repeats 1 --sac-steps 4 --n 1} ;;
  msr-precision) logged bench msr_overhead --algos sac --n 16 --repeats 3 --precision float32 bfloat16 \
                   --tag "$tag-precision" ${dry:+--repeats 1 --sac-steps 4} ;;
  # XLA's command buffers run a step's kernels as one graph whose nodes the profiler does not name
  # after their HLO ops (every kernel came out "unmatched"): off here, so each kernel maps to its op
  msr-profile) XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_command_buffer=" logged bench msr_profile \
                 --repeats 3 --chunks 3 ${dry:+--repeats 1 --chunks 1 --steps 4} ;;
  throughput) logged throughput ;;
  mujoco-threads) JAX_PLATFORMS=cpu logged bench throughput --task reach --backend mujoco --raw --batches 1024 \
                    --threads 1 2 4 8 16 --steps 50 --repeats 2 --tag "$tag-mujoco-threads" \
                    ${dry:+--batches 4 --threads 1 2} $tiny_timing ;;
  cpu-scaling) logged bench cpu_scaling --workers 1 2 4 8 16 --steps 40 --envs-per-worker 16 \
                 ${dry:+--workers 1 2 --steps 2 --envs-per-worker 2} ;;
  compile-time) logged compile_time ;;
  default-runs) logged default_runs ;;
  panda-speed) logged panda_speed ;;
  time-to-success) logged bench time_to_success --task reach ${ROWS:+--rows "$ROWS"} --tag "$tag$suffix" \
                     ${dry:+--task point --total-steps 8192 --shape accelerator} ;;
  reach-table) FORCE=1 COLD=1 logged table reach ;;
  push-table) logged table push ;;
  vvc-table) logged table vvc ;;
  table) logged table "${TASK:?TASK=<task>}" ;;
  msr-sampler) logged msr_sampler ;;
  vs-brax) logged bench vs_brax --task reach --sides ppo,brax-ppo ${dry:+--task point --quick --shape accelerator} ;;
  vvc-ab-1) ab her ours timeout relabel_sb3 relabel_sb3_scaled goal_input flycraft utd1 ;;
  vvc-ab-2) ab msr msr msr_flycraft msr_no_widen sac ;;
  vvc-utd) ab utd ours utd1 ;;
  vvc-ab-utd) ab utd-base utd1 timeout_utd1 relabel_sb3_utd1 flycraft_utd1 utd4 ;;
  vvc-seeds) logged timeout "${KILL:-540}" python benchmarks/vvc_seeds.py --seeds "${SEEDS:-5}" --updates-per-step 16 \
               --chunk-steps 8000 --chunks 3 --learning-starts 8000 --out /tmp/vvc-seeds --json "$out/vvc_seeds-$tag.json" \
               ${dry:+--seeds 2 --layouts pooled --num-envs 4 --chunk-steps 64 --chunks 2 --learning-starts 64 --workers 2 \
                 --extra "--algo.hidden 16 16 --algo.batch-size 32"} ;;
  vvc-her) TOTAL=${TOTAL:-1000000} WORKERS=${WORKERS:-2} EVAL_EVERY=${EVAL_EVERY:-32} ab her-utd1 utd1 msr_utd1 ;;
  *) echo "unknown step $step"; exit 2 ;;
esac
