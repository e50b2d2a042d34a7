"""How long a chunk of each task's CPU shape takes: what the first ETA and --time-budget wait on.

For each `algo:task` the fast preset's CPU shape is built as `train.py` builds it (this
machine's backend, one seed), its chunk compiled ahead of time (timed apart), then the first
chunk (for SAC/HER: the random actions before learning starts, then learning) and `--chunks`
more are timed. A chunk's env steps over its median time is the rate tests/test_presets.py
bounds the presets' chunk sizes with.

    python benchmarks/cpu_chunks.py --runs ppo:reach her:push ppo:vvc

Writes benchmarks/results/cpu_chunks-<device>.json: every measurement of a run name, appended
to those already there, so a run measured first and last (e.g. her:reach) shows how the
machine's load moved in between.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

RUNS = [f"{a}:{t}" for t in ("point", "reach", "push", "vvc") for a in ("sac", "her", "ppo")]


def measure(algo: str, task: str, chunks: int) -> dict:
    import jax

    from msr_jax import experiment as ex

    exp = ex.Experiment.from_preset(algo, task, "fast", shape="cpu")
    agent, env = ex.build(exp)
    try:
        t0 = time.perf_counter()
        state = jax.jit(agent.init)(jax.random.PRNGKey(0))
        jax.block_until_ready(state)
        init_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        chunk = jax.jit(agent.train_chunk, donate_argnums=0).lower(state).compile()
        compile_s = time.perf_counter() - t0
        times = []
        for _ in range(1 + chunks):
            t0 = time.perf_counter()
            state, m = chunk(state)
            jax.block_until_ready(m)
            times.append(time.perf_counter() - t0)
    finally:
        env.close()
    steps = agent.steps_per_chunk
    med = statistics.median(times[1:]) if chunks else times[0]
    out = {"algo": algo, "task": task, "backend": exp.backend, "num_envs": exp.algo.num_envs,
           "env_steps_per_chunk": steps, "init_s": init_s, "compile_s": compile_s, "first_chunk_s": times[0],
           "chunk_s": times[1:], "env_steps_per_s": steps / med, "first_chunk_env_steps_per_s": steps / times[0],
           "load_average_1min": os.getloadavg()[0]}
    print(f"{algo}:{task:<6} {steps:>8,} steps/chunk  compile {compile_s:6.1f} s  first chunk {times[0]:6.1f} s  "
          f"then {med:6.1f} s ({steps / med:8.0f} env steps/s)  load {out['load_average_1min']:.1f}", flush=True)
    return out


def main(argv=None):
    import envs

    envs.setup()  # the XLA:CPU flags, before anything starts a JAX backend
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", nargs="+", default=RUNS, help="algo:task pairs")
    p.add_argument("--chunks", type=int, default=1, help="chunks timed after the first")
    p.add_argument("--tag", default=None)
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    args = p.parse_args(argv)
    from msr_cpu import versions
    from msr_jax.runner.devices import device_tag, machine_info

    out = Path(args.out) / f"cpu_chunks-{args.tag or device_tag()}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    result = json.loads(out.read_text()) if out.exists() else {"benchmark": "cpu_chunks", "runs": {}}
    for run in args.runs:
        algo, task = run.split(":")
        result["runs"].setdefault(run, []).append(measure(algo, task, args.chunks))  # each time it was measured
        result.update(machine=machine_info(), versions=versions(), time=time.strftime("%Y-%m-%dT%H:%M:%S"))
        out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
