"""How VVC's seeds share a machine: S seeds of HER in one process over one simulator pool
(`--num-seeds S`, every seed's step one host callback and every seed's gradient steps one
vmapped program) against S processes of one seed each running at once, and one seed alone.
Env steps/s of the learning chunks (training only, from each run's timing.csv), into one JSON.

    python benchmarks/vvc_seeds.py --seeds 2 --updates-per-step 4 --workers 2 --out /tmp/vs \\
        --json benchmarks/results/vvc_seeds-cpu-2core.json

A layout's rate is the sum over its processes of the median rate of their learning chunks (the
chunks after `--learning-starts`); the processes of `separate` start together, so their learning
chunks overlap. `--workers` simulator processes in all, split evenly over a layout's processes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

LAYOUTS = ("alone", "pooled", "separate")


def processes(layout: str, seeds: int) -> list[tuple[int, int]]:
    """[(first seed, seeds in the process)] of a layout."""
    if layout == "alone":
        return [(0, 1)]
    if layout == "pooled":
        return [(0, seeds)]
    return [(s, 1) for s in range(seeds)]


def command(first: int, num_seeds: int, args, run_dir: Path) -> list[str]:
    steps = args.chunk_steps * args.chunks
    return [sys.executable, "train.py", "--algo", "her", "--task", "vvc", "--seed", str(first),
            "--num-seeds", str(num_seeds), "--num-envs", str(args.num_envs),
            "--algo.updates-per-step", str(args.updates_per_step), "--algo.chunk-steps", str(args.chunk_steps),
            "--algo.learning-starts", str(args.learning_starts), "--total-steps", str(steps),
            "--eval-episodes", str(args.num_envs), "--continuity-goals", "0", "--log", "none", "--no-progress",
            *args.extra.split(), "--run-dir", str(run_dir), "--overwrite"]


def learning_rates(run_dir: Path, learning_starts: int, chunk_steps: int) -> list[float]:
    """Env steps/s (all the process's seeds) of the chunks that start at or after `learning_starts`."""
    from msr_jax.eval.plots import read_csv_columns

    m = read_csv_columns(run_dir / "timing.csv")
    return [float(r) for c, r in zip(m["chunk"], m["steps_per_second"]) if int(c) * chunk_steps >= learning_starts]


def run_layout(layout: str, args, out: Path) -> dict:
    """Start the layout's processes together, wait for them all; its row."""
    procs = processes(layout, args.seeds)
    workers = max(1, args.workers // len(procs))
    env = {**os.environ, "VVC_WORKERS": str(workers), "PYTHONUNBUFFERED": "1",
           "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}  # several processes share one accelerator
    t0, live = time.monotonic(), []
    for first, n in procs:
        run_dir = out / f"{layout}-s{first}"
        log = open(out / f"{layout}-s{first}.log", "w")
        live.append((run_dir, log, subprocess.Popen(command(first, n, args, run_dir), cwd=ROOT, env=env,
                                                    stdout=log, stderr=subprocess.STDOUT)))
    for _, log, proc in live:
        if proc.wait() != 0:
            raise SystemExit(f"error: {layout}: train.py exited {proc.returncode}; see {log.name}")
        log.close()
    wall = time.monotonic() - t0
    rates = [learning_rates(d, args.learning_starts, args.chunk_steps) for d, _, _ in live]
    if not all(rates):
        raise SystemExit(f"error: {layout}: no learning chunk; raise --chunks above "
                         f"--learning-starts / --chunk-steps")
    total = float(sum(np.median(r) for r in rates))
    return {"layout": layout, "processes": len(procs), "seeds_per_process": procs[0][1],
            "workers_per_process": workers, "chunk_env_steps_per_s": rates, "env_steps_per_s": total,
            "env_steps_per_s_per_seed": total / args.seeds if layout != "alone" else total, "wall_s": wall}


def ratios(rows: list[dict]) -> dict:
    """Env steps/s of each layout over every other's (all seeds for pooled and separate, one for alone)."""
    rate = {r["layout"]: r["env_steps_per_s"] for r in rows}
    return {f"{a}/{b}": rate[a] / rate[b] for a in rate for b in rate if a != b}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--layouts", nargs="+", default=list(LAYOUTS), choices=LAYOUTS)
    p.add_argument("--num-envs", type=int, default=16, help="aircraft per seed")
    p.add_argument("--updates-per-step", type=int, default=4, help="gradient steps per vector step")
    p.add_argument("--chunk-steps", type=int, default=4000, help="env steps per seed per chunk")
    p.add_argument("--chunks", type=int, default=3)
    p.add_argument("--learning-starts", type=int, default=4000)
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="simulator processes in all")
    p.add_argument("--extra", default="", help="train.py options added to every run")
    p.add_argument("--out", required=True, help="where the run dirs and logs go")
    p.add_argument("--json", required=True)
    args = p.parse_args(argv)
    for name in ("seeds", "num_envs", "updates_per_step", "chunk_steps", "chunks", "workers"):
        if getattr(args, name) < 1:
            raise SystemExit(f"error: --{name.replace('_', '-')} must be >= 1")
    import envs
    from msr_jax.runner.devices import machine_info

    envs.setup()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for layout in args.layouts:
        rows.append(run_layout(layout, args, out))
        print(f"{layout:9s} {rows[-1]['env_steps_per_s']:8.0f} env steps/s ({rows[-1]['processes']} process(es), "
              f"{rows[-1]['wall_s']:.0f} s)", flush=True)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    result = {"benchmark": "vvc_seeds", "argv": sys.argv[1:] if argv is None else argv, "commit": commit,
              "machine": machine_info(), "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "seeds": args.seeds,
              "updates_per_step": args.updates_per_step, "rows": rows, "ratios": ratios(rows)}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=2))
    for k, v in result["ratios"].items():
        print(f"{k:20s} {v:.2f}")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
