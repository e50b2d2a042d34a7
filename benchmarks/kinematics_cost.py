"""What the Panda control step's kinematics after its substeps cost on MJX: the arm's chain
(`envs.panda.kinematics.ArmChain`, as the env runs) against `mjx.kinematics` of the whole scene
(as it ran before), in one process, interleaved.

    python benchmarks/kinematics_cost.py --batch 1024 --steps 10 --repeats 3

For each task: agent steps/s of a jitted scan of auto-reset steps (benchmarks/throughput.py's
runner), XLA's cost analysis (FLOPs, bytes per agent step), and one env's control step
jitted alone: its StableHLO ops and the least seconds it lowers and compiles in over
`--compiles` fresh compilations, for both. Writes
benchmarks/results/kinematics_cost-<device>.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax

import envs
from msr_jax.runner.devices import device_tag, machine_info
from throughput import RESULTS, interleaved, jax_runner


def scene_kinematics(task) -> None:
    """The task's MJX control step with `mjx.kinematics` of the whole scene after the substeps."""
    from mujoco import mjx

    sim = task.sim

    def physics(state, target):
        d = mjx.kinematics(sim.mx, sim.mjx_substeps(state, target))
        return sim.sim_of(d), sim.arm_of_scene(d)

    sim._physics = physics


def step_program(task, prepare=None, times: int = 3) -> dict:
    """One env's control step, jitted from scratch `times` times: its StableHLO ops and the least
    seconds its lowering and its XLA compile took."""
    from envs import make_env

    lower_s, xla_s = [], []
    for _ in range(times):
        env = make_env(task, backend="mjx")
        if prepare is not None:
            prepare(env.task)
        state = env.reset(jax.random.split(jax.random.PRNGKey(0), 1))
        t0 = time.perf_counter()
        lowered = jax.jit(env.step).lower(state, jax.numpy.zeros((1, env.action_dim)))
        t1 = time.perf_counter()
        lowered.compile()
        lower_s.append(t1 - t0)
        xla_s.append(time.perf_counter() - t1)
    ops = sum(1 for line in lowered.as_text().splitlines() if "stablehlo." in line)
    return {"step_ops": ops, "step_lower_s": min(lower_s), "step_xla_s": min(xla_s)}


def main(argv=None):
    envs.setup()
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", default=["reach", "push"], choices=["reach", "push"])
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--compiles", type=int, default=3, help="compilations of each step (the least time counts)")
    p.add_argument("--out", default=str(RESULTS))
    args = p.parse_args(argv)
    if min(args.batch, args.steps, args.repeats, args.compiles) < 1:
        p.error("batch, steps, repeats and compiles must be >= 1")
    ways = {"arm-chain": None, "scene-kinematics": scene_kinematics}
    rows = []
    for task in args.tasks:
        runners, programs = {}, {}
        for name, prepare in ways.items():
            _, call = jax_runner(task, args.batch, args.steps, "mjx", cost=True, prepare=prepare)
            runners[name], programs[name] = call, step_program(task, prepare, args.compiles)
        for row in interleaved(runners, args.batch, args.steps, args.repeats):
            row.update(task=task, **programs[row["backend"]], **runners[row["backend"]].cost)
            row["kinematics"] = row.pop("backend")
            row.pop("compile_s")  # the scan was compiled for its cost analysis before its first call
            rows.append(row)
            print(f"{task} {row['kinematics']:>16}: {row['agent_steps_per_s']:10,.0f} agent steps/s, "
                  f"{row['flops_per_agent_step']:,.0f} FLOPs, one step {row['step_ops']} ops, "
                  f"lowered in {row['step_lower_s']:.1f} s, compiled in {row['step_xla_s']:.1f} s", flush=True)
    ratios = []
    for task in args.tasks:
        new, old = (next(r for r in rows if r["task"] == task and r["kinematics"] == k) for k in ways)
        ratios.append({"task": task, **{f"{key}_arm_over_scene": new[key] / old[key]
                                        for key in ("agent_steps_per_s", "flops_per_agent_step",
                                                    "bytes_per_agent_step", "step_ops", "step_lower_s", "step_xla_s")}})
        print(task, "  ".join(f"{k} {v:.2f}" for k, v in ratios[-1].items() if k != "task"))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"kinematics_cost-{device_tag()}.json"
    path.write_text(json.dumps({"benchmark": "kinematics_cost", "machine": machine_info(),
                                "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
                                "argv": sys.argv[1:] if argv is None else list(argv), "rows": rows,
                                "ratios": ratios}, indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
