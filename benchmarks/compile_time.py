"""How long the training chunk takes to trace, lower and compile, and how fast it then runs,
under XLA flag sets and config changes.

    python benchmarks/compile_time.py --algo ppo --task reach --flags "|--xla_gpu_autotune_level=0"
    python benchmarks/compile_time.py --algo ppo --task reach --set num_envs=8192 n_steps=16 --tag 8192x16
    python benchmarks/compile_time.py --algo ppo --task reach --flags "" --seed-axis map vmap
    python benchmarks/compile_time.py --algo ppo --task reach --flags "" --eval-workers 1 16

Each flag set, and each way `--seed-axis` adds the seed axis, runs in a fresh process (XLA_FLAGS
is read once, at start): it builds the run's agent from the preset of this machine (with `--set`'s
changes to the algo config), traces and lowers its chunk, compiles it ahead of time (the persistent
cache off), then times `--chunks` chunks. `--eval-workers W ...` instead compiles the run's final
evaluation (`Evaluator.compile`: every program it runs, XLA compiling W of them at once), a row
for each W. Writes
benchmarks/results/compile_time-[eval-]<algo>-<task>-<device>[-<tag>].json.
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


def parse_set(items) -> dict:
    """["num_envs=8192", "lr=1e-3"] -> {"num_envs": 8192, "lr": 0.001} (ints, floats, else strings)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"--set: expected key=value, got {item!r}")
        for cast in (int, float):
            try:
                out[key] = cast(value)
                break
            except ValueError:
                continue
        else:
            out[key] = value
    return out


def _built(algo: str, task: str, backend: str, changes: dict | None, shape: str):
    """(experiment, agent, env) of the fast preset with `changes` to its algo config, the
    persistent compile cache off."""
    import envs
    from msr_jax.experiment import Experiment, build
    from msr_jax.runner import compile_cache

    envs.setup()  # the XLA:CPU flags, before anything starts a JAX backend
    compile_cache.enable(False)
    exp = Experiment.from_preset(algo, task, "fast", backend=backend, shape=shape).with_algo(**(changes or {}))
    return (exp, *build(exp))


def measure(algo: str, task: str, chunks: int, backend: str = "auto", changes: dict | None = None,
            shape: str = "auto", seed_axis: str = "map") -> dict:
    """In this process: (trace+lower and compile seconds, steps/s of the chunks after it); the
    seed axis as runs add it (`seed_axis` "map": `seed_map`) or by `jax.vmap` ("vmap")."""
    import jax

    from msr_jax.agents.common import seed_map
    from msr_jax.runner.devices import TraceCounter, device_tag, machine_info

    exp, agent, env = _built(algo, task, backend, changes, shape)
    mapped = seed_map if seed_axis == "map" else jax.vmap
    state = jax.jit(mapped(agent.init))(jax.random.split(jax.random.PRNGKey(0), 1))
    chunk = jax.jit(TraceCounter(mapped(agent.train_chunk)), donate_argnums=0)
    t0 = time.perf_counter()
    lowered = chunk.lower(state)
    lower_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(chunks):
        t0 = time.perf_counter()
        state, m = compiled(state)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    env.close()
    return {"lower_s": lower_s, "compile_s": compile_s, "chunk_s": times, "steps_per_chunk": agent.steps_per_chunk,
            "steps_per_second": agent.steps_per_chunk / min(times), "shape": exp.shape,
            "machine": {**machine_info(), "tag": device_tag()},
            "algo_config": {k: getattr(exp.algo, k) for k in ("num_envs", "chunk_steps")
                            + tuple(sorted(changes or {}))}}


def measure_eval(algo: str, task: str, workers: int, backend: str = "auto", changes: dict | None = None,
                 shape: str = "auto") -> dict:
    """In this process: the seconds `Evaluator.compile` of the run's final evaluation takes with
    XLA compiling `workers` programs at once, and how many programs it compiled."""
    import jax

    from msr_jax.agents.common import seed_map
    from msr_jax.runner.devices import device_tag, machine_info
    from msr_jax.runner.evaluation import final_evaluator

    exp, agent, env = _built(algo, task, backend, changes, shape)
    state = jax.eval_shape(seed_map(agent.init), jax.random.split(jax.random.PRNGKey(0), 1))
    final = final_evaluator(agent, env, exp.run)
    t0 = time.perf_counter()
    final.compile(agent.params_of(state), workers)
    seconds = time.perf_counter() - t0
    env.close()
    return {"eval_compile_s": seconds, "eval_workers": workers, "eval_programs": len(final.compile_seconds),
            "programs": {"/".join(map(str, k)): v for k, v in final.compile_seconds.items()},
            "worst_case_steps": final.worst_steps, "eval_batch": final.batch, "shape": exp.shape,
            "machine": {**machine_info(), "tag": device_tag()}}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--algo", default="ppo")
    p.add_argument("--task", default="reach")
    p.add_argument("--flags", default="|--xla_gpu_autotune_level=0",
                   help="XLA flag sets separated by '|' (an empty one: the defaults)")
    p.add_argument("--chunks", type=int, default=3)
    p.add_argument("--backend", default="auto", help="the task's physics (Panda: auto, mjx, mujoco)")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="changes to the preset's algo config")
    p.add_argument("--shape", default="auto", choices=["auto", "cpu", "accelerator"],
                   help="the fast preset's shape (default: this machine's)")
    p.add_argument("--seed-axis", nargs="+", default=["map"], choices=["map", "vmap"],
                   help="how the one seed's axis is added: map (seed_map, as runs do) or vmap; a row for each")
    p.add_argument("--eval-workers", nargs="+", type=int, default=None, metavar="W",
                   help="time the final evaluation's compilation instead, XLA compiling W programs at once")
    p.add_argument("--tag", default=None, help="suffix of the result file's name")
    p.add_argument("--logs", default=None, help="a dir for each child's stderr (XLA's log lines, with TF_CPP_VMODULE)")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        if args.eval_workers:
            print(json.dumps(measure_eval(args.algo, args.task, args.eval_workers[0], args.backend,
                                          parse_set(args.set), args.shape)))
        else:
            print(json.dumps(measure(args.algo, args.task, args.chunks, args.backend, parse_set(args.set),
                                     args.shape, args.seed_axis[0])))
        return
    parse_set(args.set)  # bad input fails here, not in each child
    rows, machine = [], None
    # (the row's key, its value): each a child of its own
    ways = ([("eval_workers", w) for w in args.eval_workers] if args.eval_workers
            else [("seed_axis", a) for a in args.seed_axis])
    for flags, (key, value) in [(f, w) for f in args.flags.split("|") for w in ways]:
        env = {**os.environ, "XLA_FLAGS": " ".join(x for x in (os.environ.get("XLA_FLAGS", ""), flags) if x)}
        cmd = [sys.executable, __file__, "--child", "--algo", args.algo, "--task", args.task,
               "--chunks", str(args.chunks), "--backend", args.backend, "--shape", args.shape,
               "--" + key.replace("_", "-"), str(value), "--set", *args.set]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
        row = {"flags": flags, key: value, "process_s": time.perf_counter() - t0, "returncode": proc.returncode}
        if args.logs:
            log = Path(args.logs) / f"compile_time-{args.algo}-{args.task}-{len(rows)}.log"
            log.parent.mkdir(parents=True, exist_ok=True)
            log.write_text(f"XLA_FLAGS={env['XLA_FLAGS']}\n{proc.stderr[-15_000_000:]}")
        try:
            row.update(json.loads(proc.stdout.strip().splitlines()[-1]))
        except (IndexError, ValueError):
            row["error"] = proc.stderr.strip().splitlines()[-3:]
        machine = machine or row.pop("machine", None)
        row.pop("machine", None)
        rows.append(row)
        print(json.dumps(row), flush=True)
        if machine:  # after every flag set: a run cut off keeps the rows it has
            write(args, machine, rows)
    if machine is None:  # no child got as far: this process names the machine (its JAX starts only now)
        import envs
        from msr_jax.runner.devices import device_tag, machine_info

        envs.setup()  # the XLA:CPU flags, before anything starts a JAX backend
        write(args, {**machine_info(), "tag": device_tag()}, rows)


def write(args, machine: dict, rows: list) -> None:
    tag = f"-{args.tag}" if args.tag else ""
    what = "eval-" if args.eval_workers else ""  # the final evaluation's programs, else the chunk
    path = Path(args.out) / f"compile_time-{what}{args.algo}-{args.task}-{machine['tag']}{tag}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"benchmark": "compile_time", "algo": args.algo, "task": args.task,
                                "machine": machine, "command": " ".join(sys.argv), "changes": parse_set(args.set),
                                "rows": rows}, indent=2) + "\n")
    print(f"wrote {path}", flush=True)


if __name__ == "__main__":
    main()
