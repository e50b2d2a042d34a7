"""Soak: 10⁵ resets of each env, and how much the process's memory grows.

JAX tasks reset in jitted batches (one compiled function, called repeatedly);
the VVC pool resets its aircraft through `HostPool.step(reset_mask=...)`, and
its workers' memory is counted too. Growth is measured after a warm-up, so
compilation and first allocations do not count. Goal: < 5 %.

    python benchmarks/soak.py [--resets 100000] [--tasks point reach push vvc]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import numpy as np
import psutil

import envs

RESULTS = Path(__file__).resolve().parent / "results"


def rss(pids) -> int:
    return sum(psutil.Process(p).memory_info().rss for p in pids)


def soak_jax(task: str, resets: int, batch: int) -> dict:
    env = envs.make_env(task)
    reset = jax.jit(env.reset)
    key = jax.random.PRNGKey(0)
    calls = max(1, resets // batch)
    jax.block_until_ready(reset(jax.random.split(key, batch)).obs)  # compile + warm-up
    before = rss([psutil.Process().pid])
    t0 = time.perf_counter()
    for i in range(calls):
        s = reset(jax.random.split(jax.random.fold_in(key, i), batch))
        jax.block_until_ready(s.obs)
    after = rss([psutil.Process().pid])
    return {"resets": calls * batch, "seconds": time.perf_counter() - t0, "rss_before": before, "rss_after": after,
            "growth": after / before - 1.0}


def soak_vvc(resets: int, batch: int) -> dict:
    from envs.hostpool import HostPool
    from envs.vvc.jsbsim_sim import F16SimFactory

    with HostPool(F16SimFactory(), batch, num_workers=min(2, batch)) as pool:
        everything = np.ones(batch, bool)
        for _ in range(10):
            pool.step(np.zeros((batch, 3)), reset_mask=everything)
        pids = [psutil.Process().pid, *pool.worker_pids()]
        before = rss(pids)
        t0 = time.perf_counter()
        calls = max(1, resets // batch)
        for i in range(calls):
            pool.step(np.zeros((batch, 3)), reset_mask=everything, seeds=np.full(batch, i))
        after = rss(pids)
    return {"resets": calls * batch, "seconds": time.perf_counter() - t0, "rss_before": before, "rss_after": after,
            "growth": after / before - 1.0}


def main(argv=None):
    envs.setup()  # the XLA:CPU flags, before anything starts a JAX backend
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--resets", type=int, default=100_000)
    p.add_argument("--tasks", nargs="+", default=["point", "reach", "push", "vvc"])
    p.add_argument("--batch", type=int, default=1000, help="resets per call (JAX tasks)")
    p.add_argument("--out", default=str(RESULTS))
    args = p.parse_args(argv)
    if args.resets < 1 or args.batch < 1:
        p.error("--resets and --batch must be >= 1")
    from msr_jax.runner.devices import machine_info

    result = {"benchmark": "soak", "machine": machine_info(), "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
              "tasks": {}}
    for task in args.tasks:
        r = soak_vvc(args.resets, 32) if task == "vvc" else soak_jax(task, args.resets, args.batch)
        result["tasks"][task] = r
        print(f"{task:6s}: {r['resets']:,} resets in {r['seconds']:.1f}s, RSS {r['rss_before'] / 2**20:.0f} → "
              f"{r['rss_after'] / 2**20:.0f} MiB ({r['growth']:+.2%})", flush=True)
    out = Path(args.out) / "soak-cpu.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
