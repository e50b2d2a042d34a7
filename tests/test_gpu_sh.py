"""benchmarks/gpu.sh's table steps on this machine, tiny: the plan a GPU call runs, and that the
same step called again goes on from what the last call finished instead of training it again."""

import json
import os
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TINY = ("--total-steps 64 --num-envs 4 --eval-episodes 4 --continuity-goals 0 --log none "
        "--worst-case-steps 0")


def _step(tmp_path, **env):
    env = {**os.environ, "NO_WHEELS": "1", "TASK": "point", "TABLE_DIR": str(tmp_path / "table"), "SEEDS": "1",
           "ROWS": "ppo", "TABLE_ARGS": TINY, **env}
    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    p = subprocess.run(["bash", "benchmarks/gpu.sh", "table", str(out)], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    return p.stdout, out


@pytest.mark.slow
def test_a_table_step_called_again_reuses_the_runs_it_finished(tmp_path):
    _, out = _step(tmp_path)
    table = json.loads((tmp_path / "table" / "table.json").read_text())
    assert [r["row"] for r in table["rows"]] == ["ppo"]
    assert any(out.glob("reproduce-point-fast-*.tgz"))
    assert any(out.glob("table-*.log"))  # the step's log comes back beside its files
    summaries = {p: p.stat().st_mtime_ns for p in (tmp_path / "table").rglob("summary.json")}
    assert summaries
    _step(tmp_path)
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "table").rglob("summary.json")} == summaries  # not retrained
    again = json.loads((tmp_path / "table" / "table.json").read_text())["rows"]
    assert [(r["row"], r["metrics"]) for r in again] == [(r["row"], r["metrics"]) for r in table["rows"]]


def _steps() -> list[str]:
    """The steps `gpu.sh` knows, read off its `case` (so none escapes its dry run)."""
    text = (ROOT / "benchmarks" / "gpu.sh").read_text()
    return re.findall(r"^  ([a-z0-9-]+)\)", text.split("case $step in", 1)[1], flags=re.M)


# What each dry step must bring back besides its log (a glob in its output dir).
BRINGS = {"msr-overhead": "msr_overhead-*.json", "msr-precision": "msr_overhead-*-precision.json",
          "msr-profile": "msr_profile-*.md", "throughput": "throughput-push-*.json",
          "mujoco-threads": "throughput-reach-*-mujoco-threads.json", "cpu-scaling": "cpu_scaling-*.json",
          "compile-time": "compile_time-her-point-*.json", "default-runs": "default_runs-reach-*.json",
          "time-to-success": "time_to_success-point-*.json", "reach-table": "reproduce-reach-fast-*.tgz",
          "push-table": "reproduce-push-fast-*.tgz", "vvc-table": "reproduce-vvc-fast-*.tgz",
          "table": "reproduce-point-fast-*.tgz", "msr-sampler": "default_runs-point-*-msr-sampler.json",
          "vs-brax": "vs_brax-point-*.json", "vvc-ab-1": "vvc_ab-her-*.json", "vvc-ab-2": "vvc_ab-msr-*.json",
          "vvc-utd": "vvc_ab-utd-*.json", "vvc-her": "vvc_ab-her-utd1-*.json", "vvc-ab-utd": "vvc_ab-utd-base-*.json",
          "panda-speed": "throughput-push-*-table-contacts-cost.json", "vvc-seeds": "vvc_seeds-*.json"}


def test_every_step_has_a_dry_run_here():
    assert set(_steps()) == set(BRINGS)


# default-runs and panda-speed run the same train.py commands, panda-speed steps the MJX scenes that
# throughput steps, and reach-table's GC-SAC evaluates as HER does: on one worker, in that order, each
# takes the programs before it from the compile cache.
SHARED = dict.fromkeys(("throughput", "default-runs", "panda-speed", "reach-table"), "reach-default-runs")


@pytest.mark.slow
@pytest.mark.parametrize("step", [pytest.param(s, marks=pytest.mark.xdist_group(SHARED[s])) if s in SHARED else s
                                  for s in _steps()])
def test_each_step_runs_dry_on_this_machine(tmp_path, step):
    """`DRY=1 gpu.sh STEP`: the step at a tiny size with the accelerator's defaults, to its files."""
    out = tmp_path / "out"
    out.mkdir()
    env = {**os.environ, "NO_WHEELS": "1", "DRY": "1", "TASK": "point", "TABLE_DIR": str(tmp_path / "table")}
    p = subprocess.run(["bash", "benchmarks/gpu.sh", step, str(out)], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=900)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert list(out.glob(BRINGS[step])), (sorted(f.name for f in out.iterdir()), p.stdout[-2000:])
    assert list(out.glob("*.log")), sorted(f.name for f in out.iterdir())  # the step's own log comes back
    if step in ("reach-table", "push-table", "vvc-table"):  # the accelerator's defaults, worst-case search on Panda
        (summary,) = [json.loads(f.read_text()) for f in (tmp_path / "table" / "runs").rglob("summary.json")]
        config = json.loads(next((tmp_path / "table" / "runs").rglob("config.json")).read_text())["experiment"]
        assert config["shape"] == "accelerator" and summary["success_rate"] is not None
        assert summary["worst_case_steps"] == 20 and ("kl_worst" in summary) == (step != "vvc-table"), summary
    if step == "default-runs":  # the README's Panda commands, with the accelerator's defaults, to summary.json
        runs = json.loads(next(out.glob(BRINGS[step])).read_text())["runs"]
        assert [r["command"].split(" --")[1] for r in runs] == ["algo ppo", "algo her", "algo her"]
        for r in runs:
            assert r["returncode"] == 0 and r["success_rate"] is not None, r
            assert r["shape"] == "accelerator" and r["worst_case_steps"] == 20, r
            # its start and exit, timed off its lines, leave the run's own clock between them
            assert abs(r["wall_s"] - r["start_s"] - r["exit_s"] - r["wall_time_s"]) < 3.0, r
