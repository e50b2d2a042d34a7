"""Side by side with the paper's stack: SB3 SAC+HER on panda-gym Reach (joints,
PyBullet) against our HER on our Reach (C MuJoCo on CPU, MJX on GPU: `--backend auto`), on the same machine, in one run.

Both sides use the paper's HER settings (the paper's Table 4): one env, one gradient
step per env step (update-to-data ratio 1), batch 256, [256, 256] networks,
γ 0.95, learning starts at step 100, "future" relabelling with k = 4. Two
numbers per side:
- env steps/s: random actions, no learning (ours also at the fast preset's 16
  parallel envs);
- training steps/s: env steps per second of wall clock while learning, over
  the same window of steps (after `--window-start`, so compilation and warm-up
  are left out on both sides).

`--sb3-env ours` gives the SB3 side our Reach instead, through `envs.adapters.sb3`
(the same physics on both sides: what is left is the learner and the env loop).

Needs the optional extra: pip install -e '.[baselines]'

    python benchmarks/vs_sb3.py --steps 6000
    python benchmarks/vs_sb3.py --steps 6000 --sb3-env ours

Writes benchmarks/results/vs_sb3-<device>[-our-env].json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import envs

RESULTS = Path(__file__).resolve().parent / "results"
SB3_ENV = "PandaReachJointsDense-v3"


def sb3_env(kind: str):
    """The env SB3 trains on: panda-gym's Reach (PyBullet), or ours as an SB3 VecEnv."""
    if kind == "ours":
        from envs.adapters.sb3 import GoalSB3VecEnv

        return GoalSB3VecEnv("reach", num_envs=1)
    import gymnasium as gym
    import panda_gym  # noqa: F401  (registers the envs)

    return gym.make(SB3_ENV)


def sb3_env_steps_per_s(steps: int, kind: str = "panda-gym") -> float:
    import numpy as np

    env = sb3_env(kind)
    if kind == "ours":  # a VecEnv of one: it resets ended episodes itself
        env.reset()
        actions = np.random.default_rng(0).uniform(-1, 1, (steps, 1, env.action_space.shape[0])).astype(np.float32)
        env.step(actions[0])  # compiles the step
        t0 = time.perf_counter()
        for a in actions:
            env.step(a)
        rate = steps / (time.perf_counter() - t0)
        env.close()
        return rate
    env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, env.action_space.shape[0])).astype(np.float32)
    t0 = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    rate = steps / (time.perf_counter() - t0)
    env.close()
    return rate


# The paper's HER settings (Table 4) in SB3's terms.
PAPER_HER = dict(learning_starts=100, batch_size=256, gamma=0.95, buffer_size=200_000, train_freq=1, gradient_steps=1,
                 net_arch=[256, 256], n_sampled_goal=4, goal_selection_strategy="future")


def paper_her(env, seed: int):
    """SB3 SAC + HerReplayBuffer on `env` with `PAPER_HER`, on the CPU."""
    from stable_baselines3 import SAC, HerReplayBuffer

    h = PAPER_HER
    return SAC("MultiInputPolicy", env, replay_buffer_class=HerReplayBuffer,
               replay_buffer_kwargs=dict(n_sampled_goal=h["n_sampled_goal"],
                                         goal_selection_strategy=h["goal_selection_strategy"]),
               learning_starts=h["learning_starts"], batch_size=h["batch_size"], gamma=h["gamma"],
               buffer_size=h["buffer_size"], train_freq=h["train_freq"], gradient_steps=h["gradient_steps"],
               policy_kwargs=dict(net_arch=h["net_arch"]), device="cpu", seed=seed, verbose=0)


def sb3_training_steps_per_s(steps: int, window_start: int, kind: str = "panda-gym") -> dict:
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(os.cpu_count() or 1)

    class Clock(BaseCallback):
        def __init__(self):
            super().__init__()
            self.t_start = None

        def _on_step(self) -> bool:
            if self.num_timesteps == window_start:
                self.t_start = time.perf_counter()
            return True

    model = paper_her(sb3_env(kind), seed=0)
    clock = Clock()
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps, callback=clock)
    t_end = time.perf_counter()
    return {"training_steps_per_s": (steps - window_start) / (t_end - clock.t_start),
            "total_wall_s": t_end - t0, "torch": torch.__version__, "torch_threads": torch.get_num_threads()}


def ours_env_steps_per_s(batch: int, steps: int) -> float:
    from throughput import measure

    return measure("reach", batch, steps, repeats=3)["agent_steps_per_s"]


def ours_training_steps_per_s(steps: int, window_start: int) -> dict:
    import csv

    import train

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        train.main(["--algo", "her", "--task", "reach", "--preset", "paper", "--total-steps", str(steps),
                    "--algo.chunk-steps", str(window_start), "--no-progress", "--eval-episodes", "10",
                    "--continuity-goals", "0", "--checkpoint-every", "1000", "--run-dir", tmp])
        total = time.perf_counter() - t0
        with open(Path(tmp) / "timing.csv") as f:
            rows = list(csv.DictReader(f))
    later = rows[1:]  # chunk 0 holds compilation and the random warm-up
    seconds = sum(float(r["chunk_s"]) for r in later)
    return {"training_steps_per_s": len(later) * window_start / seconds, "total_wall_s": total}


def main(argv=None):
    envs.setup()  # the XLA:CPU flags, before anything starts a JAX backend
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=6000, help="training env steps per side")
    p.add_argument("--window-start", type=int, default=1000,
                   help="training steps/s are timed from this step on (a divisor of --steps)")
    p.add_argument("--env-steps", type=int, default=2000, help="random-action steps for env steps/s")
    p.add_argument("--sb3-env", choices=["panda-gym", "ours"], default="panda-gym",
                   help="the SB3 side's env: panda-gym's Reach (PyBullet) or ours (envs.adapters.sb3)")
    p.add_argument("--out", default=str(RESULTS))
    args = p.parse_args(argv)
    if args.window_start < 100 or args.steps <= args.window_start or args.steps % args.window_start:
        p.error("need 100 <= --window-start < --steps, and --steps a multiple of --window-start")
    try:
        import stable_baselines3

        if args.sb3_env == "panda-gym":
            import panda_gym  # noqa: F401
    except ImportError as e:
        p.error(f"{e.name} is missing: pip install -e '.[baselines]'")

    import jax

    from envs.panda.sim import resolve_backend
    from msr_jax.runner.devices import device_tag, machine_info

    result = {"benchmark": "vs_sb3", "machine": machine_info(), "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
              "settings": {"steps": args.steps, "window_start": args.window_start, "update_to_data": 1,
                           "batch_size": 256, "hidden": [256, 256],
                           "sb3_env": SB3_ENV if args.sb3_env == "panda-gym" else
                           f"our reach through envs.adapters.sb3 ({resolve_backend('auto')} backend)",
                           "ours_task": f"reach ({resolve_backend('auto')} backend)", "ours_preset": "paper"},
              "versions": {"stable_baselines3": stable_baselines3.__version__, "jax": jax.__version__}}
    print("env steps/s (random actions) ...", flush=True)
    result["sb3_env_steps_per_s"] = sb3_env_steps_per_s(args.env_steps, args.sb3_env)
    result["ours_env_steps_per_s"] = ours_env_steps_per_s(1, 200)
    result["ours_env_steps_per_s_16_envs"] = ours_env_steps_per_s(16, 200)
    print(f"  SB3's env {result['sb3_env_steps_per_s']:,.0f}   ours 1 env {result['ours_env_steps_per_s']:,.0f}"
          f"   ours 16 envs {result['ours_env_steps_per_s_16_envs']:,.0f}", flush=True)
    print("training steps/s ...", flush=True)
    result["sb3_training"] = sb3_training_steps_per_s(args.steps, args.window_start, args.sb3_env)
    result["ours_training"] = ours_training_steps_per_s(args.steps, args.window_start)
    result["versions"]["torch"] = result["sb3_training"].pop("torch")
    s, o = result["sb3_training"]["training_steps_per_s"], result["ours_training"]["training_steps_per_s"]
    result["ratio_training_ours_over_sb3"] = o / s
    result["ratio_env_ours_over_sb3"] = result["ours_env_steps_per_s"] / result["sb3_env_steps_per_s"]
    result["ratio_env_ours_16_envs_over_sb3"] = result["ours_env_steps_per_s_16_envs"] / result["sb3_env_steps_per_s"]
    print(f"  SB3 {s:,.1f}   ours {o:,.1f}   ratio {o / s:.2f}x", flush=True)
    out = Path(args.out) / f"vs_sb3-{device_tag()}{'-our-env' if args.sb3_env == 'ours' else ''}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
