"""What a run shows while it works: compiling, each training chunk, the evaluation.

On a terminal, a rich status line and bar; otherwise (a pipe, a file, or
`--no-progress`) one plain line per event, so a log shows the same phases.
"""

from __future__ import annotations

import sys
import time

from msr_jax.runner import signals


def _clock(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class Reporter:
    """`phase(text)` starts a named wait (compiling, evaluating) shown with its elapsed
    time; `chunk(...)` reports a trained chunk with a real ETA; `step(done, total)`
    advances the evaluation; `line(text)` prints a message above the bar."""

    def __init__(self, bar: bool = True, log=print):
        self.rich = bar and sys.stdout.isatty()
        self.log = log
        self._progress = None
        self._task = None
        self._phase = None

    def __enter__(self):
        if self.rich:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                                      TextColumn("{task.fields[info]}"), TimeElapsedColumn(), transient=False)
            self._progress.__enter__()
        return self

    def __exit__(self, *exc):
        if exc[0] is not None:
            self._phase = None  # a phase cut short is not "done"; what stopped it says so
        self._end_phase()
        if self._progress is not None:
            self._progress.__exit__(*exc)

    def line(self, text: str) -> None:
        (self._progress.console.print if self._progress is not None else self.log)(text)

    def phase(self, name: str, total: int | None = None, info: str = "") -> None:
        """Start waiting on `name` (ends the previous phase); from here a signal names it too
        (`signals.phase`), so the phase an interruption names is the one last shown."""
        signals.phase(name, hook=False)
        self._end_phase()
        self._phase = (name, time.perf_counter(), info)
        if self._progress is not None:
            self._task = self._progress.add_task(name, total=total, info=info)
        else:
            self.log(f"{name}{': ' + info if info else ''} ...")

    def step(self, done: int, total: int | None = None, info: str | None = None) -> None:
        if self._progress is not None and self._task is not None:
            self._progress.update(self._task, completed=done, total=total,
                                  **({} if info is None else {"info": info}))

    def chunk(self, i: int, n: int, steps: int, total: int, rate: float, ret: float, succ: float,
              eta_s: float | None) -> None:
        info = (f"{rate:,.0f} steps/s (all seeds)  return {ret:.2f}  success {succ:.2f}  "
                f"ETA {'-' if eta_s is None else _clock(eta_s)}")
        if self._phase is None or self._phase[0] != "training":
            self.phase("training", total=total, info=f"{n - i} chunk(s) to go")
        if self._progress is not None:
            self._progress.update(self._task, completed=steps, info=info)
        else:
            self.log(f"chunk {i + 1}/{n}: {steps:,}/{total:,} steps per seed, {info}")

    def _end_phase(self) -> None:
        if self._phase is None:
            return
        name, t0, _ = self._phase
        if self._progress is not None and self._task is not None:
            self._progress.update(self._task, visible=name == "training")
            if name != "training":
                self._progress.console.print(f"{name}: {time.perf_counter() - t0:.1f} s")
        elif name != "training":
            self.log(f"{name}: done in {time.perf_counter() - t0:.1f} s")
        self._phase, self._task = None, None


def announce_training(rep: Reporter, agent, cfg, start: int) -> None:
    """What the training phase does, said once before its first chunk (or that none is left)."""
    if start >= agent.num_chunks:
        rep.line(f"all {agent.num_chunks} chunks were trained before: evaluating")
        return
    if cfg.time_budget is not None:
        rep.line(f"time budget: {cfg.time_budget:g} min of training; the run stops after the chunk that passes it, "
                 "then evaluates (compilation before and the evaluation after come on top)")
    total = agent.num_chunks * agent.steps_per_chunk  # compilation ends here: the first chunk is training
    rep.phase("training", total=total, info=f"{agent.num_chunks - start} chunk(s) to go")
    rep.step(start * agent.steps_per_chunk, total)


def stop_line(agent, cfg, trained, row: dict, trained_s: float, again: str) -> str:
    """Why the run stops before its last chunk (`trained`: the loop's record): its time budget or its target."""
    if trained.out_of_time:
        return (f"time budget of {cfg.time_budget:g} min of training reached after chunk "
                f"{trained.done}/{agent.num_chunks} ({trained_s:.0f} s); evaluating now ({again} trains on)")
    return (f"success {row['eval_success_rate']:.3f} >= {cfg.target_success} after chunk "
            f"{trained.done}/{agent.num_chunks}; evaluating now")
