"""At what budget does SB3 learn our Reach? SB3 SAC + HER on `envs.adapters.sb3.GoalSB3VecEnv`.

The SB3 side of vs_sb3.py (the paper's HER settings, Table 4: one env, one gradient step per
env step, batch 256, [256, 256], γ 0.95, learning starts at 100, "future" with k = 4), trained
on our Reach through the adapter, with a deterministic evaluation every `--eval-every` env
steps on a second adapter env (`--eval-episodes` episodes, new goals). The curve shows where
SB3 learns on our env, so a user whose short SB3 run shows 0 % knows whether the adapter or
the budget is the cause. Stops at `--steps` or once `--target` success is reached.

Needs the optional extra: pip install -e '.[baselines]'

    python benchmarks/sb3_budget.py --steps 60000 --eval-every 5000

Writes benchmarks/results/sb3_budget-<task>-<device>.json (rewritten after every evaluation).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

RESULTS = Path(__file__).resolve().parent / "results"


def evaluate(model, env, episodes: int) -> dict:
    """Deterministic episodes of `model` on the one-env adapter `env`: success rate and mean return."""
    import numpy as np

    successes, returns = [], []
    obs = env.reset()
    ret = 0.0
    while len(successes) < episodes:
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, done, info = env.step(action)
        ret += float(reward[0])
        if done[0]:
            successes.append(float(info[0].get("is_success", 0.0)))
            returns.append(ret)
            ret = 0.0
    return {"success_rate": float(np.mean(successes)), "return_mean": float(np.mean(returns))}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="reach", choices=["reach", "push"])
    p.add_argument("--steps", type=int, default=60_000, help="env steps at most")
    p.add_argument("--eval-every", type=int, default=5_000)
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--target", type=float, default=0.9, help="stop once the success rate reaches this")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--torch-threads", type=int, default=1,
                   help="torch's threads (one: its spinning threads lose far more than they gain on a shared CPU)")
    p.add_argument("--out", default=str(RESULTS))
    p.add_argument("--tag", default=None)
    args = p.parse_args(argv)
    if args.eval_every <= 0 or args.steps < args.eval_every:
        p.error("--eval-every must be positive and at most --steps")
    try:
        import stable_baselines3
        import torch
        from stable_baselines3.common.callbacks import BaseCallback
    except ImportError:
        p.error("needs the baselines extra: pip install -e '.[baselines]'")
    import envs

    envs.setup()
    import jax

    from envs.adapters.sb3 import GoalSB3VecEnv
    from msr_jax.runner.devices import device_tag, machine_info
    from vs_sb3 import PAPER_HER, paper_her

    torch.set_num_threads(args.torch_threads)
    out = Path(args.out) / f"sb3_budget-{args.task}-{args.tag or device_tag()}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {"benchmark": "sb3_budget", "machine": machine_info(), "task": args.task,
              "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
              "command": "python benchmarks/sb3_budget.py " + " ".join(argv if argv is not None else sys.argv[1:]),
              "settings": {k: getattr(args, k) for k in ("steps", "eval_every", "eval_episodes", "target", "seed",
                                                         "torch_threads")},
              "sb3": PAPER_HER,
              "versions": {"stable_baselines3": stable_baselines3.__version__, "torch": torch.__version__,
                           "jax": jax.__version__, "torch_threads": torch.get_num_threads()},
              "curve": [], "steps_to_target": None}
    train_env = GoalSB3VecEnv(args.task, num_envs=1)
    eval_env = GoalSB3VecEnv(args.task, num_envs=1)
    eval_env.seed(args.seed + 10_000)  # SB3's seeding: the next reset draws from it
    model = paper_her(train_env, seed=args.seed)
    t0 = time.perf_counter()

    class Evaluate(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % 1000 == 0:
                print(f"{self.num_timesteps:>8,} steps  {time.perf_counter() - t0:7.0f} s", flush=True)
            if self.num_timesteps % args.eval_every:
                return True
            point = {"steps": self.num_timesteps, "wall_s": time.perf_counter() - t0,
                     **evaluate(self.model, eval_env, args.eval_episodes)}
            result["curve"].append(point)
            print(f"{point['steps']:>8,} steps  {point['wall_s']:7.0f} s  success {point['success_rate']:.2f}"
                  f"  return {point['return_mean']:.2f}", flush=True)
            reached = point["success_rate"] >= args.target
            if reached and result["steps_to_target"] is None:
                result["steps_to_target"] = point["steps"]
            result["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S")
            out.write_text(json.dumps(result, indent=2) + "\n")
            return not reached

    model.learn(total_timesteps=args.steps, callback=Evaluate())
    train_env.close()
    eval_env.close()
    print(f"steps to {args.target:.0%} success: {result['steps_to_target']}; wrote {out}")
    return result


if __name__ == "__main__":
    main()
