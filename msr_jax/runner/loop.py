"""The Python loop around jitted training chunks: it only does I/O.

Seeds are vmapped: `num_seeds` runs share every compiled function. After each
chunk the loop checks that losses and parameters are finite, writes one row of
`metrics.csv` (mean and std over seeds; a deterministic function of config and
seed), the same scalars to TensorBoard or W&B (`--log`), and one row of `timing.csv`
(wall clock), advances a progress bar, and every
`checkpoint_every` chunks saves the whole train state. Runs that are different things
trained in one program (a row and its MSR twin, a sweep's values) are `groups`: each gets
its own metrics.csv, TensorBoard run and curves in `<run_dir>/<group>/`. SIGINT/SIGTERM during
training finish the chunk in flight, save a checkpoint and exit (130 / 143); in
any other phase they stop it at once, and either way one line says what is left
(`msr_jax.runner.signals`); `resume=True` continues from the latest checkpoint.
At the end the deterministic policy of every seed is evaluated, and `summary.json`
and the final actor parameters are written.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import tempfile
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from msr_jax.agents.common import seed_map
from msr_jax.eval.evaluator import Evaluator
from msr_jax.eval.metrics import nan_mean_std
from msr_jax.runner import best, distributed, signals
from msr_jax.runner.config import RunConfig
from msr_jax.runner.devices import (
    TraceCounter,
    data_mesh,
    data_shardings,
    device_defaults,
    fewer_than_asked,
    machine_info,
    on_mesh,
    on_one_device,
    seed_mesh,
)
from msr_jax.runner.jsonable import to_jsonable
from msr_jax.runner.logger import Logger
from msr_jax.runner.progress import Reporter
from msr_jax.runner.rundir import CsvLog, RunDirError, RunDirLock, claim, open_run_dir, prepare_run_dir

__all__ = ["run", "train_loop", "RunDirError", "RunDirLock", "RunIOError", "TrainingDiverged", "open_run_dir",
           "prepare_run_dir", "nan_mean_std"]

# Chunk metrics shown in the progress bar and kept with seed spread in the CSV;
# they are NaN (not an error) in a chunk where no episode finished.
HEADLINE = ("return_mean", "success_rate")
PERIODIC = ("success_rate", "return_mean", "kl_adjacent", "adjacent_success_rate")
# Beside the checkpoints: the last checkpointed chunk's metrics per seed (summary.json's
# final_chunk_per_seed, the MSR KL of the last line, for a resume that trains no chunk).
LAST_CHUNK = "last_chunk.json"
# Speed figures a resume that trains no chunk keeps from the summary before it.
SPEED = ("steps_per_second", "steps_per_second_per_seed", "compile_time_s", "train_time_s")


class TrainingDiverged(RuntimeError):
    pass


class RunIOError(OSError):
    """Writing the run's files failed (a full disk, a read-only mount): one line, the path in it."""


class Compiling:
    """`jitted.lower(*abstract).compile()` in a background thread; `result()` waits for the
    executable (raising what the compilation raised), `seconds` is how long it took."""

    def __init__(self, jitted, *abstract):
        self.seconds, self._out, self._err = 0.0, None, None

        def work():
            t0 = time.perf_counter()
            try:
                self._out = jitted.lower(*abstract).compile()
            except BaseException as err:  # noqa: BLE001 - re-raised in the caller's thread
                self._err = err
            self.seconds = time.perf_counter() - t0

        self._thread = threading.Thread(target=work, name="chunk-compile", daemon=True)
        self._thread.start()

    def wait(self) -> None:
        self._thread.join()

    def result(self):
        self.wait()
        if self._err is not None:
            raise self._err
        return self._out


def _waited(fn, *args):
    """`fn(*args)` (a jitted call: its compilation included) in a thread, waited on: a signal
    interrupts the wait at once, where it would wait for a compilation in the main thread."""
    box = {}

    def work():
        try:
            box["out"] = fn(*args)
        except BaseException as err:  # noqa: BLE001 - re-raised in the caller's thread
            box["err"] = err

    thread = threading.Thread(target=work, name="init", daemon=True)
    thread.start()
    thread.join()
    if "err" in box:
        raise box["err"]
    return box["out"]


def _seed_stats(metrics: dict, runs=None) -> dict:
    """Mean over seeds (those in `runs`, default all) of every metric; the headline ones also get their std."""
    row = {}
    for k, v in metrics.items():
        row[k], std = nan_mean_std(v if runs is None else np.asarray(v)[runs])
        if k in HEADLINE:
            row[k + "_std"] = std
    return row


def check_groups(groups: dict | None, num_seeds: int) -> None:
    """One-line ValueError for groups that are not names of sub-dirs over runs of the seed axis."""
    for name, runs in (groups or {}).items():
        if not name or name.startswith(".") or "/" in name or name == "checkpoints":
            raise ValueError(f"groups: {name!r} cannot name a sub-dir of the run dir")
        if not runs or any(not 0 <= r < num_seeds for r in runs):
            raise ValueError(f"groups: {name!r} needs runs in 0 .. {num_seeds - 1}, got {list(runs)}")


@dataclasses.dataclass
class _Stream:
    """Where one group's chunk scalars go (the whole run's, with `runs` None)."""

    runs: list | None
    csv: CsvLog
    logger: Logger
    prefix: str = ""  # tags of a logger the groups share (W&B holds one run per process)

    def write(self, metrics: dict, ev: dict | None, periodic: bool, i: int) -> dict:
        row = _chunk_row(metrics, ev, periodic, i, self.runs)
        _io(self.csv.write, row)
        _io(self.logger.write, row, self.prefix)
        return row


def _streams(cfg: RunConfig, path: Path, start: int, groups: dict | None, log) -> list[_Stream]:
    """metrics.csv and a TensorBoard / W&B run in the run dir, or one of each per group under it."""
    if not groups:
        return [_Stream(None, CsvLog(path / "metrics.csv", start, log), Logger(cfg.log, path))]
    shared = Logger(cfg.log, path) if cfg.log == "wandb" else None
    out = []
    for name, runs in groups.items():
        (path / name).mkdir(parents=True, exist_ok=True)
        out.append(_Stream(list(runs), CsvLog(path / name / "metrics.csv", start, log),
                           shared or Logger(cfg.log, path / name), f"{name}/" if shared else ""))
    return out


def _close(streams: list[_Stream]) -> None:
    for stream in streams:
        stream.csv.close()
    for logger in {id(s.logger): s.logger for s in streams}.values():  # W&B's is shared by the groups
        logger.close()


def _chunk_row(metrics: dict, ev: dict | None, periodic: bool, i: int, runs=None) -> dict:
    """One metrics.csv row over the seeds in `runs`: the chunk's metrics and, with the periodic
    evaluation on, its eval_* columns (NaN where it was not due)."""
    row = {"chunk": i, **_seed_stats(metrics, runs)}
    if periodic:
        row.update({"eval_" + name: _seed_stats({name: ev[name]}, runs)[name]
                    if ev is not None and name in ev else float("nan") for name in PERIODIC})
    return row


def _run_keys(num_seeds: int, seed_index=None):
    """`base -> [num_seeds] keys`: one per seed, or the keys of the seeds in `seed_index`."""
    if seed_index is None:
        return lambda base: jax.random.split(jax.random.PRNGKey(base), num_seeds)
    index = np.asarray(seed_index, np.int64)
    if index.shape != (num_seeds,) or (index < 0).any():
        raise ValueError(f"seed_index: needs {num_seeds} seeds >= 0, got {seed_index!r}")
    return lambda base: jax.random.split(jax.random.PRNGKey(base), int(index.max()) + 1)[index]


@jax.jit
def _nonfinite(state, metrics):
    """Which losses and which parts of the train state hold a NaN/Inf."""

    def bad(tree):
        leaves = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
        return jnp.any(jnp.stack([~jnp.all(jnp.isfinite(x)) for x in leaves])) if leaves else jnp.bool_(False)

    out = {k: bad(v) for k, v in metrics.items() if k not in HEADLINE}
    out.update({f.name: bad(getattr(state, f.name)) for f in dataclasses.fields(state) if f.name != "stats"})
    return out


def heatmap_name(seed: int, multiplier: float, multipliers: int, seeds: tuple = (0,)) -> str:
    """heatmap[_s<seed>][_x<m>].png: the seed where several are drawn, the multiplier where a task has several."""
    return ("heatmap" + ("" if seeds == (0,) else f"_s{seed}") + ("" if multipliers == 1 else f"_x{multiplier:g}")
            + ".png")


def _plots(path: Path, grids, seeds: dict | None = None, spec=None, groups: dict | None = None) -> None:
    """Heatmaps of the adjacent grids of `seeds` ({run index: name}; default run 0, named
    after the run dir) and the training curves (each group's in its sub-dir); `spec` (the
    env's GoalSpec) names δ."""
    from msr_jax.eval import plots

    seeds = seeds or {0: path.name}
    dims = spec.grid_dims if spec is not None else (0, 1)
    delta = ("" if spec is None else
             f", δ = ({', '.join(f'{spec.distance_threshold[d]:g}' for d in dims)}) the success threshold")
    for m, g in (grids or {}).items():
        for seed, name in seeds.items():
            one = jax.tree.map(lambda x: np.asarray(x)[seed], g)  # noqa: B023 - called here, in this iteration
            if int(one["num_achievable"]) > 0:
                worst = one["worst_epsilon"][one["valid"]][:, list(dims)] if "worst_epsilon" in one else None
                plots.heatmaps(one, one["axes"], path / heatmap_name(seed, m, len(grids), tuple(seeds)), worst=worst,
                               title=f"{name} (run {seed}): goals g + ε, ε on an 11 × 11 grid of ±{m:g}·δ "
                                     f"in goal dims {dims[0]}, {dims[1]}{delta}; mean over achievable g",
                               dim_names=(f"ε[{dims[0]}]", f"ε[{dims[1]}]"))
    for where, title in ([(path / g, f"{path.name}: {g}") for g in groups] if groups else [(path, path.name)]):
        try:
            plots.training_curves(where / "metrics.csv", where / "curves.png", title=title)
        except ValueError:
            pass  # no plottable column yet


@dataclasses.dataclass
class Trained:
    """What the training loop hands to the evaluation and the summary."""

    state: object
    start: int  # chunk the loop started at (0, or where it resumed)
    done: int  # chunks completed
    last: dict | None = None  # the last chunk's metrics (per seed)
    out_of_time: bool = False
    reached_target: bool = False
    setup_time_s: float = 0.0  # from the run's start to the first chunk (init, restore, compile wait)
    train_time_s: float = 0.0
    compile_time_s: float = 0.0
    chunk_s: list = dataclasses.field(default_factory=list)  # the chunks trained in this process
    msr_active_max: object = 0.0  # per run, the largest hinge-active fraction of any chunk
    traces: int = 0  # compilations of the chunk
    best: best.Best | None = None  # --final-policy best: the best periodic evaluation's policy per seed
    best_dir: Path | None = None  # where it is kept (the run dir)


def _import_in_background(module: str) -> threading.Thread:
    """Import `module` in a thread (the caller joins it before use; an import error shows there)."""
    import importlib

    def work():
        try:
            importlib.import_module(module)
        except ImportError:
            pass  # the caller's own import raises it, in its thread

    thread = threading.Thread(target=work, name=f"import-{module}", daemon=True)
    thread.start()
    return thread


def run(agent, env, cfg: RunConfig, *, config: dict | None = None, resume: bool = False, msr_hp=None,
        seed_index=None, heatmap_seeds: dict | None = None, groups: dict | None = None,
        lock: RunDirLock | None = None, log=print, again: str | None = None) -> dict:
    """Train `cfg.num_seeds` vmapped seeds of `agent` (from `make_train`) on `env`, in
    `cfg.run_dir` (locked for the run; pass `lock` when the caller holds it), then
    evaluate them and write the summary; `config` is what config.json records.
    `resume` continues from the latest checkpoint there.

    For sweeps: `msr_hp` gives each of the `num_seeds` runs its own traced MSR
    hyper-parameters (`msr_hparams` leaves with a leading run axis), and
    `seed_index` the seed each run uses (default 0, 1, ...); runs sharing a
    seed start from the same key and are evaluated on the same goals, so they
    differ only by their hyper-parameters. `heatmap_seeds`: {run index: name} of the
    runs whose adjacent grids are drawn (default: run 0, named after the run dir).
    `groups`: {name: run indices} of runs that are different things (a row and its MSR
    twin, a sweep's values): each gets its own metrics.csv, TensorBoard run and
    curves.png in `<run_dir>/<name>/`, and its own line in the summary printed at the end.

    `cfg.time_budget`: stop after the first chunk that ends past that many minutes of
    training (compilation before it and the evaluation after it come on top),
    checkpoint, and evaluate as if the run had ended; a resume continues it. `again`: the
    command a stopped run is continued with, as its lines say it (default `python train.py
    --resume <run dir>`; reproduce's runs: the same reproduce command).
    """
    again = again or f"python train.py --resume {cfg.run_dir}"
    if cfg.run_dir is None:
        raise ValueError("run: needs cfg.run_dir")
    if not env.vmappable and cfg.num_seeds != 1:
        raise ValueError("num_seeds: a host-simulated env trains one seed per run")
    check_groups(groups, cfg.num_seeds)
    if not env.vmappable and jax.process_count() > 1 and agent.host_mesh is None:
        raise ValueError("several processes: a host-simulated env needs its simulators split over them; build the "
                         "agent with msr_jax.experiment.make_agent")
    log = log if distributed.is_main() else (lambda *_: None)
    with signals.handled():
        try:
            return _run(agent, env, cfg, config=config, resume=resume, msr_hp=msr_hp, seed_index=seed_index,
                        heatmap_seeds=heatmap_seeds, groups=groups, lock=lock, log=log, again=again)
        except KeyboardInterrupt as sig:  # ours (signals.Interrupted), or a plain one where another handler is
            name = getattr(sig, "signame", "SIGINT")
            note = getattr(sig, "note", None) or left_behind(Path(cfg.run_dir), signals.current_phase(), again)
            log(f"{name}: {note}")
            raise SystemExit(signals.EXIT_CODES.get(name, 130)) from None


def left_behind(path: Path, phase: str, again: str | None = None) -> str:
    """What an interruption in `phase` leaves in the run dir, and the command that goes on from it
    (`again`, default `python train.py --resume <path>`)."""
    resume = again or f"python train.py --resume {path}"
    if phase == "evaluating":
        return f"interrupted during the final evaluation; the trained state is saved: {resume} evaluates it"
    if phase == "writing results":
        return f"interrupted while writing the results; the trained state is saved: {resume} evaluates it again"
    if phase == "restoring":
        return f"stopped while restoring the checkpoint; {path} is as it was: {resume} continues"
    latest = newest_checkpoint(path)
    if latest is None:
        return (f"stopped while {phase}, before the first checkpoint: nothing trained is kept; the same command "
                f"starts over in {path} (or remove it)")
    return f"stopped while {phase}; the checkpoint of chunk {latest} is kept: {resume} continues"


def refuse_shorter(path: Path, agent, trained: int | None) -> None:
    """RunDirError if the run in `path` has trained more than `agent`'s chunks (`trained` of
    them): a resume cannot train backwards. The command line checks the newest checkpoint
    before compiling; the loop, the one it restored."""
    if trained is not None and trained > agent.num_chunks:
        raise RunDirError(f"--total-steps: the run in {path} has trained {trained * agent.steps_per_chunk:,} steps "
                          f"per seed already, more than the {agent.num_chunks * agent.steps_per_chunk:,} asked")


def newest_checkpoint(path: Path) -> int | None:
    """The newest complete (digest written) checkpoint's chunk in `path`, from its listing."""
    try:
        done = [int(p.name) for p in (path / "checkpoints").iterdir()
                if p.name.isdigit() and (p / "sha256.json").exists()]
    except OSError:
        return None
    return max(done, default=None)


def _run(agent, env, cfg: RunConfig, *, config, resume, msr_hp, seed_index, heatmap_seeds, groups, lock,
         log, again) -> dict:
    t_start = time.perf_counter()
    # Several processes: process 0 writes the run dir; the others write their own logs to a
    # scratch dir and only their shards of each checkpoint to the run dir.
    main = distributed.is_main()
    own = lock is None and main
    if own and not resume:
        claim(cfg.run_dir)  # before the lock file: a dir that is not ours is left as it was
    lock = RunDirLock(cfg.run_dir) if own else lock
    scratch = None if main else tempfile.mkdtemp(prefix="msr-jax-process-")
    try:
        if main:
            path = Path(cfg.run_dir) if resume else prepare_run_dir(cfg.run_dir, cfg.overwrite)
        distributed.barrier("run dir ready")
        path = path if main else Path(scratch)
        before = _previous_summary(path) if resume else {}
        if config is not None:
            _write(path / "config.json", json.dumps(to_jsonable(config), indent=2))
        run_keys = _run_keys(cfg.num_seeds, seed_index)
        final = Evaluator(env, agent.act, agent.policy_dist, num_episodes=cfg.eval_episodes,
                          num_goals=cfg.continuity_goals, multipliers=env.spec.grid_multipliers,
                          kl_direction=cfg.kl_direction, worst_steps=worst_case_steps(cfg),
                          worst_restarts=cfg.worst_case_restarts, batch=eval_batch(cfg),
                          return_attack=return_attack(cfg, env))
        plotting = _import_in_background("msr_jax.eval.plots")  # matplotlib's import, beside the compilation
        with Reporter(cfg.progress and main, log) as rep:
            try:
                trained = train_loop(agent, env, cfg, path, run_keys, final, msr_hp=msr_hp, resume=resume,
                                     rep=rep, t_start=t_start, checkpoints=Path(cfg.run_dir), groups=groups,
                                     again=again)
            finally:
                if not signals.received():  # after a signal, nothing waits on a compilation
                    final.wait()
                    plotting.join()
            signals.check()
            t_eval = time.perf_counter()
            params = on_one_device(agent.params_of(trained.state))
            if trained.best is not None:
                params = best.chosen(trained.best, params)
            results, grids = final_evaluation(agent, env, cfg, final, trained, params, run_keys, rep, path)
            summary = summarize(agent, cfg, trained, results, eval_time_s=time.perf_counter() - t_eval,
                                wall_time_s=time.perf_counter() - t_start, before=before)
            summary["eval_timings"] = dict(final.timings)
            summary["worst_case_steps"] = final.worst_steps
            summary["return_attack"] = final.gradient_env is not None
            summary["host_faults"] = env.fault_counts()  # each was said when it happened
            if groups:
                summary["groups"] = {name: list(runs) for name, runs in groups.items()}
            write_results(path, params, summary, grids, heatmap_seeds, env.spec, groups)
    finally:
        if own:
            lock.release()
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
    if summary["host_faults"]:
        from envs.hostpool import fault_line

        log(fault_line(summary["host_faults"]))
    log(_summary_line(summary, cfg, agent, path, trained, msr_hp, groups))
    return {"summary": summary, "state": trained.state}


def worst_case_steps(cfg: RunConfig) -> int:
    """--worst-case-steps, or where a config leaves it to the machine (None: a config.json
    written before the shape chose it) this machine's (`DEVICE_DEFAULTS`)."""
    return device_defaults().worst_case_steps if cfg.worst_case_steps is None else cfg.worst_case_steps


def eval_batch(cfg: RunConfig) -> int:
    """--eval-batch, or this machine's where the config leaves it (None)."""
    return device_defaults().eval_batch if cfg.eval_batch is None else cfg.eval_batch


def return_attack(cfg: RunConfig, env) -> bool:
    """Whether the final evaluation runs the return attack after the worst-case search: --return-attack
    on, or auto where jax.grad goes through the env's episodes as simulated."""
    return cfg.return_attack == "on" or (cfg.return_attack == "auto" and env.differentiable)


def _result_line(summary: dict, agent, trained: Trained, msr_hp, runs=None) -> str:
    """Success, J and (where MSR acts) its strength, over the seeds in `runs` (default all)."""
    per_seed, last = summary["per_seed"], summary.get("final_chunk_per_seed", {})

    def stat(v):
        return nan_mean_std(v if runs is None else np.asarray(v, np.float64)[runs])

    (succ, succ_sd), (ret, ret_sd) = stat(per_seed["success_rate"]), stat(per_seed["return_mean"])
    line = f"success {succ:.3f} ± {succ_sd:.3f}  J {ret:.2f} ± {ret_sd:.2f}"
    strength = None if msr_hp is None else np.asarray(msr_hp["strength"])
    if not agent.msr or (strength is not None and not (strength if runs is None else strength[runs]).any()):
        return line  # no run here adds L_MSR (λ = 0: the MSR-off half of a twin)
    if runs is None:
        ever = summary["msr_ever_active"]
    else:  # this process's chunks only: a resumed group's earlier sessions are not known per group
        active = np.broadcast_to(np.asarray(trained.msr_active_max), (len(per_seed["success_rate"]),))
        ever = bool(active[runs].max() > 0)
    unknown = [np.nan] * len(per_seed["success_rate"])  # no chunk's metrics recorded (a run dir of before)
    kl, hinge = stat(last.get("msr_kl", unknown))[0], stat(last.get("msr_active", unknown))[0]
    return (line + f"  MSR KL {kl:.3g}, hinge active {100 * hinge:.1f} %"
            + ("" if ever else " (never active: KL stayed below β; MSR changed nothing)"))


def _summary_line(summary: dict, cfg: RunConfig, agent, path: Path, trained: Trained, msr_hp=None,
                  groups: dict | None = None) -> str:
    """What this process did: each group's results, the steps it trained (a resume's apart from
    the run's), or that it only evaluated; its own times."""
    if groups:
        lines = [f"{name} ({len(runs)} seed{'s' if len(runs) != 1 else ''}): "
                 + _result_line(summary, agent, trained, msr_hp, list(runs)) for name, runs in groups.items()]
        sizes = {len(r) for r in groups.values()}
        seeds = (f"{sizes.pop()} seed(s) for each of {', '.join(groups)}" if len(sizes) == 1 else
                 ", ".join(f"{len(r)} seed(s) for {name}" for name, r in groups.items()))
    else:
        lines, seeds = [_result_line(summary, agent, trained, msr_hp)], f"{cfg.num_seeds} seed(s)"
    here = summary["steps_this_process"]
    times = (f"(compile {summary['compile_time_s']:.0f} s, training {summary['train_time_s']:.0f} s, evaluation "
             f"{summary['eval_time_s']:.0f} s)")
    if here == 0:
        work = (f"evaluated the policy trained before ({summary['steps']:,} steps per seed × {seeds}) in "
                f"{summary['wall_time_s']:.0f} s (evaluation {summary['eval_time_s']:.0f} s)")
    else:
        start = summary["resumed_at_chunk"] * agent.steps_per_chunk
        resumed = f" from {start:,} (now {summary['steps']:,})" if start else ""
        work = (f"{here:,} steps per seed{resumed} × {seeds} in {summary['wall_time_s']:.0f} s {times}; "
                f"{summary['steps_per_second']:,.0f} env steps/s over all seeds")
    if summary.get("final_policy") == "best":
        work += "\n" + _best_line(summary["best_chunk_per_seed"])
    return "\n".join(lines) + f"\n{work}\nresults in {path}/"


def _best_line(chunks: list) -> str:
    """Which policy --final-policy best scored, per seed (None: no periodic evaluation recorded one)."""
    if all(c is None for c in chunks):
        return "scored the last policy: no best policy is recorded (no periodic evaluation kept one)"
    line = ("scored the policy of the best periodic evaluation, per seed after chunk "
            + ", ".join("-" if c is None else str(c) for c in chunks))
    none = [str(i) for i, c in enumerate(chunks) if c is None]
    return line + (f"; the last policy of seed(s) {', '.join(none)}, for which none is recorded" if none else "")


def _programs(agent, env, cfg: RunConfig, rep: Reporter, init_args):
    """(init, the chunk's TraceCounter, its jit, the train state's shapes): the seeds laid out
    over a mesh of devices, or one seed's envs split over them (data parallel), or one device."""
    mesh = seed_mesh(cfg.num_seeds, cfg.devices if env.vmappable else "1")
    # A host-simulated env's calls are split where the agent was built (`msr_jax.experiment.make_agent`).
    data = None if mesh is not None or agent.env_axes is None else (
        data_mesh(agent.num_envs, cfg.devices) if env.vmappable else agent.host_mesh)
    used = mesh.size if mesh is not None else data.size if data is not None else 1
    note = fewer_than_asked(cfg.devices, used, cfg.num_seeds, agent.num_envs)
    if note is not None:
        rep.line(note)
    chunk_fn = TraceCounter(on_mesh(seed_map(agent.train_chunk, env.vmappable), mesh))
    init_fn = on_mesh(seed_map(agent.init, env.vmappable), mesh)
    rep.phase("compiling", info="the training chunk and the evaluation, beside the init")
    abstract = jax.eval_shape(init_fn, *init_args)
    if data is None:
        init, chunk_jit = jax.jit(init_fn), jax.jit(chunk_fn, donate_argnums=0)
    else:
        from jax.sharding import NamedSharding, PartitionSpec

        rep.line(f"data parallel: each seed's {agent.num_envs} envs split over {data.size} devices")
        shard = data_shardings(agent, abstract, data)
        init = jax.jit(init_fn, out_shardings=shard)
        chunk_jit = jax.jit(chunk_fn, donate_argnums=0, in_shardings=(shard,),
                            out_shardings=(shard, NamedSharding(data, PartitionSpec())))
    return init, chunk_fn, chunk_jit, abstract


def train_loop(agent, env, cfg: RunConfig, path: Path, run_keys, final: Evaluator, *, msr_hp=None,
               resume=False, rep: Reporter | None = None, t_start: float | None = None,
               checkpoints: Path | None = None, groups: dict | None = None, again: str | None = None) -> Trained:
    """The chunks, each followed by the finiteness check, the CSV rows, the progress, a
    checkpoint when due, and the signal, time-budget and target checks. The chunk and
    `final` compile in background threads from the start, beside the init (XLA compiles
    on the host's cores while the main thread initialises)."""
    rep = rep or Reporter(False)
    t_start = time.perf_counter() if t_start is None else t_start
    keys = run_keys(cfg.seed)
    init_args = (keys,) if msr_hp is None else (keys, msr_hp)
    init, chunk_fn, chunk_jit, abstract = _programs(agent, env, cfg, rep, init_args)
    chunk = Compiling(chunk_jit, abstract)
    final.compile_in_background(agent.params_of(abstract))
    try:
        signals.phase("compiling")  # as `_programs` showed: the init runs beside the compilation
        state = _waited(init, *init_args)
        signals.check()
        state, start, ckpt = _initial_state(agent, env, cfg, checkpoints or path, state, resume, rep.line)
    except BaseException:
        if not signals.received():
            chunk.wait()  # a process must not exit inside a compilation (a signal's exit is os._exit)
        raise
    # Periodic evaluation (the paper's D_KL and J curves): small, so training stays fast.
    periodic = final.resized(min(cfg.eval_episodes, 100), min(cfg.continuity_goals, 20)) if cfg.eval_every else None
    timing, streams = CsvLog(path / "timing.csv", start, rep.line), _streams(cfg, path, start, groups, rep.line)
    out = Trained(state, start, start)
    if resume:  # the restored chunk's metrics, for a resume that trains no chunk
        out.last, out.msr_active_max = _last_chunk(checkpoints or path, start)
    if cfg.final_policy == "best":
        out.best_dir = checkpoints or path
        out.best = _kept_best(agent, cfg, out.best_dir, state, start, resume, rep.line)
    try:
        signals.phase("compiling", hook=False)  # again after a restore: the wait on the chunk's compilation
        compiled = chunk.result()
        signals.check()
        out.compile_time_s = chunk.seconds
        t_train = time.perf_counter()
        out.setup_time_s = t_train - t_start
        with signals.deferred():  # a signal lets the chunk in flight finish, then checkpoints
            signals.phase("training")
            _announce(agent, cfg, rep, start)
            if start < agent.num_chunks:  # compilation ends here: the first chunk is training, shown as such
                total = agent.num_chunks * agent.steps_per_chunk
                rep.phase("training", total=total, info=f"{agent.num_chunks - start} chunk(s) to go")
                rep.step(start * agent.steps_per_chunk, total)
            for i in range(start, agent.num_chunks):
                t0 = time.perf_counter()
                out.state, metrics = compiled(out.state)
                metrics = _checked(out.state, metrics, i, ckpt)
                dt = time.perf_counter() - t0
                row = _log_chunk(agent, cfg, out, timing, streams, periodic, run_keys, i, metrics, dt, t_start)
                eta = (agent.num_chunks - i - 1) * float(np.mean(out.chunk_s))
                rep.chunk(i, agent.num_chunks, (i + 1) * agent.steps_per_chunk,
                          agent.num_chunks * agent.steps_per_chunk, row["rate"], row["return_mean"],
                          row["success_rate"], eta)
                if _stop_after_chunk(agent, cfg, out, row, ckpt, time.perf_counter() - t_train,
                                     again or f"python train.py --resume {path}", rep):
                    break
        out.train_time_s = float(np.sum(out.chunk_s))
    finally:
        if not signals.received():
            chunk.wait()
        timing.close()
        _close(streams)
        ckpt.close()
    out.traces = chunk_fn.traces
    return out


def _last_chunk(run_dir: Path, chunk: int) -> tuple[dict | None, object]:
    """(the per-seed metrics of chunk `chunk`, each run's largest hinge-active fraction up to it), as
    its checkpoint recorded them (`LAST_CHUNK`); (None, 0.0) where the record is of another chunk
    (a crash between the two writes), absent or unreadable."""
    try:
        record = json.loads((run_dir / LAST_CHUNK).read_text())
        if record.get("chunk") != chunk or not isinstance(record.get("metrics"), dict):
            return None, 0.0
        metrics = {k: np.array(v, np.float32) for k, v in record["metrics"].items()}  # None: NaN
        return metrics, np.array(record.get("msr_active_max", 0.0), np.float64)
    except (OSError, ValueError, TypeError, AttributeError):
        return None, 0.0


def _announce(agent, cfg: RunConfig, rep: Reporter, start: int) -> None:
    if start >= agent.num_chunks:
        rep.line(f"all {agent.num_chunks} chunks were trained before: evaluating")
    elif cfg.time_budget is not None:
        rep.line(f"time budget: {cfg.time_budget:g} min of training; the run stops after the chunk that passes it, "
                 "then evaluates (compilation before and the evaluation after come on top)")


def _initial_state(agent, env, cfg: RunConfig, path: Path, state, resume: bool, log):
    """(the state to start from, its chunk, the checkpointer): `state`, or the latest checkpoint."""
    from msr_jax.runner.checkpoint import Checkpointer  # orbax is heavy: load it only to train

    with signals.deferred():  # orbax's calls are never cut in the middle
        ckpt = Checkpointer(path, cfg.keep_checkpoints)
    signals.check()
    if not resume:
        return state, 0, ckpt
    if ckpt.latest() is None:  # stopped before its first checkpoint was complete: nothing to continue from
        log(f"no checkpoint in {ckpt.directory} yet (the run stopped before its first was complete): training "
            "from the start")
        return state, 0, ckpt
    signals.phase("restoring")
    with signals.deferred():
        state, start = ckpt.restore(state)
    signals.check()
    for skipped in ckpt.skipped:
        log(skipped)
    refuse_shorter(path, agent, start)
    log(f"resumed {path} at chunk {start}/{agent.num_chunks}"
        + ("" if env.vmappable else "; episodes restart (host simulator state is not checkpointed)"))
    return state, start, ckpt


def _log_chunk(agent, cfg: RunConfig, out: Trained, timing: CsvLog, streams: list[_Stream], periodic, run_keys,
               i: int, metrics, dt: float, t_start: float) -> dict:
    """Record chunk i: its rate, the periodic evaluation where due, one row of each metrics.csv
    (the run's, or each group's) and one of timing.csv; returns the row over all seeds (with their rate)."""
    rate = agent.steps_per_chunk * cfg.num_seeds / dt
    out.chunk_s.append(dt)
    out.msr_active_max = np.maximum(out.msr_active_max, np.asarray(metrics.get("msr_active", 0.0), np.float64))
    t_eval = time.perf_counter()
    due = periodic is not None and ((i + 1) % cfg.eval_every == 0 or i + 1 == agent.num_chunks)
    ev = _periodic_eval(periodic, agent, out, run_keys(cfg.seed + 20_000 + i), i + 1) if due else None
    eval_s = time.perf_counter() - t_eval
    for stream in streams:
        stream.write(metrics, ev, periodic is not None, i)
    row = _chunk_row(metrics, ev, periodic is not None, i)
    _io(timing.write, {"chunk": i, "wall_time_s": time.perf_counter() - t_start, "chunk_s": dt, "eval_s": eval_s,
                        "steps_per_second": rate})
    out.last, out.done = metrics, i + 1
    return {**row, "rate": rate}


def _stop_after_chunk(agent, cfg: RunConfig, out: Trained, row: dict, ckpt, trained_s: float, again: str,
                      rep: Reporter) -> bool:
    """Checkpoint when due; True to stop (time budget or target reached); `signals.Interrupted` on a signal."""
    out.out_of_time = (cfg.time_budget_s is not None and out.done < agent.num_chunks
                       and trained_s >= cfg.time_budget_s)
    out.reached_target = (cfg.target_success is not None and out.done < agent.num_chunks
                          and row.get("eval_success_rate", float("nan")) >= cfg.target_success)
    # Several processes stop together: on a signal to any, at the first one out of time.
    signalled, out.out_of_time, out.reached_target = distributed.agree(signals.received() is not None,
                                                                       out.out_of_time, out.reached_target)
    if (out.done % cfg.checkpoint_every == 0 or out.done == agent.num_chunks or signalled or out.out_of_time
            or out.reached_target):
        _io(ckpt.save, out.done, out.state, what=f"checkpoint {out.done} in {ckpt.directory}")
        if distributed.is_main():  # the chunk's metrics, for a resume that only evaluates this checkpoint
            lists = {k: np.asarray(v).tolist() for k, v in out.last.items()}
            _write(ckpt.directory.parent / LAST_CHUNK, json.dumps(to_jsonable(
                {"chunk": out.done, "metrics": lists, "msr_active_max": np.asarray(out.msr_active_max).tolist()})))
    if signalled:
        raise signals.Interrupted(signals.received() or "SIGTERM",
                                  f"checkpoint saved at chunk {out.done}/{agent.num_chunks}"
                                  + ("" if signals.received() else " (another process was signalled)")
                                  + f"; continue with: {again}")
    if out.out_of_time:
        rep.line(f"time budget of {cfg.time_budget:g} min of training reached after chunk "
                 f"{out.done}/{agent.num_chunks} ({trained_s:.0f} s); evaluating now "
                 f"({again} trains on)")
    if out.reached_target:
        rep.line(f"success {row['eval_success_rate']:.3f} >= {cfg.target_success} after chunk "
                 f"{out.done}/{agent.num_chunks}; evaluating now")
    return out.out_of_time or out.reached_target


def _io(fn, *args, what: str | None = None):
    """`fn(*args)`, a failure to write turned into one line (RunIOError) with the path."""
    try:
        return fn(*args)
    except OSError as err:
        raise RunIOError(f"{what or err.filename or 'a run file'}: {err.strerror or err}") from None
    except Exception as err:  # orbax wraps the OSError of a full or read-only disk in its own errors
        cause = err
        while cause is not None and not isinstance(cause, OSError):
            cause = cause.__cause__ or cause.__context__
        code = re.search(r"os_error_code='(\d+)'", str(err))  # tensorstore's report of the OSError
        if cause is None and code is None and "No space left" not in str(err) and "Read-only" not in str(err):
            raise
        reason = (cause.strerror if cause is not None and cause.strerror else
                  os.strerror(int(code[1])) if code else str(err).splitlines()[0][:200])
        raise RunIOError(f"{what or 'a run file'} could not be written: {reason}") from None


def _write(path: Path, data: str | bytes) -> None:
    """Write `path` through a temporary file renamed over it: a full disk leaves the file as it
    was (or absent), never cut short or empty, and the error names it."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise RunIOError(f"{path} could not be written: {err.strerror or err}") from None


def _checked(state, metrics, i: int, ckpt) -> dict:
    """The chunk's metrics on the host; TrainingDiverged if a loss or the state is not finite."""
    bad = [k for k, v in jax.device_get(distributed.gathered(_nonfinite(state, metrics))).items() if v]
    if bad:
        last = ckpt.latest_verified()
        raise TrainingDiverged(
            f"chunk {i}: non-finite {', '.join(bad)}; stopped. Last good checkpoint: "
            + (f"chunk {last} in {ckpt.directory}" if last is not None else "none yet")
        )
    return jax.device_get(distributed.gathered(metrics))


def _periodic_eval(periodic: Evaluator, agent, out: Trained, keys, done: int) -> dict:
    """The periodic evaluation's results per seed (metrics.csv's eval_* columns), after `done`
    chunks; under --final-policy best, the policies that beat their seed's best are kept."""
    params = on_one_device(agent.params_of(out.state))
    ev = jax.device_get(periodic(params, keys)[0])
    if out.best is not None:
        kept = best.update(out.best, params, ev["success_rate"], done)
        if kept is not out.best and distributed.is_main():
            _write(out.best_dir / best.FILE, best.to_bytes(kept))
        out.best = kept
    return ev


def _kept_best(agent, cfg: RunConfig, run_dir: Path, state, start: int, resume: bool, log) -> best.Best:
    """The best policies kept so far: none for a new run; a resumed run's from its run dir."""
    kept, file = best.empty(cfg.num_seeds), run_dir / best.FILE
    if not resume or not file.exists():
        return kept
    then = ("chosen from the periodic evaluations to come" if start < agent.num_chunks else
            "none is recorded, so the final evaluation scores the last policy")
    try:
        kept, dropped = best.from_bytes(file.read_bytes(), on_one_device(agent.params_of(state)), start)
    except (OSError, ValueError, KeyError) as err:
        log(f"{file.name} could not be read ({err}): the best policy is {then}")
        return kept
    if dropped:
        log(f"seed(s) {dropped}: their best policy came after chunk {start}, which is trained again; "
            "chosen anew from the evaluations to come")
    return kept


def final_evaluation(agent, env, cfg: RunConfig, final: Evaluator, trained: Trained, params, run_keys,
                     rep: Reporter, path: Path):
    """(results per seed, the adjacent grids) of the deterministic policies `params`, its size and an
    estimate of its time shown first; Ctrl-C stops it in one line (the state is saved)."""
    T = env.max_episode_steps
    per_goal = 1 + (121 + (final.worst_steps > 0) * (1 + (final.gradient_env is not None))) * len(
        env.spec.grid_multipliers)
    episodes = cfg.eval_episodes + cfg.continuity_goals * per_goal
    # Host simulators bound training and evaluation alike, so the training rate predicts the
    # evaluation's time there; a JAX env evaluates far faster than it trains (no gradients).
    rate = (agent.steps_per_chunk * cfg.num_seeds / np.mean(trained.chunk_s)
            if trained.chunk_s and not env.vmappable else None)
    est = "" if rate is None else f", about {episodes * T * cfg.num_seeds / rate / 60:.0f} min at the training rate"
    rep.phase("evaluating", info=f"{cfg.eval_episodes:,} episodes and {cfg.continuity_goals} achievable goals' "
                                 f"grids (up to {episodes:,} episodes of {T} steps per seed{est})")
    final.on_call = rep.step
    signals.phase("evaluating")
    results, grids = jax.device_get(final(params, run_keys(cfg.seed + 10_000)))
    signals.check()
    rep.phase("writing results")
    signals.phase("writing results")
    return results, grids


def _previous_summary(path: Path) -> dict:
    try:
        return json.loads((path / "summary.json").read_text())
    except (OSError, ValueError):
        return {}


def summarize(agent, cfg: RunConfig, trained: Trained, results: dict, *, eval_time_s: float,
              wall_time_s: float, before: dict | None = None) -> dict:
    """summary.json: every evaluation metric as mean and std over seeds (NaN-aware), the
    values per seed, what the run cost, and how strongly MSR acted."""
    summary = {}
    for k, v in results.items():
        mean, std = nan_mean_std(v)
        summary[k] = mean
        summary["return_std" if k == "return_mean" else f"{k}_std"] = std
    total = agent.num_chunks * agent.steps_per_chunk
    trained_steps = len(trained.chunk_s) * agent.steps_per_chunk * cfg.num_seeds
    last = trained.last or {}
    summary.update({
        "per_seed": {k: np.asarray(v).tolist() for k, v in results.items()},
        # The last chunk's training metrics of each seed (a sweep's runs are told apart here).
        **({"final_chunk_per_seed": {k: np.asarray(v).tolist() for k, v in last.items()}} if last else {}),
        "train_msr_kl": nan_mean_std(last.get("msr_kl", np.nan))[0],
        "train_msr_active": nan_mean_std(last.get("msr_active", np.nan))[0],
        "msr_ever_active": bool(np.max(trained.msr_active_max) > 0) or bool(before and before.get("msr_ever_active")),
        "eval_time_s": eval_time_s,
        "eval_episodes": cfg.eval_episodes,
        "num_seeds": cfg.num_seeds,
        "steps": int(trained.done * agent.steps_per_chunk),  # per seed
        "steps_this_process": int(len(trained.chunk_s) * agent.steps_per_chunk),  # per seed, trained here
        "planned_steps": int(total),
        "steps_per_chunk": int(agent.steps_per_chunk),
        "stopped_by_time_budget": trained.out_of_time,
        "stopped_at_target_success": trained.reached_target,
        "resumed_at_chunk": trained.start,
        "wall_time_s": wall_time_s,
        "setup_time_s": trained.setup_time_s,
        "train_time_s": trained.train_time_s,
        "compile_time_s": trained.compile_time_s,
        # Env steps over all seeds per second of the chunks trained in this process (compilation apart).
        "steps_per_second": trained_steps / trained.train_time_s if trained.chunk_s else float("nan"),
        "steps_per_second_per_seed": (trained_steps / cfg.num_seeds / trained.train_time_s if trained.chunk_s
                                      else float("nan")),
        "chunk_traces": trained.traces,
        "final_policy": "last" if trained.best is None else "best",
        # --final-policy best: per seed, the chunk whose policy was scored (None: the last, never evaluated)
        **({} if trained.best is None else {
            "best_chunk_per_seed": [int(c) if c >= 0 else None for c in trained.best.chunk],
            "best_periodic_success_per_seed": [float(v) if c >= 0 else None
                                               for v, c in zip(trained.best.success, trained.best.chunk)]}),
        "machine": machine_info(),
    })
    if not trained.chunk_s and before:  # a resume that only evaluated keeps the run's speed
        summary.update({k: before[k] for k in SPEED if before.get(k) is not None})
    return summary


def write_results(path: Path, params, summary: dict, grids, heatmap_seeds: dict | None = None,
                  spec=None, groups: dict | None = None) -> None:
    """summary.json, the final actor parameters, the heatmaps and the training curves (each group's)."""
    _write(path / "params.msgpack", serialization.to_bytes(jax.device_get(params)))
    _io(_plots, path, grids, heatmap_seeds, spec, groups, what=f"the plots in {path}")
    _write(path / "summary.json", json.dumps(to_jsonable(summary), indent=2))  # last: the run is complete
