"""`RunConfig`: how a run goes (seeds, run dir, evaluation, checkpoints, progress).

The runner's own settings: the loop reads them, and `msr_jax.experiment.Experiment`
nests them as `run` (config.json's "run"). They validate themselves, so a bad value
fails in one line before anything compiles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Any, Literal, Optional

import jax
import numpy as np
import tyro

from msr_jax.runner import logger

SEED_MAX = 2**31 - 2**20


def _positive(owner: str, **values) -> None:
    for name, v in values.items():
        if not v >= 1:
            raise ValueError(f"{owner}.{name}: must be >= 1, got {v}")


@dataclass(frozen=True)
class RunConfig:
    """How a run goes: seeds, where its results go, evaluation, checkpoints, progress."""

    seed: int = 0
    """Base seed; the run's seeds are keys split from it."""
    num_seeds: int = 1
    """Seeds trained together in one vmapped run (one compilation)."""
    run_dir: Optional[str] = None
    """Where results go (default: runs/<algo>-<task>[-msr]-<time>)."""
    overwrite: bool = False
    """Replace a run already in the run dir."""
    eval_episodes: int = 1000
    """Episodes (sampled goals) per seed for the final success rate and J(π) (vvc's default: 100)."""
    continuity_goals: int = 100
    """Achievable goals whose adjacent grids give D_KL, return gap and adjacent success (0: skip;
    vvc's default: 2, each 3 grids of 121 episodes in the simulator pool)."""
    continuity_grid: int = 11
    """Cells per side of each adjacent grid: the paper's 11 × 11 (odd, so that g itself is its centre);
    a smaller grid measures the same quantities coarser, in fewer episodes."""
    kl_direction: Literal["perturbed||clean", "clean||perturbed"] = "perturbed||clean"
    """The grid's D_KL: KL(π_{g+ε} ‖ π_g), the paper's notation, or KL(π_g ‖ π_{g+ε}), what the authors'
    evaluation code computes."""
    worst_case_steps: Optional[int] = None
    """Gradient steps of the search for each achievable goal's worst-case neighbour g + ε* (ε in
    ±δ per goal dimension, by the KL over the goal's states, gradients through the policy only;
    msr_jax.worst_case_goals), then one episode at g + ε*: kl_worst, return_gap_worst,
    worst_adjacent_success_rate (0: off; default by the shape: 20 on an accelerator, 0 on a CPU,
    docs/devices.md)."""
    worst_case_restarts: int = 4
    """Random starts of that search per goal."""
    return_attack: Literal["auto", "on", "off"] = "auto"
    """After the search, the return attack: ε by gradient of the episode's return through the
    simulator (msr_jax/eval/attack.py). auto: where jax.grad goes through the episode as simulated
    (point); on: also MJX's Panda, differentiated with its constraint solver at one Newton
    iteration (its while loop has no reverse-mode derivative; the ε found is scored with the task's
    own physics); off: the search alone. Refused where the physics runs on the host."""
    eval_batch: Optional[int] = None
    """Episodes per compiled rollout of the evaluation (default by the shape: 1024 on a CPU, 4096
    on an accelerator); the results do not depend on it."""
    eval_compile: Optional[Literal["with-chunk", "after-lower", "after-chunk"]] = None
    """When the final evaluation's programs compile: with-chunk, beside the training chunk's
    compilation (a CPU's cores do both at once); after-lower, once the chunk is lowered, beside its
    XLA compilation (the two tracings do not share the GIL); after-chunk, once the chunk has
    compiled, while the first chunks train (an accelerator trains while the host compiles, and the
    chunk's compilation no longer shares the host's cores). Default by the shape (docs/devices.md)."""
    eval_every: int = 0
    """Also evaluate (smaller) every this many chunks, into metrics.csv (0: only at the end)."""
    final_policy: Literal["last", "best"] = "last"
    """The policy the final evaluation scores and params.msgpack holds: the one training ended with,
    or per seed the one of the periodic evaluation with the highest success rate, ties to the later
    (the authors' best_model; needs --eval-every). Its own evaluation is on fresh episodes."""
    time_budget: Optional[float] = None
    """Minutes of training after which the run stops (after the chunk in flight), checkpoints and is
    evaluated; compilation before and the evaluation after come on top. --resume trains on."""
    checkpoint_every: int = 10
    """Save the whole train state every this many chunks (and at the end)."""
    keep_checkpoints: int = 3
    """Checkpoints kept (the newest)."""
    progress: bool = True
    """Show a progress bar on a terminal (else, and with --no-progress, one plain line per chunk)."""
    target_success: Optional[float] = None
    """Stop once the periodic evaluation's success rate (mean over seeds) reaches this (needs --eval-every)."""
    devices: Annotated[str, tyro.conf.arg(metavar="{all}|INT")] = "all"
    """Local devices the run uses ("all" or a count). Seeds are split over the most of them
    that divide --num-seeds evenly (independent: no communication, the same numbers); where
    that is one device, each seed's envs are split over the most that divide --algo.num-envs
    (data parallel: one program, gradients reduced over devices, equal up to float rounding)."""
    # the choices shown, checked in __post_init__ (one line, for reproduce too)
    log: Annotated[str, tyro.conf.arg(metavar="{" + ",".join(logger.LOGGERS) + "}")] = "tensorboard"
    """Scalars per chunk beside metrics.csv: tensorboard (event files in the run dir), wandb
    (offline unless WANDB_MODE says; the wandb extra) or none."""
    compile_cache: bool = True
    """Keep compiled programs in JAX's persistent cache (JAX_COMPILATION_CACHE_DIR, else
    ~/.cache/msr-jax/xla), so a second run of the same shapes starts in seconds."""

    def __post_init__(self):
        _positive("run", num_seeds=self.num_seeds, eval_episodes=self.eval_episodes,
                  checkpoint_every=self.checkpoint_every, keep_checkpoints=self.keep_checkpoints)
        _positive("run", worst_case_restarts=self.worst_case_restarts)
        if self.eval_batch is not None:
            _positive("run", eval_batch=self.eval_batch)
        if self.return_attack not in ("auto", "on", "off"):
            raise ValueError(f"--return-attack: must be auto, on or off, got {self.return_attack!r}")
        if self.return_attack == "on" and self.worst_case_steps == 0:
            raise ValueError("--return-attack on: starts from the worst-case search's ε* (needs --worst-case-steps "
                             "N > 0)")
        for name in ("continuity_goals", "eval_every", "seed", "worst_case_steps"):
            if getattr(self, name) is not None and getattr(self, name) < 0:
                raise ValueError(f"run.{name}: must be >= 0, got {getattr(self, name)}")
        if self.continuity_grid < 3 or self.continuity_grid % 2 == 0:
            raise ValueError(f"--continuity-grid: must be odd and >= 3 (g at the centre), got {self.continuity_grid}")
        logger.check(self.log)
        if self.run_dir is not None and not self.run_dir.strip():
            raise ValueError("--run-dir: must name a directory, got an empty path")
        if self.devices != "all" and not (self.devices.isdigit() and int(self.devices) >= 1):
            raise ValueError(f"--devices: must be 'all' or a count >= 1, got {self.devices!r}")
        if self.seed > SEED_MAX:  # the run's keys come from seed + up to ~1e6 (evaluation, chunks)
            raise ValueError(f"--seed: must be <= {SEED_MAX:,}, got {self.seed:,}")
        for name in ("num_seeds", "eval_episodes", "continuity_goals", "checkpoint_every", "keep_checkpoints"):
            if getattr(self, name) > 2**31 - 1:
                raise ValueError(f"run.{name}: must fit in int32, got {getattr(self, name):,}")
        if self.time_budget is not None and not (self.time_budget > 0 and math.isfinite(self.time_budget)):
            raise ValueError(f"--time-budget: must be > 0 minutes, got {self.time_budget}")
        if self.target_success is not None:
            if not 0.0 < self.target_success <= 1.0:
                raise ValueError(f"--target-success: must be in (0, 1], got {self.target_success}")
            if self.eval_every == 0:
                raise ValueError("--target-success: needs the periodic evaluation (--eval-every N)")
        if self.final_policy == "best" and self.eval_every == 0:
            raise ValueError("--final-policy best: needs the periodic evaluation (--eval-every N)")

    @property
    def time_budget_s(self) -> float | None:
        return None if self.time_budget is None else 60.0 * self.time_budget


@dataclass(frozen=True)
class Sweep:
    """What tells apart the runs one program trains on its seed axis (`msr_jax.plan` builds it).

    `msr_hp`: each run's traced MSR hyper-parameters (`msr_hparams` leaves with a leading run
    axis; None: the experiment's own). `seed_index`: the seed each run uses (default 0, 1, ...);
    runs sharing a seed start from the same key and are evaluated on the same goals, so they
    differ only by their hyper-parameters. `heatmap_seeds`: {run index: name} of the runs whose
    adjacent grids are drawn (default run 0, named after the run dir). `groups`: {name: run
    indices} of runs that are different things (a row and its MSR twin, a sweep's values): each
    gets its own metrics.csv, TensorBoard run and curves in `<run_dir>/<name>/`, and its own line
    in the summary."""

    msr_hp: Any = None
    seed_index: Optional[tuple] = None
    heatmap_seeds: Optional[dict] = None
    groups: Optional[dict] = None

    def keys(self, num_seeds: int):
        """`base -> [num_seeds] keys`: one per seed, or the keys of the seeds in `seed_index`."""
        if self.seed_index is None:
            return lambda base: jax.random.split(jax.random.PRNGKey(base), num_seeds)
        index = np.asarray(self.seed_index, np.int64)
        if index.shape != (num_seeds,) or (index < 0).any():
            raise ValueError(f"seed_index: needs {num_seeds} seeds >= 0, got {self.seed_index!r}")
        return lambda base: jax.random.split(jax.random.PRNGKey(base), int(index.max()) + 1)[index]
