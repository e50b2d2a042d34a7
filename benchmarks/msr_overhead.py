"""What MSR costs per training step, SAC and PPO, N ∈ {1, 4, 16, 64}.

For each algorithm the script builds the paper's networks (256×256, batch 256
for SAC, minibatch 512 for PPO) on `point` (whose physics is negligible, so
the learner dominates), then times one jitted chunk with MSR off and on,
interleaved round-robin so machine noise hits every variant alike. A training
step is one env step plus one gradient step for SAC (the paper's 1:1 ratio),
and one env step of a rollout plus its share of the PPO epochs for PPO.

Beside each measured ratio it reports the arithmetic floor: the ratio of the
FLOPs XLA counts for the same compiled step with and without MSR. On a
compute-bound CPU the measured ratio cannot fall far below that floor; on a
GPU the extra M·N rows can fill idle lanes and the time ratio can be below it.

    python benchmarks/msr_overhead.py [--repeats 5] [--quick]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax

import envs
from envs import make_env
from msr_jax.agents import make_train
from msr_jax.agents.ppo import PPOConfig
from msr_jax.agents.sac import SACConfig
from msr_jax.msr import PRECISIONS, MSRConfig
from msr_jax.runner.devices import device_tag, machine_info

RESULTS = Path(__file__).resolve().parent / "results"


def sac_config(steps_per_chunk: int, msr: MSRConfig) -> SACConfig:
    # One env, one gradient step per env step: the paper's SAC/HER setting.
    return SACConfig(num_envs=1, hidden=(256, 256), batch_size=256, buffer_size=20_000,
                     learning_starts=0, updates_per_step=1, total_steps=10 * steps_per_chunk,
                     chunk_steps=steps_per_chunk, msr=msr)


def ppo_config(rollouts: int, msr: MSRConfig) -> PPOConfig:
    # The paper's Reach/Push PPO: 16 envs × 512 steps, 5 epochs, minibatch 512.
    n = 16 * 512
    return PPOConfig(num_envs=16, n_steps=512, epochs=5, minibatch_size=512, hidden=(256, 256),
                     total_steps=10 * rollouts * n, chunk_steps=rollouts * n, msr=msr)


def flops(fn, *args) -> float:
    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    if isinstance(cost, (list, tuple)):
        cost = cost[0]
    return float(cost.get("flops", float("nan"))) if cost else float("nan")


def build(algo: str, msr: MSRConfig, size: int, count_flops: bool = True):
    env = make_env("point")
    cfg = sac_config(size, msr) if algo == "sac" else ppo_config(size, msr)
    agent = make_train(cfg, env)
    chunk = jax.jit(agent.train_chunk, donate_argnums=0)
    state = jax.jit(agent.init)(jax.random.PRNGKey(0))
    t0 = time.perf_counter()
    state, m = chunk(state)  # compile
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    # SAC learns only once the buffer holds a batch: fill it before timing.
    while algo == "sac" and int(state.buffer.count) * cfg.num_envs < 2 * cfg.batch_size:
        state, m = chunk(state)
    # The arithmetic of one training step: a chunk of one env step (SAC) or one rollout (PPO).
    one = make_train(dataclasses.replace(cfg, chunk_steps=cfg.num_envs if algo == "sac" else cfg.chunk_steps // size),
                     env)
    step_flops = flops(one.train_chunk, jax.jit(one.init)(jax.random.PRNGKey(0))) if count_flops else float("nan")
    return {"chunk": chunk, "state": state, "steps": agent.steps_per_chunk, "compile_s": compile_s,
            "flops": step_flops, "flops_steps": one.steps_per_chunk}


def measure(algo: str, ns: list[int], repeats: int, size: int, count_flops: bool = True,
            precisions=("float32",)) -> dict:
    variants = {"off": MSRConfig(enabled=False)}
    variants.update({f"N={n}" + ("" if p == "float32" else f" {p}"): MSRConfig(enabled=True, num_perturbations=n,
                                                                              precision=p)
                     for p in precisions for n in ns})
    built = {k: build(algo, v, size, count_flops) for k, v in variants.items()}
    times = {k: [] for k in variants}
    for _ in range(repeats):  # round-robin: noise lands on every variant
        for k, b in built.items():
            t0 = time.perf_counter()
            b["state"], m = b["chunk"](b["state"])
            jax.block_until_ready(m)
            times[k].append((time.perf_counter() - t0) / b["steps"])
    base = statistics.median(times["off"])
    base_flops = built["off"]["flops"] / built["off"]["flops_steps"]
    out = {}
    for k, b in built.items():
        med = statistics.median(times[k])
        f = b["flops"] / b["flops_steps"]
        ratio, floor = med / base, f / base_flops
        out[k] = {
            "median_s_per_step": med,
            "all_s_per_step": times[k],
            "ratio_vs_off": ratio,
            "flops_per_step": f,
            "arithmetic_floor_ratio": floor,
            "ratio_over_floor": ratio / floor,
            "compile_s": b["compile_s"],
        }
        print(f"{algo} {k:>14}: {med * 1e6:9.1f} µs/step  ratio {ratio:5.2f}  floor {floor:5.2f}  "
              f"ratio/floor {ratio / floor:4.2f}", flush=True)
    return out


def main(argv=None):
    envs.setup()  # the XLA:CPU flags, before anything starts a JAX backend
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--n", type=int, nargs="+", default=[1, 4, 16, 64])
    p.add_argument("--sac-steps", type=int, default=500, help="SAC training steps per timed chunk")
    p.add_argument("--ppo-rollouts", type=int, default=1, help="PPO rollouts per timed chunk")
    p.add_argument("--algos", nargs="+", default=["sac", "ppo"], choices=["sac", "ppo"])
    p.add_argument("--no-flops", action="store_true",
                   help="skip the FLOP count (a second compile per variant); the floor is then NaN. "
                        "XLA's FLOP count is the program's, so a CPU run's floor holds for a GPU too")
    p.add_argument("--tag", default=None, help="name in the output file (default: the backend)")
    p.add_argument("--precision", nargs="+", default=["float32"], choices=PRECISIONS,
                   help="arithmetic of MSR's perturbed passes, one set of N per value")
    p.add_argument("--out", default=str(RESULTS))
    args = p.parse_args(argv)
    if args.repeats < 1 or any(n < 1 for n in args.n):
        p.error("--repeats and every --n must be >= 1")

    result = {"benchmark": "msr_overhead", "machine": machine_info(), "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
              "task": "point", "repeats": args.repeats, "results": {}}
    for algo in args.algos:
        size = args.sac_steps if algo == "sac" else args.ppo_rollouts
        result["results"][algo] = measure(algo, args.n, args.repeats, size, not args.no_flops, args.precision)
    tag = args.tag or device_tag()
    out = Path(args.out) / f"msr_overhead-{tag}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
