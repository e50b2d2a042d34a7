#!/usr/bin/env bash
# The GPU machine's work as named steps, each one device call of at most ~9 minutes:
#
#   bash benchmarks/gpu.sh STEP OUT_DIR [MERGE_JSON ...]
#
# Steps:
#   vvc-ab-1   HER on VVC, 5e5 steps, 3 seeds: ours against each of the authors' rules alone and all
#              together, and at one gradient step per env step (benchmarks/vvc_ab.py; all 21 runs at once on the host's 16 cores, one simulator
#              process each; a run still short of its steps after 6 min of training stops and says so)
#   vvc-ab-2   the same for MSR-HER and GC-SAC
#   vvc-ab-short  what fits about 6 minutes: HER 3e5 steps, 2 seeds, ours against each rule alone and
#              at one gradient step per env step (12 runs at once)
#   vvc-ab-tiny   about 4 minutes: HER 2e5 steps, 2 seeds, ours / the authors' rules / one update per step
# MERGE_JSON: earlier vvc_ab JSONs (e.g. the committed one) whose runs are kept, not rerun.
# KILL=seconds (default 560) cuts the runs still going; TB=minutes (default 6) of training per run,
# after which a run short of its steps stops, evaluates and says so: shorten both for a shorter call.
# Everything it writes goes to OUT_DIR in at most 8 files (what a device call brings back):
# the merged JSON, the run dirs and logs as one .tgz, and this step's log.
set -u
step=${1:?step}
out=${2:?out dir}
shift 2
source "$(dirname "$0")/device_env.sh"
tag=$(python -c "from msr_jax.runner.devices import device_tag; print(device_tag())") || exit 1
merge=()
[ $# -gt 0 ] && merge=(--merge "$@")
ab() {  # name, then vvc_ab.py's options
  local name=$1; shift
  python benchmarks/vvc_ab.py "$@" --workers 1 --deadline 120 --kill-after "${KILL:-560}" --out /tmp/ab \
    --json "$out/vvc_ab-$name-$tag.json" --archive "$out/vvc_ab-$name-runs.tgz" "${merge[@]}" \
    2>&1 | tee "$out/vvc_ab-$name-$tag.log"
}
case $step in
  vvc-ab-1) ab her --variants ours timeout relabel_sb3 relabel_sb3_scaled goal_input flycraft utd1 \
              --seeds 3 --jobs 21 --extra "--eval-episodes 200 --continuity-goals 0 --time-budget ${TB:-6}" ;;
  vvc-ab-2) ab msr --variants msr msr_no_widen msr_flycraft sac --seeds 3 --jobs 12 \
              --extra "--eval-episodes 200 --continuity-goals 2 --time-budget ${TB:-6}" ;;
  vvc-ab-short) ab her --variants ours timeout relabel_sb3 relabel_sb3_scaled goal_input utd1 --seeds 2 \
              --jobs 12 --total-steps 300000 --extra "--eval-episodes 200 --continuity-goals 0 --time-budget ${TB:-4}" ;;
  vvc-ab-tiny) ab her --variants ours flycraft utd1 --seeds 2 --jobs 6 --total-steps 200000 \
              --extra "--eval-episodes 100 --continuity-goals 0 --time-budget ${TB:-2.5}" ;;
  *) echo "unknown step $step"; exit 2 ;;
esac
