"""How long the training chunk takes to compile, and how fast it then runs, under XLA flag sets.

    python benchmarks/compile_time.py --algo ppo --task reach --flags "|--xla_gpu_autotune_level=0"

Each flag set runs in a fresh process (XLA_FLAGS is read once, at start): it builds the
run's agent from the preset of this machine, compiles its chunk ahead of time (the
persistent cache off), then times `--chunks` chunks. Writes
benchmarks/results/compile_time-<algo>-<task>-<device>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def measure(algo: str, task: str, chunks: int) -> dict:
    """In this process: (compile seconds, steps/s of the chunks after it)."""
    import envs  # noqa: F401
    import jax

    from msr_jax import compile_cache
    from msr_jax.experiment import Experiment, build
    from msr_jax.run import TraceCounter

    compile_cache.enable(False)
    exp = Experiment.from_preset(algo, task, "fast")
    agent, env = build(exp)
    state = jax.jit(jax.vmap(agent.init))(jax.random.split(jax.random.PRNGKey(0), 1))
    chunk = jax.jit(TraceCounter(jax.vmap(agent.train_chunk)), donate_argnums=0)
    t0 = time.perf_counter()
    compiled = chunk.lower(state).compile()
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(chunks):
        t0 = time.perf_counter()
        state, m = compiled(state)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    env.close()
    return {"compile_s": compile_s, "chunk_s": times, "steps_per_chunk": agent.steps_per_chunk,
            "steps_per_second": agent.steps_per_chunk / min(times), "shape": exp.shape}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--algo", default="ppo")
    p.add_argument("--task", default="reach")
    p.add_argument("--flags", default="|--xla_gpu_autotune_level=0",
                   help="XLA flag sets separated by '|' (an empty one: the defaults)")
    p.add_argument("--chunks", type=int, default=3)
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        print(json.dumps(measure(args.algo, args.task, args.chunks)))
        return
    rows = []
    for flags in args.flags.split("|"):
        env = {**os.environ, "XLA_FLAGS": " ".join(x for x in (os.environ.get("XLA_FLAGS", ""), flags) if x)}
        cmd = [sys.executable, __file__, "--child", "--algo", args.algo, "--task", args.task,
               "--chunks", str(args.chunks)]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
        row = {"flags": flags, "process_s": time.perf_counter() - t0, "returncode": proc.returncode}
        try:
            row.update(json.loads(proc.stdout.strip().splitlines()[-1]))
        except (IndexError, ValueError):
            row["error"] = proc.stderr.strip().splitlines()[-3:]
        rows.append(row)
        print(json.dumps(row), flush=True)
    import envs  # noqa: F401
    from msr_jax.run import device_tag, machine_info

    path = Path(args.out) / f"compile_time-{args.algo}-{args.task}-{device_tag()}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"benchmark": "compile_time", "algo": args.algo, "task": args.task,
                                "machine": machine_info(), "command": " ".join(sys.argv), "rows": rows},
                               indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
