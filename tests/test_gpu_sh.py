"""benchmarks/gpu.sh's table steps on this machine, tiny: the plan a GPU call runs, and that the
same step called again goes on from what the last call finished instead of training it again."""

import json
import os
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
