"""How long a finished run takes to end: `python train.py` as it ends (`signals.leave`: exit
handlers, then out) against the same run returning to a Python that tears itself down (every
compiled program and module freed one by one), interleaved in one process.

    python benchmarks/process_exit.py --repeats 3

Each repeat runs `--run` both ways in fresh processes, the compile cache on (after the first,
every run loads the same programs); `exit_s` is the time from the run's "results in" line to
the process's end. Writes benchmarks/results/process_exit-<device>.json.
"""

from __future__ import annotations

import argparse
import json
import shlex
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from default_runs import ROOT, outside_the_run, timed  # noqa: E402 (default_runs puts the checkout on the path)

RESULTS = ROOT / "benchmarks" / "results"
TINY_REACH = ("--algo ppo --task reach --shape accelerator --num-envs 64 --total-steps 8192 --algo.minibatch-size 512 "
              "--eval-episodes 64 --continuity-goals 2 --continuity-grid 3 --worst-case-steps 2 --eval-batch 64 "
              "--log none --no-progress")
# The run handed back to Python's own exit: `main` returns, the interpreter finalises.
TEARDOWN = "import sys; from msr_jax.cli import main; main(sys.argv[1:])"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", default=TINY_REACH, help="train.py's options")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--timeout", type=float, default=600.0, help="seconds per run")
    p.add_argument("--out", default=str(RESULTS))
    p.add_argument("--tag", default=None)
    args = p.parse_args(argv)
    if args.repeats < 1:
        p.error("--repeats must be >= 1")
    import envs
    from msr_jax.runner.devices import device_tag, machine_info

    envs.setup()
    tag = args.tag or device_tag()
    ways = {"leave": [sys.executable, str(ROOT / "train.py")],
            "teardown": [sys.executable, "-c", TEARDOWN]}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            for way, head in ways.items():
                cmd = [*head, *shlex.split(args.run), "--run-dir", f"{tmp}/{way}{i}"]
                code, lines, stderr, wall = timed(cmd, args.timeout)
                if code != 0:
                    raise SystemExit(f"{way}: exit {code}: {stderr.strip().splitlines()[-1:]}")
                rows.append({"way": way, "repeat": i, "wall_s": wall, **outside_the_run(lines, wall)})
                print(f"{way} {i}: exit {rows[-1]['exit_s']:.2f} s of {wall:.1f} s", flush=True)
    median = {w: statistics.median(r["exit_s"] for r in rows if r["way"] == w) for w in ways}
    out = {"benchmark": "process_exit", "device": tag, "machine": machine_info(), "command": " ".join(sys.argv),
           "run": args.run, "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "rows": rows, "median_exit_s": median,
           "teardown_over_leave": median["teardown"] / median["leave"]}
    path = Path(args.out) / f"process_exit-{tag}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"median exit: leave {median['leave']:.2f} s, teardown {median['teardown']:.2f} s; wrote {path}")


if __name__ == "__main__":
    main()
