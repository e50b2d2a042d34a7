"""Wall time from start to the first evaluation at >= a success threshold, per row of the paper.

    python benchmarks/time_to_success.py --task reach                 # the six rows, fast preset
    python benchmarks/time_to_success.py --task point --rows her,ppo --threshold 0.9

Each row trains as `train.py` would (the preset of this machine, or of `--shape`), with the periodic
evaluation after every chunk (`--eval-every 1`, its 100 episodes, no continuity grid)
and the run stopping at the first evaluation that reaches the threshold
(`--target-success`). From the run's timing.csv: the wall time to that evaluation,
split into setup (init, and the wait for the chunk's compilation, which runs beside
it: `compile_s` of it), training and evaluation. A row that never gets
there reports its totals and `reached: false`. Writes
benchmarks/results/time_to_success-<task>-<device>.json.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax

import envs
from msr_jax.config_json import to_json
from msr_jax.experiment import Experiment, build
from msr_jax.plan import ROWS, parse_rows
from msr_jax.runner import compile_cache
from msr_jax.runner.devices import device_tag, machine_info
from msr_jax.runner.loop import run


def one_row(task: str, key: str, threshold: float, preset: str, total_steps: int | None, run_dir: Path,
            shape: str = "auto") -> dict:
    algo, msr, name = ROWS[key]
    exp = Experiment.from_preset(algo, task, preset, msr=msr, shape=shape)
    if total_steps is not None:
        exp = exp.with_algo(total_steps=total_steps)
    exp = exp.with_run(run_dir=str(run_dir), eval_every=1, eval_episodes=100, continuity_goals=0,
                       target_success=threshold, checkpoint_every=10_000, progress=False)
    agent, env = build(exp)
    t0 = time.perf_counter()
    try:
        out = run(agent, env, exp.run, config=to_json(exp))
    finally:
        env.close()
    wall = time.perf_counter() - t0
    return {"row": key, "name": name, **to_threshold(run_dir, threshold, out["summary"]), "wall_s": wall,
            "config": json.loads(json.dumps(to_json(exp)))["experiment"]["algo"]}


def to_threshold(run_dir: Path, threshold: float, s: dict) -> dict:
    """From a run dir's timing.csv and metrics.csv (and its summary `s`): the wall time to the
    first periodic evaluation at >= `threshold`, split into setup, training and evaluation."""
    with open(run_dir / "timing.csv") as f:
        timing = list(csv.DictReader(f))
    with open(run_dir / "metrics.csv") as f:
        metrics = list(csv.DictReader(f))
    hit = next((i for i, r in enumerate(metrics) if float(r["eval_success_rate"]) >= threshold), None)
    upto = timing[: (hit + 1) if hit is not None else len(timing)]
    return {
        "reached": hit is not None, "threshold": threshold,
        "seconds_to_threshold": float(upto[-1]["wall_time_s"]) if hit is not None else None,
        "steps_to_threshold": int(float(metrics[hit]["env_steps"])) if hit is not None else None,
        "success_at_stop": float(metrics[len(upto) - 1]["eval_success_rate"]),
        "setup_s": s["setup_time_s"], "compile_s": s["compile_time_s"],
        "train_s": sum(float(r["chunk_s"]) for r in upto),
        "eval_s": sum(float(r["eval_s"]) for r in upto),
        "chunks": len(upto), "steps_per_second": s["steps_per_second"],
    }


def main(argv=None):
    envs.setup()  # the XLA:CPU flags, before anything starts a JAX backend
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="reach")
    p.add_argument("--rows", default=None, help="comma-separated rows (default: all six)")
    p.add_argument("--threshold", type=float, default=0.9)
    p.add_argument("--preset", default="fast")
    p.add_argument("--total-steps", type=int, default=None, help="cap per row (default: the preset's)")
    p.add_argument("--shape", default="auto", choices=["auto", "cpu", "accelerator"],
                   help="the fast preset's shape (default: this machine's)")
    p.add_argument("--out", default="benchmarks/results")
    p.add_argument("--tag", default=None, help="file-name tag (default: the device)")
    args = p.parse_args(argv)
    compile_cache.enable(False)  # time what a first run costs
    tag = args.tag or device_tag()
    out = Path(args.out) / f"time_to_success-{args.task}-{tag}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {"benchmark": "time_to_success", "task": args.task, "preset": args.preset, "device": tag,
              "backend": jax.default_backend(), "machine": machine_info(), "command": " ".join(sys.argv),
              "rows": []}
    with tempfile.TemporaryDirectory() as tmp:
        for key in parse_rows(args.rows):
            r = one_row(args.task, key, args.threshold, args.preset, args.total_steps, Path(tmp) / key, args.shape)
            result["rows"].append(r)
            out.write_text(json.dumps(result, indent=2) + "\n")  # after every row: a cut-off run keeps them
            print(f"{r['name']}: {'reached' if r['reached'] else 'NOT reached'} {args.threshold:.0%} "
                  f"in {r['seconds_to_threshold'] or r['wall_s']:.1f} s (compile {r['compile_s']:.1f}, "
                  f"train {r['train_s']:.1f}, eval {r['eval_s']:.1f}; {r['steps_to_threshold']} steps)", flush=True)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
