"""What a new user waits for: `python train.py` runs as typed, timed from the process start
to its exit (summary.json written), with the run's own split of that time and what its clock
leaves out: the start before its "compiling:" line and the exit after its "results in" line.

    python benchmarks/default_runs.py --task reach --runs "ppo" "her" "her --msr"

Each entry of --runs is the rest of a `train.py --algo ...` command line (the preset's
defaults otherwise: this machine's shape, 1000 evaluation episodes, 100 continuity
goals). The persistent compile cache is off unless --cache, so the numbers are a
first run's. Writes benchmarks/results/default_runs-<task>-<device>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def timed(cmd: list, timeout: float) -> tuple[int, list, str, float]:
    """Run `cmd`: its exit code, its stdout lines each with the second it came at, its stderr
    and its wall time (a run past `timeout` is killed: code -9)."""
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0, lines, err = time.perf_counter(), [], []
    readers = [threading.Thread(target=lambda: lines.extend((time.perf_counter() - t0, x) for x in p.stdout)),
               threading.Thread(target=lambda: err.extend(p.stderr))]
    for r in readers:
        r.start()
    try:
        p.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()
    wall = time.perf_counter() - t0
    for r in readers:
        r.join()
    return p.returncode, lines, "".join(err), wall


def outside_the_run(lines: list, wall: float) -> dict:
    """What the run's own clock leaves out: from the process start to its "compiling:" line
    (imports, the backend's start, the env built) and from its last line ("results in ...") to
    its exit; None where the line is missing."""
    compiling = next((t for t, x in lines if x.startswith("compiling:")), None)
    last = next((t for t, x in reversed(lines) if x.startswith("results in ")), None)
    return {"start_s": compiling, "exit_s": None if last is None else wall - last}


def one(task: str, rest: str, run_dir: Path, cache: bool, timeout: float) -> dict:
    cmd = [sys.executable, str(ROOT / "train.py"), "--algo", *shlex.split(rest), "--task", task, "--no-progress",
           "--run-dir", str(run_dir)] + ([] if cache else ["--no-compile-cache"])
    code, lines, stderr, wall = timed(cmd, timeout)
    stdout = "".join(x for _, x in lines)
    print(stdout[-2000:], stderr[-2000:], sep="\n", flush=True)
    out = {"command": "python train.py --algo " + rest + f" --task {task}", "returncode": code, "wall_s": wall,
           **outside_the_run(lines, wall)}
    if code != 0 or not (run_dir / "summary.json").exists():
        return {**out, "error": stderr.strip().splitlines()[-1:] or ["no summary.json"]}
    s = json.loads((run_dir / "summary.json").read_text())
    exp = json.loads((run_dir / "config.json").read_text())["experiment"]
    keys = ("success_rate", "return_mean", "kl_adjacent", "adjacent_success_rate", "num_achievable", "kl_worst",
            "return_gap_worst", "worst_adjacent_success_rate", "worst_case_steps", "steps",
            "steps_per_second", "setup_time_s", "compile_time_s", "train_time_s", "eval_time_s", "eval_timings",
            "wall_time_s")
    return {**out, **{k: s.get(k) for k in keys}, "shape": exp["shape"], "algo": exp["algo"],
            "machine": s["machine"]}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="reach")
    p.add_argument("--runs", nargs="+", default=["ppo", "her", "her --msr"])
    p.add_argument("--cache", action="store_true", help="keep the persistent compile cache on")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds per run")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--tag", default=None)
    args = p.parse_args(argv)
    import envs
    from msr_jax.runner.devices import device_tag

    envs.setup()  # the XLA:CPU flags, before anything starts a JAX backend
    tag = args.tag or device_tag()
    path = Path(args.out) / f"default_runs-{args.task}-{tag}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, rest in enumerate(args.runs):
            rows.append(one(args.task, rest, Path(tmp) / f"run{i}", args.cache, args.timeout))
            r = rows[-1]
            print(f"{r['command']}: {r['wall_s']:.1f} s, success {r.get('success_rate')}", flush=True)
            # rewritten after every run: a call cut short keeps the runs it finished
            path.write_text(json.dumps({"benchmark": "default_runs", "task": args.task, "device": tag,
                                        "compile_cache": args.cache, "xla_flags": os.environ.get("XLA_FLAGS", ""),
                                        "command": " ".join(sys.argv), "runs": rows,
                                        "complete": len(rows) == len(args.runs)}, indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    main()
