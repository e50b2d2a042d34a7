"""Train a goal-conditioned agent, with or without MSR, and evaluate it.

    python train.py                                   # HER on `point`, a minute on a CPU
    python train.py --algo ppo --task point --msr --num-seeds 4
    python train.py --algo sac --preset paper --set batch_size=512 lr=1e-3

Everything goes to --run-dir: config.json, metrics.csv (one row per chunk),
summary.json (success rate, J, speed) and params.msgpack (the final actor).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import tyro

import envs  # noqa: F401  (sets the XLA:CPU flags before jax starts a backend)


@dataclass
class Args:
    algo: Literal["sac", "her", "ppo"] = "her"
    """GC-SAC, HER (SAC + hindsight relabelling) or GC-PPO."""
    task: str = "point"
    """Task name (see envs.TASKS)."""
    backend: Literal["auto", "mjx", "mujoco"] = "auto"
    """Physics of reach/push: MJX, C MuJoCo on host threads, or auto (mujoco on CPU, mjx otherwise)."""
    msr: bool = False
    """Add the MSR regulariser (the paper's MSR-* rows)."""
    preset: Literal["fast", "paper"] = "fast"
    """Hyper-parameters: many parallel envs (fast) or the paper's tables (paper)."""
    seed: int = 0
    num_seeds: int = 1
    """Seeds trained together in one vmapped run."""
    total_steps: Optional[int] = None
    """Env steps per seed (default: the preset's)."""
    num_envs: Optional[int] = None
    """Parallel envs per seed (default: the preset's)."""
    run_dir: Optional[str] = None
    """Where results go (default: runs/<algo>-<task>[-msr]-<time>)."""
    overwrite: bool = False
    """Replace a run already in --run-dir."""
    eval_episodes: int = 1000
    """Episodes (sampled goals) per seed for the final success rate and J(π)."""
    continuity_goals: int = 100
    """Achievable goals whose adjacent grids give D_KL, return gap and adjacent success (0: skip)."""
    eval_every: int = 0
    """Also evaluate (smaller) every this many chunks, into metrics.csv (0: only at the end)."""
    msr_epsilon: Optional[tuple[float, ...]] = None
    """ε' per goal dimension, in goal units (default: the task's, the paper's ε' = δ)."""
    msr_beta: float = 0.1
    msr_strength: float = 1e-3
    """λ."""
    msr_num_perturbations: int = 16
    msr_margin: Literal["sample", "batch"] = "sample"
    """Hinge per sample (Algorithm 1) or on the batch mean KL (Eq. 6)."""
    time_budget: Optional[float] = None
    """Minutes of training after which the run stops, checkpoints and is evaluated (resumable)."""
    checkpoint_every: int = 10
    """Save the whole train state every this many chunks (and at the end)."""
    keep_checkpoints: int = 3
    resume: Optional[str] = None
    """Continue the run in this dir from its latest checkpoint (its own config is used)."""
    set: tuple[str, ...] = ()
    """Overrides of the algorithm config, as field=value (e.g. batch_size=512 hidden=64,64)."""
    progress: bool = True


def _parse_override(cfg, item: str):
    name, sep, raw = item.partition("=")
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    if not sep or name not in fields or name == "msr":
        allowed = ", ".join(n for n in fields if n != "msr")
        raise ValueError(f"--set {item!r}: expected field=value with field one of {allowed}")
    current = getattr(cfg, name)
    try:
        if isinstance(current, bool):
            if raw.lower() not in ("true", "false", "1", "0"):
                raise ValueError
            value = raw.lower() in ("true", "1")
        elif isinstance(current, tuple):
            value = tuple(int(x) for x in raw.split(",") if x)
        elif current is None or isinstance(current, float):
            value = None if raw.lower() == "none" else float(raw)
        else:
            value = type(current)(raw)
    except ValueError:
        raise ValueError(f"--set {item!r}: {name} needs a value like {current!r}") from None
    return name, value


def build(args: Args):
    """Validate everything and build (config, env); raises ValueError with one line."""
    from envs import make_env
    from msr_jax.msr import MSRConfig
    from msr_jax.presets import preset

    if args.num_seeds < 1:
        raise ValueError(f"num_seeds: must be >= 1, got {args.num_seeds}")
    if args.checkpoint_every < 1:
        raise ValueError(f"checkpoint_every: must be >= 1, got {args.checkpoint_every}")
    if args.keep_checkpoints < 1:
        raise ValueError(f"keep_checkpoints: must be >= 1, got {args.keep_checkpoints}")
    if args.continuity_goals < 0:
        raise ValueError(f"continuity_goals: must be >= 0, got {args.continuity_goals}")
    if args.eval_every < 0:
        raise ValueError(f"eval_every: must be >= 0, got {args.eval_every}")
    if args.eval_episodes < 1:
        raise ValueError(f"eval_episodes: must be >= 1, got {args.eval_episodes}")
    from envs import TASKS

    if args.task not in TASKS:
        raise ValueError(f"unknown task {args.task!r}; choose one of {', '.join(TASKS)}")
    msr = MSRConfig(
        enabled=args.msr,
        epsilon=args.msr_epsilon,
        beta=args.msr_beta,
        num_perturbations=args.msr_num_perturbations,
        strength=args.msr_strength,
        margin=args.msr_margin,
    )
    cfg = preset(args.algo, args.task, args.preset, msr)
    changes = dict(_parse_override(cfg, item) for item in args.set)
    if args.total_steps is not None:
        changes["total_steps"] = args.total_steps
    if args.num_envs is not None:
        changes["num_envs"] = args.num_envs
    cfg = dataclasses.replace(cfg, **changes)  # re-runs the config's validation
    host_task = args.task == "vvc"
    if host_task and args.num_seeds > 1:
        raise ValueError("num_seeds: the vvc task runs in a host simulator pool and trains one seed per run")
    env = make_env(args.task, backend=args.backend, **({"num_envs": cfg.num_envs} if host_task else {}))
    return cfg, env


def _resumed_args(run_dir: str) -> Args:
    """The Args a run was started with, read back from its config.json."""
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise ValueError(f"--resume {run_dir}: no run there (missing {path})")
    try:
        saved = json.loads(path.read_text())["args"]
        fields = {f.name for f in dataclasses.fields(Args)}
        saved = {k: tuple(v) if isinstance(v, list) else v for k, v in saved.items() if k in fields}
        return dataclasses.replace(Args(**saved), resume=run_dir, run_dir=run_dir, overwrite=False)
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"--resume {run_dir}: unreadable config.json ({err})") from None


def main(argv=None) -> dict:
    args = tyro.cli(Args, args=argv)
    try:
        if args.resume is not None:
            given = args
            args = _resumed_args(args.resume)
            args = dataclasses.replace(args, progress=given.progress,
                                       time_budget=args.time_budget if given.time_budget is None else given.time_budget)
        if args.time_budget is not None and not args.time_budget > 0:
            raise ValueError(f"--time-budget: must be > 0 minutes, got {args.time_budget}")
        cfg, env = build(args)
        from msr_jax.agents import make_train
        from msr_jax.run import prepare_run_dir, run

        agent = make_train(cfg, env)
        name = f"{args.algo}-{args.task}{'-msr' if args.msr else ''}"
        run_dir = args.run_dir or f"runs/{name}-{time.strftime('%Y%m%d-%H%M%S')}"
        if args.resume is None:
            prepare_run_dir(run_dir, args.overwrite)  # fail before compiling
        elif not (Path(run_dir) / "checkpoints").is_dir():
            raise ValueError(f"--resume {run_dir}: the run has no checkpoints to continue from")
    except (ValueError, TypeError) as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2)
    print(f"{name}: {cfg.total_steps:,} env steps × {args.num_seeds} seed(s), preset {args.preset}")
    from msr_jax.checkpoint import CheckpointError
    from msr_jax.run import TrainingDiverged

    try:
        return run(
            agent, env,
            config={"args": args, "algo_config": cfg},
            run_dir=run_dir, seed=args.seed, num_seeds=args.num_seeds,
            eval_episodes=args.eval_episodes, overwrite=args.overwrite, progress=args.progress,
            checkpoint_every=args.checkpoint_every, keep_checkpoints=args.keep_checkpoints,
            resume=args.resume is not None,
            continuity_goals=args.continuity_goals, eval_every=args.eval_every,
            time_budget_s=None if args.time_budget is None else 60.0 * args.time_budget,
        )
    except (TrainingDiverged, CheckpointError) as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(1)


if __name__ == "__main__":
    main()
