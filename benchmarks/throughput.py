"""Env throughput: agent steps/s against batch size, with auto-reset and random
actions, inside one jitted `lax.scan` (as training runs it).

    python benchmarks/throughput.py --task reach --batches 1 64 1024 8192

Writes benchmarks/results/throughput-<task>-<device>.json and a PNG plot.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402

from envs import AutoResetGoalEnv, make_env  # noqa: E402
from msr_jax.run import device_tag, machine_info  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def measure(task: str, batch: int, steps: int, repeats: int) -> dict:
    env = AutoResetGoalEnv(make_env(task))

    def rollout(state, key):
        def body(carry, k):
            s = carry
            k_a, k_r = jax.random.split(k)
            a = jax.random.uniform(k_a, (batch, env.action_dim), minval=-1.0, maxval=1.0)
            return env.step(s, a, jax.random.split(k_r, batch)), s.reward.sum()

        return jax.lax.scan(body, state, jax.random.split(key, steps))

    run = jax.jit(rollout, donate_argnums=0)
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), batch))
    t0 = time.perf_counter()
    state, r = run(state, jax.random.PRNGKey(1))
    jax.block_until_ready(r)
    compile_s = time.perf_counter() - t0
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        state, r = run(state, jax.random.PRNGKey(2 + i))
        jax.block_until_ready(r)
        times.append(time.perf_counter() - t0)
    best = min(times)
    return {"batch": batch, "steps_per_call": steps, "compile_s": compile_s, "times_s": times,
            "agent_steps_per_s": batch * steps / best,
            "agent_steps_per_s_median": batch * steps / sorted(times)[len(times) // 2]}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="reach")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 8, 64, 256, 1024, 4096, 8192])
    p.add_argument("--steps", type=int, default=50, help="env steps per timed call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default=str(RESULTS))
    args = p.parse_args(argv)
    if min(args.batches) < 1 or args.steps < 1 or args.repeats < 1:
        p.error("batches, steps and repeats must be >= 1")
    tag = device_tag()
    rows = []
    for b in args.batches:
        row = measure(args.task, b, args.steps, args.repeats)
        rows.append(row)
        print(f"{args.task} batch {b:6d}: {row['agent_steps_per_s']:12,.0f} agent steps/s  "
              f"(compile {row['compile_s']:.1f}s)", flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result = {"benchmark": "throughput", "task": args.task, "machine": machine_info(),
              "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "rows": rows}
    path = out / f"throughput-{args.task}-{tag}.json"
    path.write_text(json.dumps(result, indent=2))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(5, 3.5))
        ax.loglog([r["batch"] for r in rows], [r["agent_steps_per_s"] for r in rows], "o-")
        ax.set_xlabel("parallel envs")
        ax.set_ylabel("agent steps / s")
        ax.set_title(f"{args.task} on {tag}")
        ax.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        fig.savefig(path.with_suffix(".png"), dpi=120)
    except ImportError:
        pass
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
