"""An experiment: what to train and how to run it, parsed once and passed down whole.

`Experiment(task, backend, preset, algo, run)`: the task (a name of `envs.registry`),
its physics backend, the algorithm's config (`SACConfig` for GC-SAC and HER,
`PPOConfig` for GC-PPO; MSR nested as `algo.msr`) and the `RunConfig` (seeds,
run dir, evaluation, checkpoints; the runner's own, `msr_jax.runner.config`). Every dataclass validates itself, so a bad
value fails in one line before anything compiles. `Experiment.from_preset`
fills the algorithm's fields from `msr_jax.presets`; `build(exp) -> (agent, env)`.
`train.py` lets tyro parse an `Experiment` directly; `reproduce` builds them.

A run dir's `config.json` is `to_json(exp)` (with a version field); `load` reads
it back, runs written before the version field included.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, Union

import tyro

from envs.registry import BACKENDS, TASKS, check_backend, task_info
from envs.vvc.pool import FLYCRAFT, VVCSemantics
from msr_jax import presets
from msr_jax.agents.ppo import PPOConfig
from msr_jax.agents.sac import SACConfig
from msr_jax.msr import MSRConfig
from msr_jax.runner.config import RunConfig  # the runner's own; also found here, as always
from msr_jax.runner.jsonable import to_jsonable

CONFIG_VERSION = 2
ALGOS = ("sac", "her", "ppo")
ALGO_NAMES = {"sac": "GC-SAC", "her": "HER", "ppo": "GC-PPO"}


AlgoConfig = Union[SACConfig, PPOConfig]


@dataclass(frozen=True)
class Experiment:
    """What to train: the task, its physics, the algorithm (MSR nested) and the run."""

    task: Annotated[str, tyro.conf.arg(help=f"The task: {', '.join(TASKS)}.")] = "point"
    backend: Literal["auto", "mjx", "mujoco"] = "auto"
    """Physics of reach/push: MJX, C MuJoCo on host threads, or auto (mujoco on CPU, mjx otherwise)."""
    preset: Literal["fast", "paper"] = "fast"
    """Where the --algo.* defaults come from: paper (the paper's tables) or fast (many parallel envs)."""
    shape: Literal["auto", "cpu", "accelerator"] = "auto"
    """The fast preset's shape: cpu (16 Panda SAC/HER envs, 2 updates per vector step; 1024 PPO envs) or
    accelerator (512 SAC/HER envs, 8 updates of batch 2048; 4096 PPO envs); auto picks it from JAX's
    backend when the defaults are built, and config.json records the choice."""
    algo: AlgoConfig = SACConfig(her=True)
    run: Annotated[RunConfig, tyro.conf.OmitArgPrefixes] = RunConfig()
    vvc: VVCSemantics = VVCSemantics()
    """The vvc task's rules where ours and the authors' FlyCraft code differ (docs/tasks.md); the paper
    preset takes the authors'."""

    def __post_init__(self):
        info = task_info(self.task)
        check_backend(self.task, self.backend)
        if self.backend not in BACKENDS:
            raise ValueError(f"backend: must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        if not info.vmappable and self.run.num_seeds != 1:
            raise ValueError(f"num_seeds: the {self.task} task runs in a host simulator pool and trains one "
                             "seed per run")
        if self.task != "vvc" and self.vvc != VVCSemantics():
            raise ValueError(f"--vvc.*: options of the vvc task, not of {self.task}")

    def env_options(self) -> dict:
        """The task's own options for `make_env`."""
        return {"semantics": self.vvc} if self.task == "vvc" else {}

    @property
    def algo_name(self) -> str:
        """'sac', 'her' or 'ppo'."""
        if isinstance(self.algo, PPOConfig):
            return "ppo"
        return "her" if self.algo.her else "sac"

    @property
    def name(self) -> str:
        return f"{self.algo_name}-{self.task}{'-msr' if self.algo.msr.enabled else ''}"

    @classmethod
    def from_preset(cls, algo: str = "her", task: str = "point", preset: str = "fast", *, msr=False,
                    backend: str = "auto", run: RunConfig | None = None, shape: str = "auto",
                    platform: str | None = None) -> Experiment:
        """The preset's config of `algo` on `task`; `msr` is a bool or an `MSRConfig`;
        `shape` "auto" takes the kind of `platform` (default: JAX's backend). Without `run`,
        the run's defaults with the task's evaluation size."""
        if algo not in ALGOS:
            raise ValueError(f"algo: must be one of {', '.join(ALGOS)}, got {algo!r}")
        msr = msr if isinstance(msr, MSRConfig) else MSRConfig(enabled=bool(msr))
        shape = presets.shape_for(shape, platform)
        info = task_info(task)
        cfg = presets.preset(algo, info.family, task, preset, msr, shape=shape)
        if run is None:
            run = RunConfig(eval_episodes=info.eval_size[0], continuity_goals=info.eval_size[1])
        vvc = VVCSemantics()
        if task == "vvc" and preset == "paper":  # the authors' rules and their grid D_KL (docs/tasks.md)
            vvc, run = FLYCRAFT, dataclasses.replace(run, kl_direction="clean||perturbed")
        return cls(task=task, backend=backend, preset=preset, shape=shape, algo=cfg, run=run, vvc=vvc)

    def with_algo(self, **changes) -> Experiment:
        return dataclasses.replace(self, algo=dataclasses.replace(self.algo, **changes))

    def with_num_envs(self, num_envs: int) -> Experiment:
        """On `num_envs` envs per seed (PPO keeps its minibatches per rollout)."""
        return dataclasses.replace(self, algo=self.algo.with_num_envs(num_envs))

    def with_msr(self, **changes) -> Experiment:
        return self.with_algo(msr=dataclasses.replace(self.algo.msr, **changes))

    def with_run(self, **changes) -> Experiment:
        return dataclasses.replace(self, run=dataclasses.replace(self.run, **changes))


# What a resumed run may take from the command line (config.json then records it); any other
# change is refused. A larger --total-steps trains the run on (PPO's decaying learning rate, where
# on, is then stretched over the new total).
RESUMABLE = ("algo.total_steps", "run.progress", "run.time_budget", "run.compile_cache", "run.eval_episodes",
             "run.continuity_goals", "run.eval_every", "run.checkpoint_every", "run.keep_checkpoints",
             "run.target_success", "run.log", "run.devices", "run.kl_direction")


def describe(exp: Experiment, agent) -> str:
    """The run's header: what will train, with the steps that will actually run."""
    steps = agent.num_chunks * agent.steps_per_chunk
    asked = exp.algo.total_steps
    why = ("" if steps == asked else
           f" (asked {asked:,}: {agent.num_chunks} chunks of {agent.steps_per_chunk:,}, a whole number of "
           f"{'rollouts' if isinstance(exp.algo, PPOConfig) else 'vector steps'} of {exp.algo.num_envs} envs)")
    return (f"{exp.name}: {steps:,} env steps per seed{why} × {exp.run.num_seeds} seed(s), preset {exp.preset} "
            f"({exp.shape} shape)")


def _flag(path: str) -> str:
    """The command-line flag of a dotted field path (run fields have no prefix)."""
    return "--" + (path[4:] if path.startswith("run.") else path).replace("_", "-")


def _differences(a, b, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in a.keys() | b.keys() for d in _differences(a.get(k), b.get(k), f"{prefix}{k}.")]
    return [] if a == b else [prefix[:-1]]


def resumed(saved: Experiment, given: Experiment) -> Experiment:
    """The experiment a --resume continues: the saved one, with the options in
    `RESUMABLE` as given; any other option that differs is refused in one line."""
    refused = sorted(d for d in _differences(to_jsonable(saved), to_jsonable(given)) if d not in RESUMABLE)
    if refused:
        allowed = ", ".join(_flag(r) for r in RESUMABLE)
        raise ValueError(f"--resume: {', '.join(_flag(r) for r in refused)} cannot change on resume "
                         f"(the run keeps its own config; only {allowed} may be given)")
    return given


def build(exp: Experiment):
    """(agent, env) of an experiment; nothing compiles yet."""
    from envs import make_env

    env = make_env(exp.task, backend=exp.backend, num_envs=exp.algo.num_envs, **exp.env_options())
    return make_agent(exp, env), env


def make_agent(exp: Experiment, env):
    """The agent of `exp` on `env`. A host-simulated env's calls are split over the devices the
    run lays its envs out on (`runner.devices.data_mesh`), each process simulating its own devices' envs."""
    from msr_jax.agents import make_train
    from msr_jax.runner.devices import data_mesh

    split = env if env.vmappable else env.split_over(data_mesh(exp.algo.num_envs, exp.run.devices))
    return make_train(exp.algo, split)


# --------------------------------------------------------------------------- config.json


def to_json(exp: Experiment, **extra) -> dict:
    """What a run dir's config.json holds; "msr_jax_version" is the package's that wrote it
    (`from_json` ignores it: config.json files without it load as before)."""
    from msr_jax import __version__

    return {"version": CONFIG_VERSION, "msr_jax_version": __version__, "algo": exp.algo_name,
            "experiment": to_jsonable(exp), **to_jsonable(extra)}


def _dataclass_from(cls, data: dict):
    """`cls` from its JSON dict: nested dataclasses rebuilt, lists back to tuples."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field(s) {', '.join(sorted(unknown))}")
    kwargs = {}
    for k, v in data.items():
        hint = hints[k]
        if dataclasses.is_dataclass(hint) and isinstance(v, dict):
            v = _dataclass_from(hint, v)
        elif isinstance(v, list):
            v = tuple(v)
        kwargs[k] = v
    return cls(**kwargs)


def _algo_from(name: str, data: dict):
    return _dataclass_from(PPOConfig if name == "ppo" else SACConfig, data)


def from_json(data: dict) -> Experiment:
    """The Experiment of a config.json (any version written so far)."""
    if "version" not in data:  # version 1: train.py's flat flags beside the algorithm config
        args = data["args"]
        run_fields = {f.name for f in dataclasses.fields(RunConfig)}
        run = {k: v for k, v in args.items() if k in run_fields}
        return Experiment(task=args["task"], backend=args.get("backend", "auto"), preset=args.get("preset", "fast"),
                          shape="cpu", algo=_algo_from(args["algo"], data["algo_config"]), run=RunConfig(**run))
    if data["version"] != CONFIG_VERSION:
        raise ValueError(f"config version {data['version']} is newer than this msr-jax ({CONFIG_VERSION})")
    e = dict(data["experiment"])
    vvc = _dataclass_from(VVCSemantics, e["vvc"]) if "vvc" in e else VVCSemantics()  # runs before it: ours
    return Experiment(task=e["task"], backend=e["backend"], preset=e["preset"], shape=e.get("shape", "cpu"),
                      algo=_algo_from(data["algo"], e["algo"]), run=_dataclass_from(RunConfig, e["run"]), vvc=vvc)


def load(run_dir: str | Path, for_resume: bool = False) -> Experiment:
    """The Experiment a run dir was started with; ValueError in one line if there is
    none (`for_resume`: nor a checkpoint to continue from)."""
    if not str(run_dir).strip():
        raise ValueError("--resume: must name a run dir, got an empty path")
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise ValueError(f"--resume {run_dir}: no run there (missing {path})")
    if for_resume and not (Path(run_dir) / "checkpoints").is_dir():
        raise ValueError(f"--resume {run_dir}: the run has no checkpoints to continue from")
    try:
        return from_json(json.loads(path.read_text()))
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"--resume {run_dir}: unreadable config.json ({err})") from None
