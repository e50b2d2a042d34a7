"""How the VVC host stack scales over CPU cores.

Four numbers per worker count W (each worker owning `--envs-per-worker` F-16s):
- raw: one JSBSim aircraft stepped in this process (no pool), agent steps/s;
- bare: W independent processes, each stepping its F-16s in a plain loop (no pool, no JAX
  imported, started together at a barrier): what this host's cores allow, the pool's ceiling;
- pool: `HostPool.step` called from Python, agent steps/s, and parallel
  efficiency = pool(W) / (W · pool(1));
- jit: the same pool behind the one ordered host callback per step, inside a
  jitted `lax.scan` with auto-reset, as training runs it; the callback
  overhead is 1 − jit/pool; pool / bare is the pool's fraction of what the host allows.

    python benchmarks/cpu_scaling.py --workers 1 2 4 8 16

Writes benchmarks/results/cpu_scaling-<machine>.json and a PNG.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

import envs

RESULTS = Path(__file__).resolve().parent / "results"


def raw_steps_per_s(steps: int) -> float:
    from envs.vvc.jsbsim_sim import F16Sim

    sim = F16Sim()
    sim.reset(0)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 3))
    t0 = time.perf_counter()
    for k, a in enumerate(actions):
        if k % 400 == 0:
            sim.reset(k)
        sim.step(a)
    return steps / (time.perf_counter() - t0)


def _load_sim_module():
    """envs/vvc/jsbsim_sim.py loaded on its own: the package `envs` would import JAX."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "envs" / "vvc" / "jsbsim_sim.py"
    spec = importlib.util.spec_from_file_location("bare_jsbsim_sim", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def _bare_worker(per_worker: int, steps: int, seed: int, barrier, results) -> None:
    sims = [_load_sim_module().F16Sim() for _ in range(per_worker)]
    for i, sim in enumerate(sims):
        sim.reset(seed * per_worker + i)
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps, per_worker, 3))
    barrier.wait()
    t0 = time.perf_counter()
    for k in range(steps):
        for i, sim in enumerate(sims):
            if k % 400 == 399:
                sim.reset(k + i)
            sim.step(actions[k, i])
    results.put(time.perf_counter() - t0)


def bare_steps_per_s(workers: int, per_worker: int, steps: int) -> float:
    """Agent steps/s of `workers` independent simulator processes, no pool and no JAX: the
    steps of all over the slowest one's time, all started together."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    barrier, results = ctx.Barrier(workers), ctx.Queue()
    procs = [ctx.Process(target=_bare_worker, args=(per_worker, steps, w, barrier, results)) for w in range(workers)]
    for proc in procs:
        proc.start()
    times = []
    while len(times) < workers:
        try:
            times.append(results.get(timeout=5))
        except queue.Empty:
            dead = [p.exitcode for p in procs if p.exitcode not in (None, 0)]
            if dead:
                raise RuntimeError(f"a bare simulator process failed (exit {dead[0]})") from None
    for proc in procs:
        proc.join()
    return workers * per_worker * steps / max(times)


def pool_steps_per_s(workers: int, per_worker: int, steps: int) -> float:
    from envs.hostpool import HostPool
    from envs.vvc.jsbsim_sim import F16SimFactory

    B = workers * per_worker
    rng = np.random.default_rng(1)
    with HostPool(F16SimFactory(), B, num_workers=workers) as pool:
        for _ in range(10):
            pool.step(rng.uniform(-1, 1, (B, 3)))
        actions = rng.uniform(-1, 1, (steps, B, 3))
        t0 = time.perf_counter()
        for k in range(steps):
            pool.step(actions[k], reset_mask=np.full(B, k % 400 == 399))
        return steps * B / (time.perf_counter() - t0)


def jit_steps_per_s(workers: int, per_worker: int, steps: int) -> float:
    import jax

    from envs import AutoResetGoalEnv
    from envs.vvc.env import VVCConfig, VVCEnv

    B = workers * per_worker
    env = VVCEnv(VVCConfig(num_envs=B, num_workers=workers))
    auto = AutoResetGoalEnv(env)

    def body(s, k):
        k_a, k_r = jax.random.split(k)
        a = jax.random.uniform(k_a, (B, 3), minval=-1.0, maxval=1.0)
        s = auto.step(s, a, jax.random.split(k_r, B))
        return s, s.reward

    run = jax.jit(lambda s, k: jax.lax.scan(body, s, jax.random.split(k, steps)))
    try:
        s = env.reset(jax.random.split(jax.random.PRNGKey(0), B))
        s, r = jax.block_until_ready(run(s, jax.random.PRNGKey(1)))  # compile
        t0 = time.perf_counter()
        s, r = jax.block_until_ready(run(s, jax.random.PRNGKey(2)))
        return steps * B / (time.perf_counter() - t0)
    finally:
        env.close()


def main(argv=None):
    envs.setup()  # the XLA:CPU flags, before anything starts a JAX backend
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--envs-per-worker", type=int, default=32)
    p.add_argument("--steps", type=int, default=200, help="vector steps per timing")
    p.add_argument("--tag", default=None)
    p.add_argument("--out", default=str(RESULTS))
    args = p.parse_args(argv)
    if min(args.workers) < 1 or args.envs_per_worker < 1 or args.steps < 1:
        p.error("workers, envs-per-worker and steps must be >= 1")
    from msr_jax.runner.devices import machine_info

    result = {"benchmark": "cpu_scaling", "machine": machine_info(), "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
              "envs_per_worker": args.envs_per_worker, "steps": args.steps,
              "raw_single_process_steps_per_s": raw_steps_per_s(4 * args.steps), "rows": []}
    print(f"raw single process: {result['raw_single_process_steps_per_s']:,.0f} agent steps/s", flush=True)
    base = None
    for w in args.workers:
        bare = bare_steps_per_s(w, args.envs_per_worker, args.steps)
        pool = pool_steps_per_s(w, args.envs_per_worker, args.steps)
        jit = jit_steps_per_s(w, args.envs_per_worker, args.steps)
        base = base or pool / w
        row = {"workers": w, "envs": w * args.envs_per_worker, "bare_steps_per_s": bare, "pool_steps_per_s": pool,
               "jit_steps_per_s": jit, "parallel_efficiency": pool / (w * base),
               "pool_of_bare": pool / bare, "jit_of_bare": jit / bare, "bare_per_worker_steps_per_s": bare / w,
               "callback_overhead": 1.0 - jit / pool}
        result["rows"].append(row)
        print(f"W={w:2d}: bare {bare:10,.0f}/s  pool {pool:10,.0f}/s ({row['pool_of_bare']:.2f} of bare)  "
              f"jit {jit:10,.0f}/s ({row['jit_of_bare']:.2f})  efficiency {row['parallel_efficiency']:.2f}  "
              f"callback overhead {row['callback_overhead']:+.1%}", flush=True)
    tag = args.tag or f"{os.cpu_count()}core"
    out = Path(args.out) / f"cpu_scaling-{tag}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ws = [r["workers"] for r in result["rows"]]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot(ws, [r["bare_steps_per_s"] for r in result["rows"]], "^-", label="bare simulators")
    ax.plot(ws, [r["pool_steps_per_s"] for r in result["rows"]], "o-", label="pool")
    ax.plot(ws, [r["jit_steps_per_s"] for r in result["rows"]], "s-", label="jitted callback")
    ax.plot(ws, [base * w for w in ws], "k--", lw=0.8, label="linear")
    ax.set_xlabel("worker processes")
    ax.set_ylabel("agent steps / s")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=120)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
