"""Reproduce the paper's tables (or an MSR ablation) with one command.

    python -m msr_jax.reproduce --task reach --seeds 5
    python -m msr_jax.reproduce --task point --preset fast --rows her,her-msr --seeds 3
    python -m msr_jax.reproduce --task reach --ablate beta --values 0 0.01 0.1 --algo her
    python -m msr_jax.reproduce --task reach --ablate epsilon --values 0.1 0.5 1 --per-delta

Each row is an `Experiment` whose seeds train vmapped in one run (a row beside its MSR twin,
and a sweep of ε', λ or β, in ONE program; `vvc`, whose simulators live in host processes,
one run per seed), evaluated at its end; its run dir stays under `<out>/runs/`. A rerun skips
runs that finished and resumes an interrupted one from its last checkpoint (`--force`
retrains). `table.md` and `table.json` give the paper's columns as mean ± std over seeds, the
paper's value beside ours; `curves/` each row's learning curves, `heatmaps/` the Fig. 1 grids
of seed 0 of each row. The run options (--eval-episodes, --eval-every, --log, ...) are
train.py's, for every run. Installed with the package, `msr-reproduce` is this command line.
The plan is `msr_jax.plan`, the table `msr_jax.eval.table`; this file only parses and reports.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Optional

import tyro
from rich.console import Console

import envs
from msr_jax import tyro_parse
from msr_jax.eval import table as tables
from msr_jax.plan import Plan, PlanConfig, copy_figures, make_plan, rounding_note, row_result
from msr_jax.runner import compile_cache, distributed, signals
from msr_jax.runner.devices import device_tag, machine_info
from msr_jax.runner.loop import TrainingDiverged

__all__ = ["Args", "main", "parse"]


@dataclass(frozen=True)
class Args:
    out: Optional[str] = None
    """Output dir (default: runs/reproduce-<task>-<preset>-<device>/)."""
    force: bool = False
    """Retrain runs already finished (or holding other settings) instead of skipping them."""
    merge: bool = False
    """Keep the rows of --out's earlier table.json that this command does not train (their device
    and command stay beside them); the rows it trains replace theirs."""
    seeds: Optional[int] = None
    """Seeds per row (default 5); the same as --num-seeds."""
    plan: Annotated[PlanConfig, tyro.conf.OmitArgPrefixes] = PlanConfig()

    def config(self) -> PlanConfig:
        """The plan's config, --seeds in it."""
        if self.seeds is None:
            return self.plan
        return dataclasses.replace(self.plan, run=dataclasses.replace(self.plan.run, num_seeds=self.seeds))


def parse(argv: Sequence[str]) -> tuple[Args, PlanConfig, Path]:
    """(the arguments, the plan's config, the output dir); ValueError in one line on bad input."""
    a = tyro_parse.parse(Args, argv, prog="python -m msr_jax.reproduce", description=__doc__)
    cfg = a.config()
    cfg.check()
    if distributed.requested():
        raise ValueError("reproduce runs in one process (its runs use every local device); to train on "
                         "several processes, launch train.py in each")
    return a, cfg, Path(a.out) if a.out else cfg.default_out()


def _earlier_table(cfg: PlanConfig, out: Path) -> dict:
    path = out / "table.json"
    if not path.exists():
        raise ValueError(f"merge: no earlier table in {path}")
    earlier = json.loads(path.read_text())
    if (earlier.get("task"), earlier.get("preset"), earlier.get("num_seeds")) != (cfg.task, cfg.preset,
                                                                                  cfg.run.num_seeds):
        raise ValueError(f"merge: {path} is of another task, preset or seed count")
    return earlier


def _table(cfg: PlanConfig, plan: Plan, results: list, columns, argv: Sequence[str], earlier, device: str,
           devices: list) -> dict:
    walls = {}
    for row in plan.rows:  # a run shared by several rows (a twin, a vmapped sweep) counts once
        for ri, _ in row.sources:
            if (plan.runs[ri].run_dir / "summary.json").exists():
                walls[ri] = plan.runs[ri].summary()["wall_time_s"]
    rounded = rounding_note(plan)
    meta = {"kind": "ablation" if cfg.ablate else "reproduce", "title": plan.title, "task": cfg.task,
            "preset": cfg.preset, "device": device, "devices": devices,
            "num_seeds": cfg.run.num_seeds, "seeds": cfg.seeds, "total_wall_time_s": float(sum(walls.values())),
            "command": " ".join(["python -m msr_jax.reproduce", *argv]),
            "notes": plan.notes + ([rounded] if rounded else [])}
    if cfg.ablate:
        meta.update({"algo": cfg.algo, "ablate": cfg.param, "values": list(cfg.values), "per_delta": cfg.per_delta})
    table = tables.build_table(results, columns, plan.paper, meta)
    return table if earlier is None else tables.merge_tables(json.loads(json.dumps(earlier)), table)


def _eta(elapsed: float, trained: int, left: int) -> str:
    """'  (12 min so far, about 30 min to go)' once a run has trained, from the mean time per trained run."""
    if trained == 0:
        return ""
    return f"  ({elapsed / 60:.0f} min so far, about {elapsed / trained * left / 60:.0f} min to go)"


def _train(console: Console, plan: Plan, ri: int, status: str, force: bool, out: Path) -> Optional[str]:
    """Train (or skip, or resume) run `ri`; its error where it failed in a way the others survive."""
    from msr_jax.runner.checkpoint import CheckpointError  # orbax is heavy: load it only to train

    run = plan.runs[ri]
    if status == "done" and not force:
        console.print(f"finished earlier, skipped: {run.run_dir}")
        return None
    if status == "partial" and not force:
        console.print(f"resuming {run.run_dir} from its last checkpoint")
    try:
        run.train(status, force)
    except (TrainingDiverged, CheckpointError) as err:
        print(f"error: {run.label}: {err}", file=sys.stderr)
        return str(err)
    except SystemExit:
        if (out / "table.md").exists():  # the line above said how to go on; this one what is kept
            print(f"{out}/table.md has the rows finished before", file=sys.stderr)
        raise
    return None


def main(argv=None) -> dict:
    envs.setup()  # the XLA:CPU flags, before anything starts a JAX backend
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        a, cfg, out = parse(argv)
        plan = make_plan(cfg, out)
        statuses = [r.status(a.force) for r in plan.runs]
        earlier = _earlier_table(cfg, out) if a.merge else None
    except (ValueError, TypeError) as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    compile_cache.enable(cfg.run.compile_cache)
    console = Console(soft_wrap=True)  # a log line is not cut to a pipe's 80 columns
    machine = device_tag(), machine_info()["devices"]
    console.print(f"[bold]{plan.title}[/bold]: {len(plan.rows)} rows × {cfg.run.num_seeds} seeds in "
                  f"{len(plan.runs)} run(s), preset {cfg.preset}, {machine[0]}; results in {out}/")

    multipliers = plan.runs[0].env.spec.grid_multipliers
    columns = tables.columns_for(multipliers) + tables.TRAINING_COLUMNS

    def table_of(results) -> dict:
        return _table(cfg, plan, results, tables.with_worst(columns, results, multipliers), argv, earlier, *machine)

    results, errors = _train_all(console, plan, statuses, a.force, out, cfg.ablate is None,
                                 lambda results: tables.write_table(out, table_of(results)))
    table = table_of(results)
    tables.write_table(out, table)
    tables.show(console, table)
    console.print(f"written: {out}/table.md, {out}/table.json")
    if errors:
        raise SystemExit(1)
    return table


def _train_all(console: Console, plan: Plan, statuses: list[str], force: bool, out: Path, heatmaps: bool,
               write) -> tuple[list, dict]:
    """Each run in turn under a header naming what it trains; after each, the rows it completes
    (their figures copied) go to `write`. Returns (the rows' results, {run: its error})."""
    errors, done, trained, t0 = {}, set(), 0, time.perf_counter()
    for ri, run in enumerate(plan.runs):
        console.rule(f"[{ri + 1}/{len(plan.runs)}] {run.label}"
                     + _eta(time.perf_counter() - t0, trained, len(plan.runs) - ri))
        trained += int(statuses[ri] != "done" or force)
        if (err := _train(console, plan, ri, statuses[ri], force, out)) is not None:
            errors[ri] = err
        done.add(ri)
        ready = [row for row in plan.rows if all(s in done for s, _ in row.sources)]
        for row in ready:
            if max(s for s, _ in row.sources) == ri:  # its last run just finished
                copy_figures(out, row, plan, heatmaps=heatmaps)
        results = [row_result(row, plan, errors) for row in ready]
        write(results)
    return results, errors

if __name__ == "__main__":
    signals.as_process(main)
