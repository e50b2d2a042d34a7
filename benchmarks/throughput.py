"""Env throughput: agent steps/s against batch size, with auto-reset and random
actions, inside one jitted `lax.scan` (as training runs it).

    python benchmarks/throughput.py --task reach --batches 1 64 1024 8192
    python benchmarks/throughput.py --task push --backend mjx mujoco --raw --batches 1 8 64 256 1024

`--backend` (reach, push): the physics, one or several of auto / mjx / mujoco
(auto: mujoco on CPU, mjx otherwise), timed batch by batch in interleaved
rounds, so that on a shared machine their ratio is taken under the same load. `--raw`
also times bare C MuJoCo physics for the same batch and substeps:
`mujoco.rollout` from each state, ``substeps`` steps at a held joint target per
agent step, chained in a Python loop (no JAX, no task logic, no resets), on one
thread per CPU; the ratio mujoco/raw is what the env adds around the physics.
`--table-contacts on off` (reach, push) times each backend on the scene with the
robot–table contacts (on, the default) and without them (off: the scene in which the
arm passed through the table, runner "<backend>-no-table"), side by side, and gives
their ratio per batch.
`--cost` adds XLA's cost analysis of each compiled step (FLOPs and bytes per agent step, and
their ratio with and without the table contacts): what a GPU computes too, read on a CPU.
The step is then compiled once, ahead of its calls, and `compile_s` is that compile's time.
`--threads 1 2 4 8 16` times the C MuJoCo backend and the raw physics on that many
host threads each (default: one per CPU) and reports each one's parallel efficiency
(steps/s on T threads over T × steps/s on the first count given).

Writes benchmarks/results/throughput-<task>-<device>.json (rows per backend and
batch, and the ratios per batch) and a PNG plot.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import numpy as np

import envs
from envs import AutoResetGoalEnv, make_env
from msr_jax.runner.devices import device_tag, machine_info

RESULTS = Path(__file__).resolve().parent / "results"
PANDA = ("reach", "push")


def _row(batch: int, steps: int, first: float, times: list[float], **extra) -> dict:
    return {"batch": batch, "steps_per_call": steps, "compile_s": first, "times_s": times,
            "agent_steps_per_s": batch * steps / min(times),
            "agent_steps_per_s_median": batch * steps / sorted(times)[len(times) // 2], **extra}


def interleaved(runners: dict, batch: int, steps: int, repeats: int) -> list[dict]:
    """Times `runners` ({backend: call(i)}) in turn, `repeats` rounds after a first
    (compiling) call each, so that on a shared machine all see the same load."""
    first, times = {}, {name: [] for name in runners}
    for name, call in runners.items():
        t0 = time.perf_counter()
        call(0)
        first[name] = time.perf_counter() - t0
    for i in range(repeats):
        for name, call in runners.items():
            t0 = time.perf_counter()
            call(1 + i)
            times[name].append(time.perf_counter() - t0)
    return [_row(batch, steps, first[n], times[n], backend=n, load_average_1min=os.getloadavg()[0]) for n in runners]


def jax_runner(task: str, batch: int, steps: int, backend: str = "auto", threads: int = 0, host_call: str = "",
               table_contacts: bool = True, cost: bool = False, prepare=None):
    """(backend name, call(i)): `steps` auto-reset env steps of random actions in one jitted scan
    (`threads`: the C MuJoCo backend's host threads, 0 for one per CPU; `host_call`: how XLA
    calls its step, "" for the backend's own choice, named in the result as "mujoco-<host_call>";
    `table_contacts` False: the Panda scene without robot–table contacts, named "<backend>-no-table";
    `cost`: `call.cost` holds XLA's cost analysis of the compiled scan, per agent step; `prepare(task)`
    changes the env's task before its step is traced)."""
    options = {"mujoco_threads": threads} if threads and task in PANDA else {}
    if not table_contacts:
        options["table_contacts"] = False
    env = AutoResetGoalEnv(make_env(task, backend=backend, **options))
    if host_call:
        env.env.task.sim.host.host_call = host_call  # read when the rollout is traced
    if prepare is not None:
        prepare(env.env.task)

    def rollout(state, key):
        def body(carry, k):
            s = carry
            k_a, k_r = jax.random.split(k)
            a = jax.random.uniform(k_a, (batch, env.action_dim), minval=-1.0, maxval=1.0)
            return env.step(s, a, jax.random.split(k_r, batch)), s.reward.sum()

        return jax.lax.scan(body, state, jax.random.split(key, steps))

    run = jax.jit(rollout, donate_argnums=0)
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), batch))
    measured = {}
    if cost:  # compiled once, ahead: the calls run the executable the analysis is of
        t0 = time.perf_counter()
        run = run.lower(state, jax.random.PRNGKey(0)).compile()
        analysis = run.cost_analysis()
        analysis = analysis[0] if isinstance(analysis, (list, tuple)) else analysis
        measured = {"compile_s": time.perf_counter() - t0,
                    "flops_per_agent_step": float(analysis.get("flops", float("nan"))) / (batch * steps),
                    "bytes_per_agent_step": float(analysis.get("bytes accessed", float("nan"))) / (batch * steps)}

    def call(i):
        nonlocal state
        state, r = run(state, jax.random.PRNGKey(1 + i))
        jax.block_until_ready(r)

    call.cost = measured  # {} without --cost
    name = env.env.task.sim.backend if task in PANDA else "jax"
    name = f"{name}-{host_call}" if host_call else name
    return (name if table_contacts else f"{name}-no-table"), call


def measure(task: str, batch: int, steps: int, repeats: int, backend: str = "auto") -> dict:
    name, call = jax_runner(task, batch, steps, backend)
    return interleaved({name: call}, batch, steps, repeats)[0]


def raw_runner(task: str, batch: int, steps: int, threads: int = 0):
    """call(i): bare `mujoco.rollout` physics, `steps` agent steps of `substeps`
    each from the reset states, on `threads` threads (0: one per CPU); and a close()."""
    import mujoco
    from mujoco import rollout

    from envs.panda import make

    t = make(task, backend="mujoco")
    m, substeps = t.sim.mj_model, t.sim.substeps
    lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    qpos = np.asarray(jax.jit(jax.vmap(t.reset_one))(jax.random.split(jax.random.PRNGKey(0), batch)).sim["qpos"])
    d = mujoco.MjData(m)
    state0 = np.empty((batch, mujoco.mj_stateSize(m, spec)))
    for i in range(batch):
        d.qpos[:] = qpos[i]
        mujoco.mj_getState(m, d, state0[i], spec)
    nthread = min(threads or os.cpu_count() or 1, batch) if batch > 1 else 0  # 0: on the calling thread
    datas = [mujoco.MjData(m) for _ in range(max(nthread, 1))]
    rng = np.random.default_rng(0)
    runner = rollout.Rollout(nthread=nthread)
    q_slice = slice(1, 1 + 7)  # FULLPHYSICS: time, qpos, qvel

    def call(i):
        state = state0
        actions = rng.uniform(-1, 1, (steps, batch, 1, m.nu))
        for k in range(steps):
            ctrl = np.clip(state[:, None, q_slice] + 0.05 * actions[k], lo, hi)
            out, _ = runner.rollout(m, datas, state, ctrl, nstep=substeps)
            state = out[:, -1]

    return call, runner.close


def ratios(rows: list[dict]) -> list[dict]:
    """Per batch (and thread count, where given): steps/s of every pair (a / b) of the backends measured."""
    by = {}
    for r in rows:
        by.setdefault((r["batch"], r.get("threads")), {})[r["backend"]] = r["agent_steps_per_s"]
    out = []
    for (b, t), speeds in sorted(by.items(), key=lambda kv: (kv[0][0], kv[0][1] or 0)):
        row = {"batch": b, **({} if t is None else {"threads": t})}
        for num, den in (("mujoco", "mjx"), ("mujoco", "raw-rollout"), ("mjx", "raw-rollout"),
                         ("mujoco-pure_callback", "raw-rollout"), ("mujoco", "mujoco-pure_callback")):
            if num in speeds and den in speeds:
                row[f"{num}/{den}"] = speeds[num] / speeds[den]
        for name in (n for n in speeds if f"{n}-no-table" in speeds):  # the table contacts' cost
            row[f"{name}/{name}-no-table"] = speeds[name] / speeds[f"{name}-no-table"]
            for what in ("flops", "bytes"):  # XLA's count per agent step, with / without them
                costs = {r["backend"]: r.get(f"{what}_per_agent_step") for r in rows
                         if (r["batch"], r.get("threads")) == (b, t)}
                if costs.get(name) and costs.get(f"{name}-no-table"):
                    row[f"{what} {name}/{name}-no-table"] = costs[name] / costs[f"{name}-no-table"]
        out.append(row)
    return out


def efficiency(rows: list[dict]) -> list[dict]:
    """Per backend and batch: steps/s on T threads / (T / T0 × steps/s on the first count T0)."""
    first, out = {}, []
    for r in (r for r in rows if r.get("threads")):
        key = (r["backend"], r["batch"])
        base = first.setdefault(key, r)
        scale = r["threads"] / base["threads"]
        out.append({"backend": r["backend"], "batch": r["batch"], "threads": r["threads"],
                    "agent_steps_per_s": r["agent_steps_per_s"],
                    "parallel_efficiency": r["agent_steps_per_s"] / (scale * base["agent_steps_per_s"])})
    return out


def plot(rows: list[dict], title: str, path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for name in dict.fromkeys(r["backend"] for r in rows):
        sel = [r for r in rows if r["backend"] == name]
        ax.loglog([r["batch"] for r in sel], [r["agent_steps_per_s"] for r in sel], "o-", label=name)
    ax.set_xlabel("parallel envs")
    ax.set_ylabel("agent steps / s")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None):
    envs.setup()  # the XLA:CPU flags, before anything starts a JAX backend
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="reach")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 8, 64, 256, 1024, 4096, 8192])
    p.add_argument("--steps", type=int, default=50, help="env steps per timed call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--backend", nargs="+", default=["auto"], choices=["auto", "mjx", "mujoco"],
                   help="physics of reach/push, one or several")
    p.add_argument("--raw", action="store_true", help="also time bare mujoco.rollout physics (reach/push)")
    p.add_argument("--threads", type=int, nargs="+", default=None,
                   help="host threads of the C MuJoCo backend and the raw physics, one run per count")
    p.add_argument("--host-call", nargs="+", default=[""], choices=["", "ffi", "pure_callback"],
                   help="how XLA calls C MuJoCo's step, one runner each ('': the backend's choice)")
    p.add_argument("--table-contacts", nargs="+", default=["on"], choices=["on", "off"],
                   help="reach/push: the scene with the robot-table contacts (on) and/or without them (off)")
    p.add_argument("--cost", action="store_true",
                   help="also XLA's cost analysis (FLOPs, bytes) of each compiled step, per agent step")
    p.add_argument("--tag", default=None, help="name in the output file (default: the device)")
    p.add_argument("--out", default=str(RESULTS))
    args = p.parse_args(argv)
    if args.threads is not None and (min(args.threads) < 1 or "mjx" in args.backend):
        p.error("--threads: counts must be >= 1, and apply to the C MuJoCo backend and --raw only")
    if min(args.batches) < 1 or args.steps < 1 or args.repeats < 1:
        p.error("batches, steps and repeats must be >= 1")
    if args.task not in PANDA and (args.raw or args.backend != ["auto"] or args.table_contacts != ["on"]):
        p.error("--backend, --raw and --table-contacts apply to the Panda tasks (reach, push) only")
    tag = args.tag or device_tag()
    rows = []
    for b in args.batches:
        for threads in args.threads or [0]:
            runners = dict(jax_runner(args.task, b, args.steps, be, threads, hc, tc == "on", args.cost)
                           for be in args.backend
                           for hc in (args.host_call if be == "mujoco" else [""])
                           for tc in dict.fromkeys(args.table_contacts))
            close = None
            if args.raw:
                runners["raw-rollout"], close = raw_runner(args.task, b, args.steps, threads)
            try:
                batch_rows = interleaved(runners, b, args.steps, args.repeats)
            finally:
                if close is not None:
                    close()
            for row in batch_rows:
                row.update({"threads": threads} if threads else {})
                row.update(getattr(runners[row["backend"]], "cost", {}))
                if args.task in PANDA:
                    row["table_contacts"] = not row["backend"].endswith("-no-table")
                rows.append(row)
                print(f"{args.task} {row['backend']:>16} batch {b:6d}{f' threads {threads:3d}' if threads else ''}: "
                      f"{row['agent_steps_per_s']:12,.0f} agent steps/s  (first call {row['compile_s']:.1f}s)",
                      flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result = {"benchmark": "throughput", "task": args.task, "machine": machine_info(),
              "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "argv": sys.argv[1:] if argv is None else list(argv),
              "rows": rows, "ratios": ratios(rows), **({"scaling": efficiency(rows)} if args.threads else {})}
    for r in (r for r in result["ratios"] if len(r) > 1):
        print("  ".join([f"batch {r['batch']:6d}"]
                        + [f"{k} {v:.2f}" for k, v in r.items() if k not in ("batch", "threads")]
                        + ([f"threads {r['threads']}"] if "threads" in r else [])))
    for r in result.get("scaling", []):
        print(f"{r['backend']:>11} batch {r['batch']:6d} threads {r['threads']:3d}: "
              f"efficiency {r['parallel_efficiency']:.2f}")
    path = out / f"throughput-{args.task}-{tag}.json"
    path.write_text(json.dumps(result, indent=2))
    plot(rows, f"{args.task} on {tag}", path.with_suffix(".png"))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
