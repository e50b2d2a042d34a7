"""What MSR costs in a real run of the fast preset: HER and MSR-HER side by side.

Each variant is `python train.py --algo her --task reach [--msr ...]`'s agent, one seed,
built from the preset's shape (`--shape`, default cpu: C MuJoCo on a CPU; accelerator: its
512 MJX envs, 8 updates of batch 2048 per vector step) with only the MSR options of the
variant changed. After a first chunk (compile, and the random actions before learning
starts), `--chunks` chunks of each variant are timed round-robin, so load from other work
lands on every variant alike. The ratio that counts is a variant's median chunk wall time
over HER's; beside it the same ratio of the process's CPU time (all its threads), which load
from other work on a shared machine disturbs less.

`--cost` adds XLA's cost analysis (FLOPs, bytes accessed) of one vector step of each variant
(a chunk of `num_envs` env steps with learning on), and its ratio over HER's: the arithmetic a
GPU does too, measured without one. `--chunks 0 --cost` compiles without running.

    python benchmarks/msr_cpu.py --chunks 4 --variants off N=16 N=16,f=0.125 N=4,f=0.5
    python benchmarks/msr_cpu.py --shape accelerator --chunks 0 --cost --variants off preset N=16,f=0.125

A variant is `off`, `preset` (the shape's own MSR) or `N=<n>[,f=<batch fraction>]`
(f = 1, the whole batch, unless given).
Writes benchmarks/results/msr_cpu-<task>-<device>[-<shape>].json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

RESULTS = ROOT / "benchmarks" / "results"


def parse_variant(text: str) -> dict | None:
    """None for `off`, {} for `preset`, else the MSRConfig changes of `N=<n>[,f=<fraction>]`
    (without f: the whole batch)."""
    if text in ("off", "preset"):
        return None if text == "off" else {}
    names = {"N": ("num_perturbations", int), "f": ("batch_fraction", float)}
    out = {"batch_fraction": 1.0}
    for part in text.split(","):
        key, _, value = part.partition("=")
        if key not in names or not value:
            raise ValueError(f"variant {text!r}: expected off, preset or N=<n>[,f=<fraction>]")
        field, kind = names[key]
        out[field] = kind(value)
    return out


def experiment(task: str, changes: dict | None, chunk_steps: int | None, shape: str = "cpu"):
    from msr_jax.experiment import Experiment

    exp = Experiment.from_preset("her", task, "fast", msr=changes is not None, shape=shape)
    if changes:
        exp = exp.with_msr(**changes)
    return exp if chunk_steps is None else exp.with_algo(chunk_steps=chunk_steps)


def build(task: str, changes: dict | None, chunk_steps: int | None, shape: str = "cpu", run: bool = True) -> dict:
    import jax

    from msr_jax import experiment as ex

    exp = experiment(task, changes, chunk_steps, shape)
    agent, env = ex.build(exp)
    chunk = jax.jit(agent.train_chunk, donate_argnums=0)
    t0 = time.perf_counter()
    state = jax.jit(agent.init)(jax.random.PRNGKey(exp.run.seed))
    if run:
        state, m = chunk(state)  # compiles; learning starts inside it
        jax.block_until_ready(m)
    return {"exp": exp, "env": env, "chunk": chunk, "state": state, "steps": agent.steps_per_chunk,
            "first_chunk_s": time.perf_counter() - t0 if run else None}


def step_cost(task: str, changes: dict | None, shape: str) -> dict:
    """XLA's FLOPs and bytes of one vector step of the variant, its gradient steps included (learning
    already started: `learning_starts` 0)."""
    import jax

    from msr_jax import experiment as ex

    exp = experiment(task, changes, None, shape)
    exp = exp.with_algo(chunk_steps=exp.algo.num_envs, learning_starts=0)
    agent, env = ex.build(exp)
    try:
        state = jax.eval_shape(agent.init, jax.random.PRNGKey(0))
        t0 = time.perf_counter()
        cost = jax.jit(agent.train_chunk).lower(state).compile().cost_analysis()
        compile_s = time.perf_counter() - t0
    finally:
        env.close()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return {"flops": float(cost.get("flops", float("nan"))), "bytes_accessed": float(cost.get("bytes accessed",
            float("nan"))), "compile_s": compile_s, "updates": exp.algo.updates_per_step,
            "batch_size": exp.algo.batch_size, "num_envs": exp.algo.num_envs}


def timed(b: dict) -> tuple[float, float]:
    """(wall, CPU) seconds of one chunk; the CPU time, of every thread of this process, is what
    other work on the machine disturbs least."""
    import jax

    t0, c0 = time.perf_counter(), time.process_time()
    b["state"], m = b["chunk"](b["state"])
    jax.block_until_ready(m)
    return time.perf_counter() - t0, time.process_time() - c0


def versions() -> dict:
    from importlib.metadata import version

    return {name: version(name) for name in ("jax", "jaxlib", "flax", "optax", "mujoco", "mujoco-mjx")}


def main(argv=None):
    import envs

    envs.setup()  # the XLA:CPU flags, before anything starts a JAX backend
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="reach", choices=["reach", "push"])
    p.add_argument("--variants", nargs="+", default=["off", "N=16", "preset"])
    p.add_argument("--chunks", type=int, default=4, help="timed chunks per variant, after the first (0: none)")
    p.add_argument("--shape", default="cpu", choices=["cpu", "accelerator"], help="the fast preset's shape")
    p.add_argument("--cost", action="store_true", help="XLA's cost analysis of one vector step per variant")
    p.add_argument("--chunk-steps", type=int, default=None, help="env steps per chunk (default: the preset's)")
    p.add_argument("--tag", default=None, help="name in the output file (default: the device)")
    p.add_argument("--out", default=str(RESULTS))
    args = p.parse_args(argv)
    if args.chunks < (0 if args.cost else 1) or args.variants[0] != "off":
        p.error("--chunks must be >= 1 (0 with --cost) and the first variant `off` (the ratios' base)")
    try:
        variants = {v: parse_variant(v) for v in args.variants}
    except ValueError as err:
        p.error(str(err))
    from msr_jax.runner.devices import device_tag, machine_info

    rows, loads = {}, []
    if args.chunks:
        built = {}
        try:
            for name, changes in variants.items():
                built[name] = build(args.task, changes, args.chunk_steps, args.shape)
                print(f"{name:>16}: first chunk {built[name]['first_chunk_s']:.1f} s", flush=True)
            times = {name: [] for name in built}
            for r in range(args.chunks):  # round-robin: noise lands on every variant
                for name, b in built.items():
                    times[name].append(timed(b))
                loads.append(os.getloadavg()[0])
                print(f"round {r + 1}: " + "  ".join(f"{n} {t[-1][0]:.1f} s" for n, t in times.items()), flush=True)
            rows = summarise(built, times)
        finally:
            for b in built.values():
                b["env"].close()
    if args.cost:
        costs = {name: step_cost(args.task, changes, args.shape) for name, changes in variants.items()}
        for name, c in costs.items():
            c["flops_ratio_vs_off"] = c["flops"] / costs["off"]["flops"]
            c["bytes_ratio_vs_off"] = c["bytes_accessed"] / costs["off"]["bytes_accessed"]
            rows.setdefault(name, {})["step_cost"] = c
            print(f"{name:>16}: one vector step {c['flops'] / 1e9:8.2f} GFLOP ({c['flops_ratio_vs_off']:4.2f}x), "
                  f"{c['bytes_accessed'] / 1e9:7.2f} GB ({c['bytes_ratio_vs_off']:4.2f}x)", flush=True)
    result = {"benchmark": "msr_cpu", "machine": machine_info(), "versions": versions(),
              "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "task": args.task, "shape": args.shape,
              "chunks": args.chunks,
              "command": "python benchmarks/msr_cpu.py " + " ".join(argv if argv is not None else sys.argv[1:]),
              "load_average_1min": loads, "variants": rows}
    suffix = "" if args.shape == "cpu" else f"-{args.shape}"
    out = Path(args.out) / f"msr_cpu-{args.task}-{args.tag or device_tag()}{suffix}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")
    return result


def summarise(built: dict, times: dict) -> dict:
    """Per variant: its chunks' wall and CPU seconds, their medians, and each median over HER's."""
    def median(name, i):
        return statistics.median(t[i] for t in times[name])

    rows = {}
    for name, b in built.items():
        wall, cpu = median(name, 0), median(name, 1)
        msr = b["exp"].algo.msr
        rows[name] = {"msr": dataclasses.asdict(msr) if msr.enabled else None, "backend": b["exp"].backend,
                      "env_steps_per_chunk": b["steps"], "first_chunk_s": b["first_chunk_s"],
                      "chunk_wall_s": [t[0] for t in times[name]], "chunk_cpu_s": [t[1] for t in times[name]],
                      "median_chunk_wall_s": wall, "median_chunk_cpu_s": cpu, "env_steps_per_s": b["steps"] / wall,
                      "wall_ratio_vs_off": wall / median("off", 0), "cpu_ratio_vs_off": cpu / median("off", 1)}
        print(f"{name:>16}: {wall:6.1f} s/chunk  {b['steps'] / wall:7.0f} env steps/s  wall ratio "
              f"{rows[name]['wall_ratio_vs_off']:4.2f}  CPU-time ratio {rows[name]['cpu_ratio_vs_off']:4.2f}",
              flush=True)
    return rows


if __name__ == "__main__":
    main()
