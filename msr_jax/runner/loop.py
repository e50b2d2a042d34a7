"""The Python loop around jitted training chunks: `state, metrics = chunk(state)`; check; record;
save when due; stop when asked. Then the final evaluation and the summary.

Seeds are vmapped: `num_seeds` runs share every compiled function. What the loop calls lives
in the rooms that own it: compilation threads (`background`), metrics.csv and TensorBoard
(`logger`), the run dir's files (`rundir`), checkpoints and restoring (`checkpoint`), the
final evaluation (`evaluation`), summary.json and the plots (`summary`). docs/reliability.md
says what a signal, a full disk or a crash leaves behind.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from msr_jax.eval.evaluator import Evaluator
from msr_jax.runner import best, distributed, progress, rundir, signals
from msr_jax.runner.background import Compiling, call_waited, import_in_background
from msr_jax.runner.config import RunConfig, Sweep
from msr_jax.runner.devices import on_one_device, programs
from msr_jax.runner.evaluation import eval_compile, final_evaluation, final_evaluator
from msr_jax.runner.jsonable import to_jsonable
from msr_jax.runner.logger import HEADLINE, check_groups, chunk_row, close_streams, open_streams
from msr_jax.runner.progress import Reporter
from msr_jax.runner.summary import Trained, summarize, summary_line, write_results

__all__ = ["run", "train_loop", "Chunks", "TrainingDiverged"]


class TrainingDiverged(RuntimeError):
    pass


@dataclasses.dataclass(frozen=True)
class Chunks:
    """Where and how this process trains its chunks."""

    checkpoints: Path  # the run dir, where every process writes its shards
    resume: bool
    again: str  # the command that continues the run
    t_start: float  # when the run started (perf_counter)
    path: Path | None = None  # the run dir (a scratch dir on processes > 0), once prepared


def run(agent, env, cfg: RunConfig, *, config: dict | None = None, resume: bool = False, sweep: Sweep | None = None,
        lock: rundir.RunDirLock | None = None, again: str | None = None) -> dict:
    """Train `cfg.num_seeds` vmapped seeds of `agent` (from `make_train`) on `env` in `cfg.run_dir`
    (locked for the run; pass `lock` when the caller holds it), evaluate them and write the summary;
    `config` is what config.json records, `sweep` what tells the seed axis's runs apart. `resume`
    continues from the latest checkpoint; `cfg.time_budget` stops after the first chunk past it,
    then evaluates. `again`: the command a stopped run continues with (default `python train.py
    --resume <run dir>`)."""
    again = again or f"python train.py --resume {cfg.run_dir}"
    sweep = sweep or Sweep()
    if cfg.run_dir is None:
        raise ValueError("run: needs cfg.run_dir")
    if env.num_seeds not in (None, cfg.num_seeds):
        raise ValueError(f"num_seeds: the env's host pool is built for {env.num_seeds} seed(s), the run trains "
                         f"{cfg.num_seeds}")
    check_groups(sweep.groups, cfg.num_seeds)
    if env.host_pool and jax.process_count() > 1 and agent.host_mesh is None:
        raise ValueError("several processes: a host-simulated env needs its simulators split over them; build the "
                         "agent with msr_jax.experiment.make_agent")
    log = print if distributed.is_main() else (lambda *_: None)
    with signals.handled():
        try:
            at = Chunks(Path(cfg.run_dir), resume, again, time.perf_counter())
            return _run(agent, env, cfg, config, sweep, lock, log, at)
        except KeyboardInterrupt as sig:  # ours (signals.Interrupted), or a plain one where another handler is
            name = getattr(sig, "signame", "SIGINT")
            note = getattr(sig, "note", None) or rundir.left_behind(Path(cfg.run_dir), signals.current_phase(), again)
            log(f"{name}: {note}")
            raise SystemExit(signals.EXIT_CODES.get(name, 130)) from None


def _run(agent, env, cfg: RunConfig, config, sweep: Sweep, lock, log, at: Chunks) -> dict:
    resume = at.resume
    # Several processes: process 0 writes the run dir; the others write their own logs to a
    # scratch dir and only their shards of each checkpoint to the run dir.
    main = distributed.is_main()
    own = lock is None and main
    if own and not resume:
        rundir.claim(cfg.run_dir)  # before the lock file: a dir that is not ours is left as it was
    lock = rundir.RunDirLock(cfg.run_dir) if own else lock
    scratch = None if main else tempfile.mkdtemp(prefix="msr-jax-process-")
    try:
        if main:
            path = Path(cfg.run_dir) if resume else rundir.prepare_run_dir(cfg.run_dir, cfg.overwrite)
        distributed.barrier("run dir ready")
        path = path if main else Path(scratch)
        at = dataclasses.replace(at, path=path)
        before = rundir.previous_summary(path) if resume else {}
        if config is not None:
            rundir.write_atomic(path / "config.json", json.dumps(to_jsonable(config), indent=2))
        keys = sweep.keys(cfg.num_seeds)
        final = final_evaluator(agent, env, cfg)
        plotting = import_in_background("msr_jax.eval.plots")  # matplotlib's import, beside the compilation
        with Reporter(cfg.progress and main, log) as rep:
            try:
                trained = train_loop(agent, env, cfg, final, keys, sweep, at, rep)
            finally:
                t_eval = time.perf_counter()  # the evaluation's time counts the wait on its compilation
                if not signals.received():  # after a signal, nothing waits on a compilation
                    final.wait()
                    plotting.join()
            waited = time.perf_counter() - t_eval
            signals.check()
            params = on_one_device(agent.params_of(trained.state))
            if trained.best is not None:
                params = best.chosen(trained.best, params)
            results, grids = final_evaluation(agent, env, cfg, final, trained.chunk_s, params,
                                              keys(cfg.seed + 10_000), rep)
            summary = summarize(agent, cfg, trained, results, eval_time_s=time.perf_counter() - t_eval,
                                wall_time_s=time.perf_counter() - at.t_start, before=before)
            summary.update(eval_timings={"compile_wait_s": waited, **final.timings}, worst_case_steps=final.worst_steps,
                           continuity_grid=final.size,
                           return_attack=final.gradient_env is not None,
                           host_faults=env.fault_counts())  # each fault was said when it happened
            if sweep.groups:
                summary["groups"] = {name: list(runs) for name, runs in sweep.groups.items()}
            write_results(path, params, summary, grids, sweep.heatmap_seeds, env.spec, sweep.groups)
    finally:
        if own:
            lock.release()
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
    if summary["host_faults"]:
        from envs.hostpool import fault_line

        log(fault_line(summary["host_faults"]))
    log(summary_line(summary, cfg, agent, path, trained, sweep.msr_hp, sweep.groups))
    return {"summary": summary, "state": trained.state}


def train_loop(agent, env, cfg: RunConfig, final: Evaluator, keys, sweep: Sweep, at: Chunks,
               rep: Reporter) -> Trained:
    """The chunks, each followed by the finiteness check, the CSV rows, the progress, a checkpoint when due,
    and the signal, time-budget and target checks; the chunk and `final` compile in background threads."""
    init_args = (keys(cfg.seed),) if sweep.msr_hp is None else (keys(cfg.seed), sweep.msr_hp)
    rep.phase("compiling", info="the training chunk and the evaluation, beside the init")
    init, chunk_fn, chunk_jit, abstract, notes = programs(agent, env, cfg, init_args)
    for note in notes:
        rep.line(note)
    when = eval_compile(cfg)
    chunk = Compiling(chunk_jit, abstract, on_lowered=(lambda: final.compile_in_background(agent.params_of(abstract)))
                      if when == "after-lower" else None)
    from msr_jax.runner.checkpoint import restore_best  # orbax is heavy (2-7 s): loaded while the chunk compiles
    if when == "with-chunk":
        final.compile_in_background(agent.params_of(abstract))
    state, start, ckpt = _initial(agent, env, cfg, init, init_args, chunk, at, rep)
    # Periodic evaluation (the paper's D_KL and J curves): small, so training stays fast.
    periodic = final.resized(min(cfg.eval_episodes, 100), min(cfg.continuity_goals, 20)) if cfg.eval_every else None
    timing, streams = rundir.CsvLog(at.path / "timing.csv", start, rep.line), open_streams(
        cfg.log, at.path, start, sweep.groups, rep.line)
    trained = Trained(state, start, start)
    if at.resume:  # the restored chunk's metrics, for a resume that trains no chunk
        trained.last, trained.msr_active_max = rundir.read_last_chunk(at.checkpoints, start)
    if cfg.final_policy == "best":
        trained.best = restore_best(agent, cfg, at.checkpoints, state, start, at.resume, rep.line)
    try:
        signals.phase("compiling", hook=False)  # again after a restore: the wait on the chunk's compilation
        compiled = chunk.result()
        signals.check()
        if when == "after-chunk":  # the host compiles the evaluation while the first chunks train
            final.compile_in_background(agent.params_of(abstract))
        trained.compile_time_s = chunk.seconds
        t_train = time.perf_counter()
        trained.setup_time_s = t_train - at.t_start
        with signals.deferred():  # a signal lets the chunk in flight finish, then checkpoints
            signals.phase("training")
            progress.announce_training(rep, agent, cfg, start)
            for i in range(start, agent.num_chunks):
                t0 = time.perf_counter()
                trained.state, metrics = compiled(trained.state)
                metrics = _checked(trained.state, metrics, i, ckpt)
                t1 = time.perf_counter()
                due = periodic is not None and ((i + 1) % cfg.eval_every == 0 or i + 1 == agent.num_chunks)
                ev, trained.best = (_periodic_eval(periodic, agent, trained.state, trained.best, at.checkpoints,
                                               keys(cfg.seed + 20_000 + i), i + 1) if due else (None, trained.best))
                times = {"chunk_s": t1 - t0, "eval_s": time.perf_counter() - t1,
                         "steps_per_second": agent.steps_per_chunk * cfg.num_seeds / (t1 - t0)}
                row = _record(streams, timing, metrics, ev, periodic is not None, i, times, at.t_start)
                _count(agent, trained, metrics, row, i, times["chunk_s"], rep)
                signalled, trained.out_of_time, trained.reached_target = _stop_asked(
                    agent, cfg, trained.done, row, time.perf_counter() - t_train)
                if (trained.done % cfg.checkpoint_every == 0 or trained.done == agent.num_chunks or signalled
                        or trained.out_of_time or trained.reached_target):
                    _save(ckpt, trained)
                if signalled:
                    raise signals.Interrupted(signals.received() or "SIGTERM",
                                              f"checkpoint saved at chunk {trained.done}/{agent.num_chunks}"
                                              + ("" if signals.received() else " (another process was signalled)")
                                              + f"; continue with: {at.again}")
                if trained.out_of_time or trained.reached_target:
                    rep.line(progress.stop_line(agent, cfg, trained, row, time.perf_counter() - t_train, at.again))
                    break
        trained.train_time_s = float(np.sum(trained.chunk_s))
    finally:
        if not signals.received():
            chunk.wait()
        timing.close()
        close_streams(streams)
        ckpt.close()
    trained.traces = chunk_fn.traces
    return trained


def _initial(agent, env, cfg: RunConfig, init, init_args, chunk: Compiling, at: Chunks, rep: Reporter):
    """(state, first chunk, checkpointer): the init beside the chunk's compilation, or the checkpoint resumed."""
    from msr_jax.runner.checkpoint import initial_state
    try:
        signals.phase("compiling")  # as shown: the init runs beside the compilation
        state = call_waited(init, *init_args)
        signals.check()
        return initial_state(agent, env, cfg, at.checkpoints, state, at.resume, rep.line)
    except BaseException:
        if not signals.received():
            chunk.wait()  # a process must not exit inside a compilation (a signal's exit is os._exit)
        raise


def _count(agent, trained: Trained, metrics: dict, row: dict, i: int, chunk_s: float, rep: Reporter) -> None:
    """Chunk i done: its time, metrics and MSR activity on `trained`, and its progress line."""
    trained.chunk_s.append(chunk_s)
    trained.msr_active_max = np.maximum(trained.msr_active_max, np.asarray(metrics.get("msr_active", 0.0), np.float64))
    trained.last, trained.done = metrics, i + 1
    n, steps = agent.num_chunks, agent.steps_per_chunk
    rep.chunk(i, n, trained.done * steps, n * steps, row["steps_per_second"], row["return_mean"], row["success_rate"],
              (n - trained.done) * float(np.mean(trained.chunk_s)))


def _record(streams, timing, metrics: dict, ev: dict | None, periodic: bool, i: int, times: dict,
            t_start: float) -> dict:
    """Chunk i's row in each metrics.csv (the run's, or each group's) and in timing.csv; returns the
    row over all seeds with its rate."""
    for stream in streams:
        stream.write(metrics, ev, periodic, i)
    rundir.guarded(timing.write, {"chunk": i, "wall_time_s": time.perf_counter() - t_start, **times})
    return {**chunk_row(metrics, ev, periodic, i), "steps_per_second": times["steps_per_second"]}


def _stop_asked(agent, cfg: RunConfig, done: int, row: dict, trained_s: float) -> tuple[bool, bool, bool]:
    """(signalled, out of time, target reached) after `done` chunks, agreed by every process: they
    stop together, on a signal to any, at the first one out of time."""
    out_of_time = cfg.time_budget_s is not None and done < agent.num_chunks and trained_s >= cfg.time_budget_s
    reached = (cfg.target_success is not None and done < agent.num_chunks
               and row.get("eval_success_rate", float("nan")) >= cfg.target_success)
    return distributed.agree(signals.received() is not None, out_of_time, reached)


def _save(ckpt, trained: Trained) -> None:
    """Checkpoint `trained.done`, and beside it its chunk's metrics (a resume that only evaluates reads them)."""
    rundir.guarded(ckpt.save, trained.done, trained.state, what=f"checkpoint {trained.done} in {ckpt.directory}")
    if distributed.is_main():
        rundir.write_last_chunk(ckpt.directory.parent, trained.done, trained.last, trained.msr_active_max)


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


@jax.jit
def _nonfinite(state, metrics):
    """Which losses and which parts of the train state hold a NaN/Inf."""

    def bad(tree):
        leaves = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
        return jnp.any(jnp.stack([~jnp.all(jnp.isfinite(x)) for x in leaves])) if leaves else jnp.bool_(False)

    out = {k: bad(v) for k, v in metrics.items() if k not in HEADLINE}
    out.update({f.name: bad(getattr(state, f.name)) for f in dataclasses.fields(state) if f.name != "stats"})
    return out


def _periodic_eval(periodic: Evaluator, agent, state, kept, run_dir: Path, keys, done: int):
    """(the periodic evaluation's results per seed, the best policies kept) after `done` chunks:
    under --final-policy best (`kept` not None) the policies that beat their seed's best are kept,
    and written to the run dir at once."""
    params = on_one_device(agent.params_of(state))
    ev = jax.device_get(periodic(params, keys)[0])
    if kept is None:
        return ev, None
    new = best.update(kept, params, ev["success_rate"], done)
    if new is not kept and distributed.is_main():
        rundir.write_atomic(run_dir / best.FILE, best.to_bytes(new))
    return ev, new
