"""An experiment: what to train and how to run it, parsed once and passed down whole.

`Experiment(task, backend, preset, algo, run)`: the task (a name of `envs.registry`),
its physics backend, the algorithm's config (`SACConfig` for GC-SAC and HER,
`PPOConfig` for GC-PPO; MSR nested as `algo.msr`) and the `RunConfig` (seeds,
run dir, evaluation, checkpoints; the runner's own, `msr_jax.runner.config`). Every dataclass validates itself, so a bad
value fails in one line before anything compiles. `Experiment.from_preset`
fills the algorithm's fields from `msr_jax.presets`; `build(exp) -> (agent, env)`.
`train.py` lets tyro parse an `Experiment` directly; `reproduce` builds them.

A run dir's `config.json` is `msr_jax.config_json.to_json(exp)`; `load` there reads it back.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Annotated, Literal, Union

import tyro

from envs.registry import TASKS, check_backend, task_info
from envs.vvc.env import FLYCRAFT, VVCSemantics
from msr_jax import presets
from msr_jax.agents.common import stack_msr_hparams
from msr_jax.agents.ppo import PPOConfig
from msr_jax.agents.sac import SACConfig
from msr_jax.msr import MSRConfig
from msr_jax.runner import devices
from msr_jax.runner.config import RunConfig  # the runner's own; also found here, as always
from msr_jax.runner.jsonable import to_jsonable

ALGOS = ("sac", "her", "ppo")
ALGO_NAMES = {"sac": "GC-SAC", "her": "HER", "ppo": "GC-PPO"}  # the paper's names


def paper_name(algo: str, msr: bool) -> str:
    """The paper's name of `algo` with or without MSR: GC-PPO, MSR-GC-PPO, HER, MSR-HER..."""
    return ("MSR-" if msr else "") + ALGO_NAMES[algo]


AlgoConfig = Union[SACConfig, PPOConfig]


@dataclass(frozen=True)
class Experiment:
    """What to train: the task, its physics, the algorithm (MSR nested) and the run."""

    # a registered task's name (any, not only these): the choices shown, the registry checks
    task: Annotated[str, tyro.conf.arg(metavar="{" + ",".join(TASKS) + "}",
                                       help="The task (docs/tasks.md).")] = "point"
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
    sweep: Annotated[tuple[MSRConfig, ...], tyro.conf.Suppress] = ()
    """Each run's own MSR config, one per seed-axis run, where the runs of one program differ (a sweep of
    ε', β or λ; a row beside its MSR twin, MSR off in one half): the record of what each run trained with.
    They share `algo.msr.static()`, and `algo.msr` is then the first with MSR on (`with_sweep`). Empty:
    every run trains with `algo.msr`."""

    def __post_init__(self):
        info = task_info(self.task)
        check_backend(self.task, self.backend)
        if self.run.return_attack == "on" and (info.host_pool or self.physics == "mujoco"):
            where = ("a JSBSim worker pool" if info.host_pool
                     else "C MuJoCo; --backend mjx has a differentiable form")
            raise ValueError(f"--return-attack on: {self.task}'s physics runs on the host ({where}), which jax.grad "
                             "cannot go through")
        if self.task != "vvc" and self.vvc != VVCSemantics():
            raise ValueError(f"--vvc.*: options of the vvc task, not of {self.task}")
        if self.sweep:
            _check_sweep(self.sweep, self.algo.msr, self.run.num_seeds)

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
        shape = devices.shape_for(shape, platform)
        info = task_info(task)
        cfg = presets.preset(algo, info.family, task, preset, msr, shape=shape)
        if run is None:
            run = RunConfig(eval_episodes=info.eval_size[0], continuity_goals=info.eval_size[1])
        run = shaped_run(run, shape)
        vvc = VVCSemantics()
        if task == "vvc" and preset == "paper":  # the authors' rules and their grid D_KL (docs/tasks.md)
            vvc, run = FLYCRAFT, dataclasses.replace(run, kl_direction="clean||perturbed")
        return cls(task=task, backend=backend, preset=preset, shape=shape, algo=cfg, run=run, vvc=vvc)

    @property
    def physics(self) -> str:
        """The backend the task is built with: --backend, or where that is auto the shape's
        (`runner.devices.DEVICE_DEFAULTS`) for the Panda tasks."""
        if self.backend != "auto" or task_info(self.task).family != "panda":
            return self.backend
        return devices.device_defaults(self.shape).panda_backend

    def with_algo(self, **changes) -> Experiment:
        return dataclasses.replace(self, algo=dataclasses.replace(self.algo, **changes))

    def with_num_envs(self, num_envs: int) -> Experiment:
        """On `num_envs` envs per seed (PPO keeps its minibatches per rollout)."""
        return dataclasses.replace(self, algo=self.algo.with_num_envs(num_envs))

    def with_msr(self, **changes) -> Experiment:
        return self.with_algo(msr=dataclasses.replace(self.algo.msr, **changes))

    def with_run(self, **changes) -> Experiment:
        return dataclasses.replace(self, run=dataclasses.replace(self.run, **changes))

    def with_sweep(self, sweep) -> Experiment:
        """One MSR config per run (`sweep`), on as many seed-axis runs; `algo.msr` becomes the
        first with MSR on (the program compiles MSR where any run has it)."""
        sweep = tuple(sweep)
        first = next((m for m in sweep if m.enabled), sweep[0])
        exp = dataclasses.replace(self, algo=dataclasses.replace(self.algo, msr=first), sweep=())
        return dataclasses.replace(exp, run=dataclasses.replace(self.run, num_seeds=len(sweep)), sweep=sweep)

    @property
    def msr_per_run(self) -> tuple[MSRConfig, ...]:
        """The MSR config each seed-axis run trains with."""
        return self.sweep or (self.algo.msr,) * self.run.num_seeds

    def msr_hparams(self, spec):
        """The traced MSR hyper-parameters of a sweep's runs for the run loop (`run(msr_hp=...)`),
        stacked on the run axis; None without a sweep (every run's are `algo.msr`'s)."""
        return stack_msr_hparams(self.sweep, spec) if self.sweep else None


def shaped_run(run: RunConfig, shape: str) -> RunConfig:
    """`run` with the fields it leaves to the machine (None) set to `shape`'s defaults."""
    defaults = devices.device_defaults(shape)
    fill = {name: getattr(defaults, name) for name in ("worst_case_steps", "eval_batch", "eval_compile")
            if getattr(run, name) is None}
    return dataclasses.replace(run, **fill) if fill else run


def _check_sweep(sweep, msr: MSRConfig, num_seeds: int) -> None:
    if len(sweep) != num_seeds:
        raise ValueError(f"sweep: needs one MSR config per run ({num_seeds}), got {len(sweep)}")
    if any(m.static() != msr.static() for m in sweep):
        raise ValueError("sweep: the runs of one program differ only in ε', β, λ and whether MSR is on")
    if msr != next((m for m in sweep if m.enabled), sweep[0]):
        raise ValueError("sweep: algo.msr must be the first run's with MSR on (Experiment.with_sweep)")


# What a resumed run may take from the command line (config.json then records it); any other
# change is refused. A larger --total-steps trains the run on (PPO's decaying learning rate, where
# on, is then stretched over the new total).
RESUMABLE = ("algo.total_steps", "run.progress", "run.time_budget", "run.compile_cache", "run.eval_episodes",
             "run.continuity_goals", "run.continuity_grid", "run.eval_every", "run.checkpoint_every",
             "run.keep_checkpoints", "run.target_success", "run.log", "run.devices", "run.kl_direction",
             "run.final_policy", "run.worst_case_steps", "run.worst_case_restarts", "run.return_attack",
             "run.eval_batch", "run.eval_compile")


def rounded_steps(exp: Experiment, num_chunks: int, steps_per_chunk: int) -> str:
    """Why `num_chunks` chunks of `steps_per_chunk` env steps train more than `exp` asked ('' where they don't)."""
    asked = exp.algo.total_steps
    if num_chunks * steps_per_chunk == asked:
        return ""
    unit = "rollouts" if isinstance(exp.algo, PPOConfig) else "vector steps"
    return (f"asked {asked:,}: {num_chunks} chunks of {steps_per_chunk:,}, a whole number of {unit} of "
            f"{exp.algo.num_envs} envs")


def describe(exp: Experiment, agent) -> str:
    """The run's header: what will train, with the steps that will actually run."""
    why = rounded_steps(exp, agent.num_chunks, agent.steps_per_chunk)
    return (f"{exp.name}: {agent.num_chunks * agent.steps_per_chunk:,} env steps per seed{f' ({why})' if why else ''}"
            f" × {exp.run.num_seeds} seed(s), preset {exp.preset} ({exp.shape} shape)")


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


def unread(exp: Experiment) -> tuple[tuple[str, str], ...]:
    """(field path or prefix, why) of what the command line may not set for `exp`: the fields it
    trains without reading (an option for one would change nothing), and `algo.her`, which --algo sets."""
    out = []
    if exp.algo_name != "ppo":
        out.append(("algo.her", "--algo picks GC-SAC (sac) or HER (her)"))
        if not exp.algo.her:
            out.append(("algo.her_ratio", "GC-SAC does not relabel (--algo her does)"))
    if not exp.algo.msr.enabled:
        out += [(f"algo.msr.{f.name}", "MSR is off (add --msr)") for f in dataclasses.fields(MSRConfig)
                if f.name != "enabled"]
    elif exp.algo.msr.sampler != "adversarial":
        out.append(("algo.msr.adversarial_steps", "the uniform sampler takes no steps (--algo.msr.sampler "
                                                  "adversarial does)"))
    if exp.task != "vvc":
        out.append(("vvc", f"options of the vvc task, not of {exp.task}"))
    return tuple(out)


def typed_fields(argv, exp: Experiment) -> set[str]:
    """The field paths of `exp` that `argv` gives an option for, whatever its value (`--algo.msr.beta
    0.1`, `--no-progress`; train.py's short forms `--msr`, `--total-steps`, `--num-envs` too)."""
    flags = {a.split("=", 1)[0].replace("_", "-") for a in argv if a.startswith("--")}
    short = {"--msr": "algo.msr.enabled", "--total-steps": "algo.total_steps", "--num-envs": "algo.num_envs"}
    typed = {path for flag, path in short.items() if flag in flags}
    for path in _leaves(to_jsonable(exp)):
        flag = _flag(path)
        head, dot, last = flag[2:].rpartition(".")
        if flag in flags or f"--{head}{dot}no-{last}" in flags:
            typed.add(path)
    return typed


def _leaves(tree, prefix: str = "") -> list[str]:
    if not isinstance(tree, dict):
        return [prefix[:-1]]
    return [p for k, v in tree.items() for p in _leaves(v, f"{prefix}{k}.")]


def refuse_unread(default: Experiment, given: Experiment, typed: set[str] = frozenset()) -> None:
    """One-line ValueError where `given` differs from `default` (the preset's), or `typed` names an
    option, in a field it does not read."""
    changed = set(_differences(to_jsonable(default), to_jsonable(given))) | set(typed)
    refused: dict[str, list[str]] = {}  # why -> the flags, in the order `unread` names them
    for path, why in unread(given):
        refused.setdefault(why, []).extend(_flag(d) for d in sorted(changed) if d == path or d.startswith(path + "."))
    for why, flags in refused.items():
        if flags:
            raise ValueError(f"{', '.join(flags)}: {why}")


def build(exp: Experiment):
    """(agent, env) of an experiment; nothing compiles yet."""
    from envs import make_env

    env = make_env(exp.task, backend=exp.physics, num_envs=exp.algo.num_envs, num_seeds=exp.run.num_seeds,
                   **exp.env_options())
    return make_agent(exp, env), env


def make_agent(exp: Experiment, env):
    """The agent of `exp` on `env`. A host-simulated env's calls are split over the devices the
    run lays its envs out on (`runner.devices.data_mesh`), each process simulating its own devices' envs."""
    from msr_jax.agents import make_train
    from msr_jax.runner.devices import data_mesh

    split = env.split_over(data_mesh(exp.algo.num_envs, exp.run.devices)) if env.host_pool else env
    return make_train(exp.algo, split)
