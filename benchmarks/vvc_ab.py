"""A/B of VVC's semantics: named variants of one `train.py` command, each over the same seeds and
steps, several runs at once on this machine's cores, merged into one JSON.

    python benchmarks/vvc_ab.py --variants ours timeout flycraft --seeds 3 --jobs 6 --workers 3 \\
        --deadline 420 --out /tmp/ab --json benchmarks/results/vvc_ab-<device>.json

A variant is a name in `VARIANTS` (the extra `train.py` options over `--base`, by default
`--algo her --task vvc`; `--base "--algo ppo --task push"` A/Bs GC-PPO's options on Push).
Runs are started in variant order, seed by seed, `--jobs` at a time, each with `--workers`
simulator processes (`VVC_WORKERS`); none starts after `--deadline` seconds, and one still going at
`--kill-after` is stopped and recorded as cut. A run dir that already holds a summary of all its
steps is read, not rerun; one that stopped short of them (its time budget, or cut with a
checkpoint) is resumed (`train.py --resume`, the extra options' `--time-budget` again), so a
table longer than one call grows over calls on one machine. `--merge` takes the runs of earlier
JSONs of this script (another call, another
machine of the same kind): each run keeps the machine it ran on, and the JSON says which runs came
from where. `--archive` packs the run dirs (no checkpoints) and their logs into one .tgz.
The JSON's `curves` keep each run's learning curve: env steps, training success and, where
`--eval-every` asks for it, deterministic success.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

BASE = "--algo her --task vvc"
FLYCRAFT = "--vvc.timeout terminate --vvc.relabel sb3 --vvc.goal-input flycraft"  # all of the authors' rules
UTD1 = "--algo.updates-per-step 16"  # one gradient step per env step, as the paper's single env
# (the fast preset's own on an accelerator; on a CPU it makes 4 per vector step, `utd4`)
# name -> the options over BASE (and over the fast preset's defaults) that make the variant.
VARIANTS = {
    "ours": "",
    "timeout": "--vvc.timeout terminate",
    "relabel_sb3": "--vvc.relabel sb3",
    "relabel_sb3_scaled": "--vvc.relabel sb3_scaled",
    "goal_input": "--vvc.goal-input flycraft",
    "flycraft": FLYCRAFT,
    "flycraft_bug": FLYCRAFT.replace("relabel sb3", "relabel sb3_scaled"),
    "utd1": UTD1,
    "utd4": "--algo.updates-per-step 4",
    "timeout_utd1": f"--vvc.timeout terminate {UTD1}",
    "relabel_sb3_utd1": f"--vvc.relabel sb3 {UTD1}",
    "flycraft_utd1": f"{FLYCRAFT} {UTD1}",
    "msr": "--msr",
    "msr_utd1": f"--msr {UTD1}",
    "msr_timeout": "--msr --vvc.timeout terminate",
    "msr_no_widen": "--msr --algo.msr.no-widen-goal-box",
    "msr_beta0": "--msr --algo.msr.beta 0",
    "msr_flycraft": f"--msr {FLYCRAFT}",
    "sac": "--algo sac",
    "sac_timeout": "--algo sac --vvc.timeout terminate",
    # any task's PPO (over --base "--algo ppo --task ..."): 8x the minibatches per epoch at the
    # same gradient compute (the paper's PPO makes 80 updates per 8,192 env steps, the fast preset 40
    # per 65,536 on a CPU and per 131,072 on an accelerator)
    "ppo": "",
    "ppo_mb1024": "--algo.minibatch-size 1024",
    # the policy's initial noise at std 0.5 instead of 1 (deterministic Push success at 21M steps on
    # one H100 was 60.5 % where the stochastic policy's in training was 37 %)
    "ppo_std05": "--algo.log-std-init -0.693",
}
SUMMARY_KEYS = ("success_rate", "return_mean", "episode_length", "steps", "wall_time_s", "train_time_s",
                "compile_time_s", "eval_time_s", "steps_per_second", "train_msr_kl", "train_msr_active",
                "kl_adjacent_x0.1", "return_gap_x0.1", "adjacent_success_rate_x0.1")


def command(variant: str, seed: int, total_steps: int | None, extra: str, base: str = BASE) -> list[str]:
    opts = f"{base} {VARIANTS[variant]} {extra}".split()
    if "--algo" in opts[2:]:  # the variant names its own algorithm
        opts = opts[2:]
    steps = [] if total_steps is None else ["--total-steps", str(total_steps)]
    return ["train.py", *opts, "--seed", str(seed), *steps, "--no-progress"]


def read_run(run_dir: Path) -> dict | None:
    path = run_dir / "summary.json"
    if not path.exists():
        return None
    s = json.loads(path.read_text())
    return {**{k: s.get(k) for k in SUMMARY_KEYS}, "machine": s.get("machine")}


def read_curve(run_dir: Path) -> list[list[float | None]]:
    """[env steps, training success, periodic deterministic success] per chunk of the run's
    metrics.csv, None where the chunk ended no episode or had no evaluation."""
    from msr_jax.eval.plots import read_csv_columns

    try:
        m = read_csv_columns(run_dir / "metrics.csv")
    except (OSError, ValueError):  # no file, or no chunk yet
        return []
    nan = np.full(len(m["chunk"]), np.nan)
    rows = {}  # a resumed chunk is logged again: the last row wins
    for i, chunk in enumerate(m["chunk"]):
        rows[int(chunk)] = [float(x) if x == x else None
                            for x in (m["env_steps"][i], m["success_rate"][i], m.get("eval_success_rate", nan)[i])]
    return [rows[k] for k in sorted(rows)]


def stats(values: list[float]) -> dict:
    """Mean and population std over the seeds that have the value, as reproduce's tables."""
    from msr_jax.eval.table import mean_std

    values = [float("nan") if v is None else v for v in values]
    mean, std = mean_std(values)
    return {"mean": mean, "std": std, "n": sum(v == v for v in values)}


def summarise(runs: list[dict], variants: list[str]) -> dict:
    table = {}
    for name in variants:
        done = [r for r in runs if r["variant"] == name and r.get("result")]
        table[name] = {
            "options": VARIANTS.get(name, "?"),
            "seeds": sorted(r["seed"] for r in done),
            **{k: stats([r["result"][k] for r in done])
               for k in ("success_rate", "return_mean", "episode_length", "steps")},
        }
    return table


def cell(row: dict, total_steps: int | None = None) -> str:
    """A table row as docs/tasks.md quotes it: deterministic success (mean ± std over the seeds, %),
    J and the seeds, with the env steps where a run stopped short of `total_steps` or the seeds'
    differ."""
    sr, ret, steps = row["success_rate"], row["return_mean"], row.get("steps")
    if sr["mean"] is None:
        return "no run finished"
    spread = f" ± {100 * sr['std']:.1f}" if sr["n"] > 1 else ""
    text = f"{100 * sr['mean']:.1f}{spread} % (J {ret['mean']:.0f}, {sr['n']} seed{'s' if sr['n'] > 1 else ''})"
    if steps and (steps["std"] or (total_steps and steps["mean"] < total_steps)):
        text += f" at {steps['mean']:,.0f}" + (f" ± {steps['std']:,.0f}" if steps["std"] else "") + " steps"
    return text.replace("-", "−")


def _record(entry: dict, run_dir: Path, curves: dict, **more) -> dict:
    """The JSON's entry of a run that ended (its result, None if it left no summary); its
    learning curve into `curves` under the run dir's name."""
    curves[run_dir.name] = read_curve(run_dir)
    return {**entry, "result": read_run(run_dir), **more}


def run_state(run_dir: Path) -> str:
    """"done" (a summary of all its steps), "short" (a summary short of them, or a checkpoint
    without a summary: resumable) or "new"."""
    try:
        s = json.loads((run_dir / "summary.json").read_text())
        return "done" if s["steps"] >= s["planned_steps"] else "short"
    except (OSError, ValueError, KeyError):
        ckpts = run_dir / "checkpoints"
        return "short" if ckpts.is_dir() and any(p.name.isdigit() for p in ckpts.iterdir()) else "new"


def resume_command(run_dir: Path, extra: str) -> list[str]:
    """`train.py --resume` of a run that stopped short, with the extra options' time budget again."""
    opts = extra.split()
    budget = opts[opts.index("--time-budget"):][:2] if "--time-budget" in opts else []
    return ["train.py", "--resume", str(run_dir), *budget, "--no-progress"]


def launch(plan, out: Path, jobs: int, workers: int, deadline: float, kill_after: float, total_steps, extra,
           base: str = BASE):
    """Run `plan` [(variant, seed)] `jobs` at a time; the runs with their results, and each run's
    learning curve by run name."""
    t0, queue, live, runs, curves = time.monotonic(), list(plan), [], [], {}
    env = {**os.environ, "VVC_WORKERS": str(workers), "PYTHONUNBUFFERED": "1",
           "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}  # several processes share the one accelerator
    while queue or live:
        now = time.monotonic() - t0
        while queue and len(live) < jobs and now < deadline:
            variant, seed = queue.pop(0)
            name = f"{variant}-s{seed}"
            run_dir = out / name
            cmd = command(variant, seed, total_steps, extra, base) + ["--run-dir", str(run_dir), "--overwrite"]
            entry = {"variant": variant, "seed": seed, "command": "python " + shlex.join(cmd[:-3])}
            state = run_state(run_dir)
            if state == "done":
                runs.append(_record(entry, run_dir, curves, source="run dir found"))
                continue
            if state == "short":  # trains on from its checkpoint
                cmd, entry = resume_command(run_dir, extra), {**entry, "resumed": True}
            log = open(out / f"{name}.log", "a" if state == "short" else "w")
            proc = subprocess.Popen([sys.executable, *cmd], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env)
            live.append((entry, run_dir, proc, log, time.monotonic()))
            print(f"[{now:6.0f} s] {'resumed' if state == 'short' else 'started'} {name}", flush=True)
        if queue and now >= deadline:
            runs += [{"variant": v, "seed": s, "result": None, "status": "not started (deadline)"} for v, s in queue]
            queue = []
        for item in list(live):
            entry, run_dir, proc, log, started = item
            cut = now >= kill_after and proc.poll() is None
            if cut:
                proc.kill()
            if proc.poll() is None:
                continue
            live.remove(item)
            log.close()
            run = _record(entry, run_dir, curves, process_wall_s=time.monotonic() - started)
            result = run["result"]
            run["status"] = "cut at --kill-after" if cut else ("ok" if result else f"failed (exit {proc.returncode})")
            runs.append(run)
            print(f"[{now:6.0f} s] {run_dir.name}: {run['status']}"
                  + (f", success {result['success_rate']:.3f} at {result['steps']} steps" if result else ""),
                  flush=True)
        time.sleep(1.0)
    return runs, curves


def read_merged(paths: list[str], total_steps: int | None) -> tuple[list[dict], dict]:
    """The finished runs of earlier JSONs of this script, each (variant, seed) once (the first file
    that has it wins), and their curves. A run trained by the call that wrote its file is sourced to
    that file and its time; a file of other steps per run is refused."""
    runs, curves, have = [], {}, set()
    for path in paths:
        data = json.loads(Path(path).read_text())
        if data.get("total_steps") != total_steps:
            raise SystemExit(f"error: {path} trained {data.get('total_steps')} steps per run, this call "
                             f"{total_steps}: an A/B compares runs of the same steps")
        for r in data["runs"]:
            if not r.get("result") or (r["variant"], r["seed"]) in have:
                continue
            have.add((r["variant"], r["seed"]))
            own = r.get("source") in (None, "this call", "run dir found")
            runs.append({**r, "source": f"{Path(path).name} of {data.get('time')}" if own else r["source"]})
        curves = {**data.get("curves", {}), **curves}
    return runs, curves


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variants", nargs="+", default=["ours", "flycraft"], choices=sorted(VARIANTS))
    p.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 of every variant")
    p.add_argument("--total-steps", type=int, default=None, help="env steps per run (default: the preset's)")
    p.add_argument("--extra", default="", help="train.py options added to every run")
    p.add_argument("--base", default=BASE, help="the train.py options every variant starts from")
    p.add_argument("--jobs", type=int, default=4, help="runs at once")
    p.add_argument("--workers", type=int, default=4, help="simulator processes per run")
    p.add_argument("--deadline", type=float, default=float("inf"), help="seconds after which no run starts")
    p.add_argument("--kill-after", type=float, default=float("inf"), help="seconds after which runs are cut")
    p.add_argument("--out", required=True, help="where the run dirs and logs go")
    p.add_argument("--json", required=True, help="the merged result file")
    p.add_argument("--merge", nargs="*", default=[], help="earlier JSONs of this script to take runs from")
    p.add_argument("--archive", default=None, help="a .tgz of the run dirs (no checkpoints) and logs")
    args = p.parse_args(argv)
    for name in ("jobs", "workers", "seeds"):
        if getattr(args, name) < 1:
            raise SystemExit(f"error: --{name} must be >= 1")
    import envs
    from msr_jax.runner.devices import machine_info

    envs.setup()  # the XLA:CPU flags, before anything starts a JAX backend
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    earlier, earlier_curves = read_merged(args.merge, args.total_steps)
    have = {(r["variant"], r["seed"]) for r in earlier}
    plan = [(v, s) for s in range(args.seeds) for v in args.variants if (v, s) not in have]
    print(f"{len(plan)} run(s) to go, {len(have)} taken from {', '.join(args.merge) or 'no earlier file'}", flush=True)
    runs, curves = launch(plan, out, args.jobs, args.workers, args.deadline, args.kill_after, args.total_steps,
                          args.extra, args.base)
    runs = earlier + [{**r, "source": r.get("source", "this call")} for r in runs]
    curves = {**earlier_curves, **curves}
    variants = list(dict.fromkeys([*(r["variant"] for r in earlier), *args.variants]))
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    result = {"benchmark": "vvc_ab", "base": f"python train.py {args.base}", "total_steps": args.total_steps,
              "extra": args.extra, "jobs": args.jobs, "workers_per_run": args.workers, "commit": commit,
              "machine": machine_info(), "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
              "merged_from": args.merge, "table": summarise(runs, variants), "runs": runs,
              "curves": curves}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=2))
    for name, row in result["table"].items():
        print(f"{name:20s} {cell(row, args.total_steps):40s} {row['options']}")
    if args.archive:
        with tarfile.open(args.archive, "w:gz") as tar:
            for path in sorted(out.iterdir()):
                tar.add(path, arcname=path.name,
                        filter=lambda ti: None if "/checkpoints" in ti.name or ti.name.endswith(".msgpack") else ti)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
