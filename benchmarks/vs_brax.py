"""Brax's own PPO and SAC against ours, on the same env, card and call.

    python benchmarks/vs_brax.py --task reach              # MJX Reach: GC-PPO / brax PPO, GC-SAC, HER / brax SAC
    python benchmarks/vs_brax.py --task point --quick      # a check of the script on a CPU

Brax trains our task through `envs.adapters.brax` (its VmapWrapper and EpisodeWrapper,
then our full reset, so each episode gets a fresh goal), with the shape of our fast preset
on this machine as far as its API allows: the same envs, rollout length, samples per
minibatch, epochs, updates per vector step, batch, replay, discount, learning rate,
clip and hidden layers; its own networks, observation handling and evaluation (the mean
over `num_eval_envs` episodes of the summed success flag, which ends an episode, so a
success rate). Ours train as `benchmarks/time_to_success.py` runs a row (an evaluation of
100 episodes after every chunk, stopping at the threshold).

For each: training env steps/s (Brax's `training/sps`; ours the chunks' rate), wall time
from the train call to the first evaluation at >= the threshold (compilation included
on both sides) and the success at that point or at the end. Writes
benchmarks/results/vs_brax-<task>-<device>.json and .png.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax

import envs
from msr_jax.experiment import Experiment
from msr_jax.runner import compile_cache
from msr_jax.runner.devices import device_tag, machine_info

RESULTS = Path(__file__).resolve().parent / "results"


def _curve_fn(curve: list, t0: float):
    def progress(step, metrics):
        curve.append({"wall_s": time.perf_counter() - t0, "env_steps": int(step),
                      "success": float(metrics.get("eval/episode_success", float("nan"))),
                      "sps": float(metrics.get("training/sps", float("nan")))})
    return progress


def _brax_result(name: str, curve: list, threshold: float, wall: float, settings: dict) -> dict:
    hit = next((c for c in curve if c["success"] >= threshold), None)
    sps = [c["sps"] for c in curve if c["sps"] == c["sps"] and c["sps"] > 0]
    return {"side": "brax", "name": name, "reached": hit is not None, "threshold": threshold,
            "seconds_to_threshold": hit["wall_s"] if hit else None,
            "steps_to_threshold": hit["env_steps"] if hit else None,
            "success_at_stop": hit["success"] if hit else (curve[-1]["success"] if curve else float("nan")),
            "steps_per_second": max(sps) if sps else float("nan"), "wall_s": wall, "curve": curve,
            "settings": settings}


def brax_ppo(task: str, threshold: float, total_steps: int | None, num_evals: int, shape: str = "auto") -> dict:
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as ppo

    from envs.adapters.brax import BraxGoalEnv, wrap_env_fn

    exp = Experiment.from_preset("ppo", task, "fast", shape=shape)
    cfg, env = exp.algo, BraxGoalEnv.make(task, backend=exp.physics, obs="dict")
    steps = total_steps or cfg.total_steps
    # One Brax training step: batch_size × num_minibatches trajectories of unroll_length from
    # num_envs envs; ours: num_envs × n_steps samples split into minibatches.
    minibatches = cfg.num_envs * cfg.n_steps // cfg.minibatch_size
    settings = dict(num_timesteps=steps, num_envs=cfg.num_envs, unroll_length=cfg.n_steps,
                    batch_size=cfg.num_envs // minibatches, num_minibatches=minibatches,
                    num_updates_per_batch=cfg.epochs, learning_rate=cfg.lr, discounting=cfg.gamma,
                    gae_lambda=cfg.gae_lambda, clipping_epsilon=cfg.clip, entropy_cost=cfg.ent_coef,
                    vf_loss_coefficient=cfg.vf_coef, max_grad_norm=cfg.max_grad_norm,
                    episode_length=env.episode_length, num_evals=num_evals, num_eval_envs=100)
    curve, t0 = [], time.perf_counter()
    ppo.train(environment=env, wrap_env_fn=wrap_env_fn, deterministic_eval=True, seed=0,
              network_factory=functools.partial(ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=cfg.hidden,
                                                value_hidden_layer_sizes=cfg.hidden, activation=jax.nn.tanh),
              progress_fn=_curve_fn(curve, t0), **settings)
    return _brax_result("brax PPO", curve, threshold, time.perf_counter() - t0, settings)


def brax_sac(task: str, threshold: float, total_steps: int | None, num_evals: int, shape: str = "auto") -> dict:
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as sac

    from envs.adapters.brax import BraxGoalEnv, wrap_env_fn

    exp = Experiment.from_preset("sac", task, "fast", shape=shape)
    cfg, env = exp.algo, BraxGoalEnv.make(task, backend=exp.physics, obs="flat")
    settings = dict(num_timesteps=total_steps or cfg.total_steps, num_envs=cfg.num_envs,
                    batch_size=cfg.batch_size, grad_updates_per_step=cfg.updates_per_step,
                    min_replay_size=cfg.learning_starts, max_replay_size=cfg.buffer_size, tau=cfg.tau,
                    learning_rate=cfg.lr, discounting=cfg.gamma, episode_length=env.episode_length,
                    num_evals=num_evals, num_eval_envs=100)
    curve, t0 = [], time.perf_counter()
    sac.train(environment=env, wrap_env_fn=wrap_env_fn, deterministic_eval=True, seed=0,
              network_factory=functools.partial(sac_networks.make_sac_networks, hidden_layer_sizes=cfg.hidden),
              progress_fn=_curve_fn(curve, t0), **settings)
    return _brax_result("brax SAC", curve, threshold, time.perf_counter() - t0, settings)


def ours(task: str, row: str, threshold: float, total_steps: int | None, shape: str = "auto") -> dict:
    import time_to_success

    with tempfile.TemporaryDirectory() as tmp:
        r = time_to_success.one_row(task, row, threshold, "fast", total_steps, Path(tmp) / row, shape)
    return {"side": "msr-jax", **r}


def plot(rows: list[dict], title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for r in rows:
        xs, ys = ([c["wall_s"] for c in r["curve"]], [c["success"] for c in r["curve"]]) if "curve" in r else (
            [r["seconds_to_threshold"] or r["wall_s"]], [r["success_at_stop"]])
        ax.plot(xs, ys, "o-", label=f"{r['name']} ({r['side']})")
    ax.axhline(rows[0]["threshold"], color="gray", lw=0.8, ls="--")
    ax.set_xlabel("wall time from the train call (s)")
    ax.set_ylabel("evaluation success")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None):
    envs.setup()  # the XLA:CPU flags, before anything starts a JAX backend
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="reach")
    p.add_argument("--sides", default="ppo,brax-ppo,sac,her,brax-sac",
                   help="comma-separated: ppo, sac, her (ours), brax-ppo, brax-sac")
    p.add_argument("--threshold", type=float, default=0.9)
    p.add_argument("--num-evals", type=int, default=20, help="Brax's evaluations over a run")
    p.add_argument("--quick", action="store_true", help="a few thousand steps per side: checks the script")
    p.add_argument("--shape", default="auto", choices=["auto", "cpu", "accelerator"],
                   help="the fast preset's shape both sides take (default: this machine's)")
    p.add_argument("--out", default=str(RESULTS))
    p.add_argument("--tag", default=None)
    args = p.parse_args(argv)
    sides = [s.strip() for s in args.sides.split(",") if s.strip()]
    known = {"ppo", "sac", "her", "brax-ppo", "brax-sac"}
    if not sides or set(sides) - known:
        p.error(f"--sides: choose from {', '.join(sorted(known))}")
    compile_cache.enable(False)  # both sides pay their compilation, as a first run does
    steps = {"ppo": 2 * 65_536, "sac": 4_000} if args.quick else {"ppo": None, "sac": None}
    tag = args.tag or device_tag()
    out = Path(args.out) / f"vs_brax-{args.task}-{tag}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {"benchmark": "vs_brax", "task": args.task, "device": tag, "machine": machine_info(),
              "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "command": " ".join(sys.argv), "quick": args.quick,
              "rows": []}
    for side in sides:
        if side == "brax-ppo":
            r = brax_ppo(args.task, args.threshold, steps["ppo"], args.num_evals, args.shape)
        elif side == "brax-sac":
            r = brax_sac(args.task, args.threshold, steps["sac"], args.num_evals, args.shape)
        else:
            r = ours(args.task, side, args.threshold, steps["ppo" if side == "ppo" else "sac"], args.shape)
        result["rows"].append(r)
        out.write_text(json.dumps(result, indent=2) + "\n")  # after every side: a cut-off run keeps them
        t = r["seconds_to_threshold"]
        print(f"{r['name']:>10} ({r['side']}): {r['steps_per_second']:12,.0f} env steps/s  "
              f"{'reached' if r['reached'] else 'NOT reached'} {args.threshold:.0%}"
              f"{f' in {t:.1f} s' if t else ''}  (success {r['success_at_stop']:.2f}, wall {r['wall_s']:.1f} s)",
              flush=True)
    plot(result["rows"], f"{args.task} on {tag}: ours vs Brax", out.with_suffix(".png"))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
