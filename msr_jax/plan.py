"""What `python -m msr_jax.reproduce` trains: the paper's rows, each row beside its MSR twin,
or a sweep of one MSR hyper-parameter, as `Experiment`s; and where each table row's seeds
are found once they have trained.

A `Plan` is runs (`RunPlan`: one call of the run loop, its run dir under `<out>/runs/`) and
rows (`RowPlan`: a table row and the seed-axis runs that hold its seeds). A twin (a row and
its MSR twin) or a sweep of ε', λ or β is ONE vmapped run whose `Experiment.sweep` gives each
seed-axis run its own MSR config (the twin's plain half with MSR off: λ = 0), so its
config.json records what each run trained with, and whose rows are the run's `groups`, each
with its own metrics.csv, TensorBoard run and curves. N fixes array shapes, and the `vvc`
simulators live in host processes: those loop, one run per value or seed.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Optional

import numpy as np
import tyro

from envs import make_env
from envs.registry import TASKS
from msr_jax.agents.common import stack_msr_hparams
from msr_jax.config_json import from_json, to_json
from msr_jax.eval.table import PAPER, RowResult, paper_note
from msr_jax.experiment import ALGOS, Experiment, make_agent, paper_name, rounded_steps
from msr_jax.msr import MSRConfig
from msr_jax.runner.config import RunConfig, Sweep
from msr_jax.runner.devices import device_tag, shape_for
from msr_jax.runner.jsonable import to_jsonable
from msr_jax.runner.loop import run as run_loop
from msr_jax.runner.summary import heatmap_name

# Row id -> (algorithm, MSR on, the paper's name), in the table's order.
ROWS = {f"{algo}{'-msr' if msr else ''}": (algo, msr, paper_name(algo, msr))
        for algo in ("ppo", "sac", "her") for msr in (False, True)}
TWINS = {algo: f"{algo}-msr" for algo in ALGOS}
# --ablate name -> MSRConfig field; ε', λ, β are traced (one vmapped run), N is static.
ABLATIONS = {"epsilon": "epsilon", "strength": "strength", "lambda": "strength", "beta": "beta",
             "num_perturbations": "num_perturbations", "n": "num_perturbations"}
SYMBOLS = {"epsilon": "ε'", "strength": "λ", "beta": "β", "num_perturbations": "N"}
WALL_NOTE = ("Wall time: the run's summary.json (compilation and evaluation included; a resumed run counts its "
             "last session only).")
# How a stopped run of reproduce's goes on: the reproduce command, not train.py on one run dir.
AGAIN = "the same reproduce command"
# What reproduce's runs keep by default: the table needs the last checkpoint only.
RUN = RunConfig(num_seeds=5, keep_checkpoints=1)


def parse_rows(text: Optional[str]) -> list[str]:
    """The row ids of a comma-separated list (default: all six, in the table's order)."""
    if text is None:
        return list(ROWS)
    rows = [r.strip() for r in text.split(",")]
    for r in rows:
        if r not in ROWS:
            raise ValueError(f"rows: unknown row {r!r}; choose from {','.join(ROWS)}")
    if len(set(rows)) != len(rows):
        raise ValueError(f"rows: a row is named twice in {text!r}")
    return rows


@dataclass(frozen=True)
class PlanConfig:
    """What to train: the task, the rows (or an MSR sweep), and how each run goes."""

    task: Annotated[str, tyro.conf.arg(metavar="{" + ",".join(TASKS) + "}")] = "reach"
    """The task (docs/tasks.md); a registered task's name."""
    # choices shown as metavars, checked by `check` (one line where tyro would draw a box)
    preset: Annotated[str, tyro.conf.arg(metavar="{fast,paper}")] = "fast"
    """fast: many parallel envs (minutes a row on a CPU); paper: the paper's hyper-parameters and steps."""
    backend: Annotated[str, tyro.conf.arg(metavar="{auto,mjx,mujoco}")] = "auto"
    """Physics of reach/push: mjx, mujoco (C MuJoCo on host threads) or auto (the shape's: mujoco on a
    CPU, mjx on an accelerator)."""
    shape: Annotated[str, tyro.conf.arg(metavar="{auto,cpu,accelerator}")] = "auto"
    """The fast preset's shape and the run's other machine-dependent defaults (docs/devices.md): auto
    takes this machine's; accelerator on a CPU runs the path a GPU runs."""
    rows: Optional[str] = None
    """Comma-separated rows (default: ppo,ppo-msr,sac,sac-msr,her,her-msr)."""
    twins: bool = True
    """Train a row and its MSR twin (e.g. her and her-msr) in ONE compiled program: the seeds
    twice over, vmapped, with MSR off (λ = 0) for the row and the paper's λ for the twin."""
    ablate: Optional[str] = None
    """Sweep one MSR hyper-parameter instead: epsilon, strength (lambda), beta or num_perturbations (N)."""
    values: tuple[float, ...] = ()
    """The ablation's values."""
    algo: Annotated[str, tyro.conf.arg(metavar="{sac,her,ppo}")] = "her"
    """The ablation's algorithm (sac, her or ppo), with MSR."""
    per_delta: bool = False
    """Ablation of epsilon: the values are multiples of δ (the paper's 0.1 0.5 1)."""
    total_steps: Optional[int] = None
    """Env steps per seed for every row (default: the preset's)."""
    chunk_steps: Optional[int] = None
    """Env steps per jitted chunk (default: the preset's)."""
    num_envs: Optional[int] = None
    """Parallel envs per seed for every row (default: the preset's)."""
    run: Annotated[RunConfig, tyro.conf.OmitArgPrefixes] = RUN
    """Each run's settings; --num-seeds (--seeds) seeds per row, the rows' seeds --seed .. --seed + seeds - 1."""

    def check(self) -> None:
        """One-line ValueErrors for a plan that cannot be made (`make_plan` checks first; tyro's
        box would frame an error raised while it builds the config)."""
        if self.run.run_dir is not None or self.run.overwrite:
            raise ValueError("--run-dir/--overwrite: reproduce puts every run under --out/runs/ (retrain with --force)")
        shape_for(self.shape)
        if self.ablate is None:
            parse_rows(self.rows)
            if self.values or self.per_delta:
                raise ValueError("values/per_delta: only with --ablate")
            return
        if self.rows is not None:
            raise ValueError("rows: not with --ablate (it sweeps one row, chosen with --algo)")
        if self.ablate.lower() not in ABLATIONS:
            raise ValueError(f"ablate: unknown hyper-parameter {self.ablate!r}; choose one of "
                             "epsilon, strength (lambda), beta, num_perturbations (N)")
        if self.algo not in ALGOS:
            raise ValueError(f"algo: must be one of {', '.join(ALGOS)}, got {self.algo!r}")
        self._check_values()

    def _check_values(self) -> None:
        if not self.values:
            raise ValueError("values: --ablate needs at least one value (e.g. --values 0.001 0.01 0.1)")
        if len(set(self.values)) != len(self.values):
            raise ValueError(f"values: a value is given twice in {self.values}")
        if self.per_delta and self.param != "epsilon":
            raise ValueError("per_delta: only for --ablate epsilon")
        if self.param == "num_perturbations" and any(v < 1 or v != int(v) for v in self.values):
            raise ValueError(f"values: num_perturbations needs whole numbers >= 1, got {self.values}")
        if any(v < 0 for v in self.values):
            raise ValueError(f"values: {self.param} needs values >= 0, got {self.values}")

    @property
    def param(self) -> Optional[str]:
        """The MSRConfig field an ablation sweeps."""
        return None if self.ablate is None else ABLATIONS[self.ablate.lower()]

    @property
    def seeds(self) -> list[int]:
        return list(range(self.run.seed, self.run.seed + self.run.num_seeds))

    def default_out(self) -> Path:
        if self.ablate is None:
            return Path("runs") / f"reproduce-{self.task}-{self.preset}-{device_tag()}"
        return Path("runs") / f"ablate-{self.task}-{self.algo}-{self.param}-{self.preset}-{device_tag()}"


# --------------------------------------------------------------------------- the plan


@dataclass
class RunPlan:
    """One call of `msr_jax.runner.loop.run`: the experiment, its env, and what makes a finished run reusable."""

    exp: Experiment
    env: Any
    spec: dict  # config.json's "reproduce", compared on a rerun
    label: str = ""  # what it trains, for the header printed before it
    seed_index: Optional[tuple[int, ...]] = None
    heatmap_seeds: Optional[dict] = None  # {run index: name} of the runs whose adjacent grids are drawn
    groups: Optional[dict[str, list[int]]] = None  # {row: its seed-axis runs}, where one run holds several rows

    @property
    def run_dir(self) -> Path:
        return Path(self.exp.run.run_dir)

    def sweep(self, exp: Experiment) -> Sweep:
        """What tells apart the runs of this plan's program, for the run loop."""
        return Sweep(msr_hp=exp.msr_hparams(self.env.spec), seed_index=self.seed_index,
                     heatmap_seeds=self.heatmap_seeds, groups=self.groups)

    def status(self, force: bool) -> str:
        """'done' (summary.json written), 'partial' (has a checkpoint) or 'new'; refuses a
        dir whose run had other settings unless `force`."""
        path = self.run_dir
        ckpts = path / "checkpoints"
        partial = ckpts.is_dir() and any(p.name.isdigit() for p in ckpts.iterdir())
        status = "done" if (path / "summary.json").exists() else "partial" if partial else "new"
        if status == "new" or force:
            return status
        try:
            same = self._trained_as(json.loads((path / "config.json").read_text()))
        except (OSError, ValueError, KeyError, TypeError):
            same = False
        if not same:
            raise ValueError(f"{path} holds a run with other settings; pass --force to retrain it or choose "
                             "another --out")
        return status

    def _trained_as(self, saved: dict) -> bool:
        """Whether the run a config.json records trains as this one: the same spec, program and
        traced MSR values per run. (Before `Experiment.sweep`, the spec held those as "msr_hp".)"""
        spec = dict(saved["reproduce"])
        hp = spec.pop("msr_hp", None)
        if spec != json.loads(json.dumps(to_jsonable(self.spec))):
            return False
        exp = from_json(saved)
        if _program(exp.algo) != _program(self.exp.algo):
            return False
        return (hp or _hp_lists(exp.msr_per_run, self.env.spec)) == _hp_lists(self.exp.msr_per_run, self.env.spec)

    def train(self, status: str, force: bool) -> None:
        resume = status == "partial" and not force
        exp = self.exp.with_run(overwrite=not resume)
        try:
            run_loop(make_agent(exp, self.env), self.env, exp.run, config=to_json(exp, reproduce=self.spec),
                     resume=resume, sweep=self.sweep(exp), again=AGAIN)
        finally:
            self.env.close()

    def summary(self) -> dict:
        return json.loads((self.run_dir / "summary.json").read_text())

    def figure_dir(self, row: str) -> Path:
        """Where a row's metrics.csv and curves.png are: its group's sub-dir, or the run dir."""
        return self.run_dir / row if self.groups else self.run_dir


def _program(algo):
    """The algorithm's config as one compiled program sees it: MSR's traced values apart."""
    return to_jsonable(dataclasses.replace(algo, msr=dataclasses.replace(algo.msr.static(), enabled=algo.msr.enabled)))


def _hp_lists(configs: Sequence[MSRConfig], spec) -> dict:
    return {k: v.tolist() for k, v in stack_msr_hparams(configs, spec).items()}


@dataclass
class RowPlan:
    key: str
    name: str
    sources: list[tuple[int, list[int]]]  # (run, the run-axis entries that are this row's seeds)


@dataclass
class Plan:
    title: str
    task: str
    runs: list[RunPlan] = field(default_factory=list)
    rows: list[RowPlan] = field(default_factory=list)
    paper: Optional[dict] = None
    notes: list[str] = field(default_factory=list)

    def add_row(self, row: RowPlan, runs: Sequence[tuple[RunPlan, list[int]]]) -> None:
        """`row`, its seeds in the seed-axis entries of `runs` (added to the plan's)."""
        for run, idx in runs:
            self.runs.append(run)
            row.sources.append((len(self.runs) - 1, idx))
        self.rows.append(row)


def make_plan(cfg: PlanConfig, out: Path) -> Plan:
    """The runs and rows of `cfg`, their run dirs under `out`/runs/; nothing is written yet."""
    cfg.check()
    return plan_ablation(cfg, out) if cfg.ablate else plan_rows(cfg, out)


def _experiment(cfg: PlanConfig, run_dir: Path, algo: str, msr: MSRConfig, seed: int, num_seeds: int) -> Experiment:
    run = dataclasses.replace(cfg.run, seed=seed, num_seeds=num_seeds, run_dir=str(run_dir))
    exp = Experiment.from_preset(algo, cfg.task, cfg.preset, backend=cfg.backend, run=run, msr=msr, shape=cfg.shape)
    steps = {k: v for k, v in (("total_steps", cfg.total_steps), ("chunk_steps", cfg.chunk_steps)) if v is not None}
    exp = exp.with_algo(**steps) if steps else exp
    return exp if cfg.num_envs is None else exp.with_num_envs(cfg.num_envs)


def _run_plan(cfg: PlanConfig, exp: Experiment, spec: dict, label: str, **extra) -> RunPlan:
    env = make_env(exp.task, backend=exp.physics, num_envs=exp.algo.num_envs, num_seeds=exp.run.num_seeds,
                   **exp.env_options())  # no simulator yet
    spec = {**spec, "task": cfg.task, "backend": cfg.backend, "preset": cfg.preset, "seed": exp.run.seed,
            "num_seeds": exp.run.num_seeds, "eval_episodes": exp.run.eval_episodes,
            "continuity_goals": exp.run.continuity_goals}
    return RunPlan(exp, env, spec, label, **extra)


def _seed_runs(cfg: PlanConfig, base: Path, make: Callable) -> list[tuple[RunPlan, list[int]]]:
    """One vmapped run of all seeds (a host-simulated task's in one pool)."""
    return [(make(base, cfg.run.seed, cfg.run.num_seeds, ""), list(range(cfg.run.num_seeds)))]


def _twin_run(cfg: PlanConfig, run_dir: Path, key: str) -> RunPlan:
    """ONE run of a row and its MSR twin: run r < seeds is the row's seed r (MSR off), run
    seeds + r the twin's seed r (the preset's MSR), from the same keys."""
    n, twin = cfg.run.num_seeds, TWINS[key]
    exp = _experiment(cfg, run_dir, ROWS[key][0], MSRConfig(enabled=True), cfg.run.seed, n)
    on = exp.algo.msr
    exp = exp.with_sweep((dataclasses.replace(on, enabled=False),) * n + (on,) * n)
    spec = {"rows": [key, twin], "twin": True, "seed_index": list(range(n)) * 2}
    return _run_plan(cfg, exp, spec, f"{ROWS[key][2]} + {ROWS[twin][2]}, in one program", **layout(spec))


def layout(spec: dict) -> dict:
    """The run loop's `seed_index`, `groups` and `heatmap_seeds` of a run whose config.json's
    "reproduce" is `spec`: a row beside its MSR twin, or a traced ablation's values, in one program
    (what `train.py --resume` of its dir takes too); {} for a run of one row."""
    index = spec.get("seed_index")
    if not index:
        return {}
    if spec.get("twin"):
        key, twin = spec["rows"]
        n = len(index) // 2
        return {"seed_index": tuple(index), "groups": {key: list(range(n)), twin: list(range(n, 2 * n))},
                "heatmap_seeds": {0: ROWS[key][2], n: ROWS[twin][2]}}
    values = spec["values"]
    n = len(index) // len(values)
    return {"seed_index": tuple(index),
            "groups": {f"{spec['ablate']}={v:g}": list(range(i * n, (i + 1) * n)) for i, v in enumerate(values)}}


def plan_rows(cfg: PlanConfig, out: Path) -> Plan:
    plan = Plan(title=f"The paper's table on `{cfg.task}`", task=cfg.task, paper=PAPER.get(cfg.task, {}))
    keys = parse_rows(cfg.rows)
    n = cfg.run.num_seeds
    twin_of = {}  # row -> (run index, its run entries)
    for key in keys:
        twin = TWINS.get(key)
        if cfg.twins and twin in keys:
            plan.runs.append(_twin_run(cfg, out / "runs" / f"{key}+{twin}", key))
            ri = len(plan.runs) - 1
            twin_of[key], twin_of[twin] = (ri, list(range(n))), (ri, list(range(n, 2 * n)))
    for key in keys:
        algo, msr, name = ROWS[key]
        if key in twin_of:
            plan.rows.append(RowPlan(key, name, [twin_of[key]]))
            continue

        def make(run_dir, seed, num, what, algo=algo, msr=msr, key=key, name=name):
            exp = _experiment(cfg, run_dir, algo, MSRConfig(enabled=msr), seed, num)
            return _run_plan(cfg, exp, {"row": key}, name + what)

        plan.add_row(RowPlan(key, name, []), _seed_runs(cfg, out / "runs" / key, make))
    plan.notes = [
        "Mean ± std over seeds (population std over the seeds with a finite value, as in summary.json); "
        "success columns in %. " + paper_note(cfg.task),
        "D_KL(π_{g+ε}, π_g), return gap J(π_{g+ε}) − J(π_g) and adjacent success over the 11 × 11 grids "
        "around achievable goals; J and success % over the evaluation episodes.",
        WALL_NOTE,
    ]
    if twin_of:
        plan.notes.append("A row and its MSR twin trained in one compiled, vmapped program (MSR off, λ = 0, beside "
                          "the paper's λ, the same seeds); each row has its own learning curves (curves/<row>.png, "
                          "runs/<row>+<twin>/<row>/metrics.csv); both show that program's wall time, counted once "
                          "in the total.")
    return plan


def _ablation_value(cfg: PlanConfig, value: float, spec) -> dict:
    """The MSRConfig change for one ablation value."""
    if cfg.param == "epsilon":
        return {"epsilon": tuple(value * d for d in spec.distance_threshold) if cfg.per_delta else (float(value),)}
    if cfg.param == "num_perturbations":
        return {"num_perturbations": int(value)}
    return {cfg.param: float(value)}


def _value_label(cfg: PlanConfig, value: float) -> str:
    return f"{SYMBOLS[cfg.param]} = {value:g}{'δ' if cfg.per_delta else ''}"


def plan_ablation(cfg: PlanConfig, out: Path) -> Plan:
    param, values, n, name = cfg.param, list(cfg.values), cfg.run.num_seeds, paper_name(cfg.algo, True)
    spec = make_env(cfg.task, backend=cfg.backend).spec
    changes = [_ablation_value(cfg, v, spec) for v in values]
    keys = [f"{param}={v:g}" for v in values]
    plan = Plan(title=f"MSR ablation of {SYMBOLS[param]} ({param}): {name} on `{cfg.task}`", task=cfg.task)

    if param in MSRConfig.TRACED:
        # ONE run of len(values) × seeds: run r = v·seeds + s has value v and seed s.
        exp = _experiment(cfg, out / "runs" / param, cfg.algo, MSRConfig(enabled=True), cfg.run.seed, n)
        exp = exp.with_sweep(dataclasses.replace(exp.algo.msr, **c) for c in changes for _ in range(n))
        run_spec = {"ablate": param, "values": values, "per_delta": cfg.per_delta,
                    "seed_index": [s for _ in values for s in range(n)]}
        groups = layout(run_spec)["groups"]
        plan.runs.append(_run_plan(cfg, exp, run_spec, ", ".join(_value_label(cfg, v) for v in values)
                                   + ", in one program", **layout(run_spec)))
        for k, v in zip(keys, values):
            plan.rows.append(RowPlan(k, _value_label(cfg, v), [(0, groups[k])]))
        how = "all values × seeds in one vmapped run (one compilation), seeds shared across values"
    else:
        for k, v, change in zip(keys, values, changes):
            def make(run_dir, seed, num, what, change=change, v=v):
                exp = _experiment(cfg, run_dir, cfg.algo, MSRConfig(enabled=True, **change), seed, num)
                return _run_plan(cfg, exp, {"ablate": param, "value": v, "per_delta": cfg.per_delta},
                                 _value_label(cfg, v) + what)

            plan.add_row(RowPlan(k, _value_label(cfg, v), []), _seed_runs(cfg, out / "runs" / k, make))
        how = "one run per value (N fixes array shapes)"
    plan.notes = [
        f"Each row: {name} with {SYMBOLS[param]} set as shown, the other MSR settings at the paper's defaults; "
        f"{how}.",
        "Mean ± std over seeds (population std over the seeds with a finite value); success columns in %.",
        WALL_NOTE,
    ]
    return plan


# --------------------------------------------------------------------------- after training


def row_result(row: RowPlan, plan: Plan, errors: dict[int, str]) -> RowResult:
    """Gather a row's seeds from the summaries of its runs, and the MSR config it trained with."""
    per_seed: dict[str, list[float]] = {}
    steps, wall, dirs, errs = 0, 0.0, [], []
    for ri, idx in row.sources:
        run = plan.runs[ri]
        dirs.append(str(run.run_dir))
        if ri in errors:
            errs.append(errors[ri])
            continue
        s = run.summary()
        steps = s["steps"]
        wall += s["wall_time_s"]
        train = {f"train_{k}": v for k, v in s.get("final_chunk_per_seed", {}).items()}
        for k, v in {**s["per_seed"], **train}.items():
            per_seed.setdefault(k, []).extend(np.nan if v[i] is None else v[i] for i in idx)
    ri, idx = row.sources[0]
    msr = to_jsonable(plan.runs[ri].exp.msr_per_run[idx[0]])
    return RowResult(row.key, row.name, per_seed, steps, wall, dirs, "; ".join(errs) or None, msr)


def copy_figures(out: Path, row: RowPlan, plan: Plan, heatmaps: bool = True) -> None:
    """The learning curves of the row (curves/<row>.png) and the Fig. 1 grids of its first seed
    (heatmaps/<row>[_x<m>].png), as its first run drew them."""
    ri, idx = row.sources[0]
    run = plan.runs[ri]
    _copy(run.figure_dir(row.key) / "curves.png", out / "curves" / f"{row.key}.png")
    if not heatmaps:
        return
    mults = run.env.spec.grid_multipliers
    for m in mults:
        png = run.run_dir / heatmap_name(idx[0], m, len(mults), tuple(run.heatmap_seeds or (0,)))
        _copy(png, out / "heatmaps" / f"{row.key}{'' if len(mults) == 1 else f'_x{m:g}'}.png")


def _copy(src: Path, dst: Path) -> None:
    if src.exists():
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, dst)


def rounding_note(plan: Plan) -> Optional[str]:
    """Which rows trained more env steps than asked (whole chunks of whole rollouts or vector
    steps), and why; None where every finished run trained what it was asked."""
    found: dict[str, list[str]] = {}
    for row in plan.rows:
        run = plan.runs[row.sources[0][0]]
        if not (run.run_dir / "summary.json").exists():
            continue
        s = run.summary()
        planned, per_chunk = s.get("planned_steps", 0), s.get("steps_per_chunk")
        if planned > run.exp.algo.total_steps and per_chunk:  # summaries before steps_per_chunk: not known
            why = f"{planned:,} env steps per seed ({rounded_steps(run.exp, planned // per_chunk, per_chunk)})"
            found.setdefault(why, []).append(row.name)
    if not found:
        return None
    return "Steps rounded up to whole chunks: " + "; ".join(
        f"{' and '.join(names)} trained {why}" for why, names in found.items()) + "."
